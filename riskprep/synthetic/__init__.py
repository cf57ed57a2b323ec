"""The embedded default dataset: a procedural synthetic town written as a nuScenes dataroot.

``write_dataroot(out, SynthConfig(...))`` lays out a grid of signalized intersections (two lanes
each way, crosswalks, walkways, parking strips, carparks), simulates 20 s scenes of traffic
around an ego vehicle at 10 Hz (ACC/IDM car following, signals, lane changes and cut-ins,
cyclists, parked cars, work zones, pedestrians on walkways and crosswalks, jaywalkers), annotates
them at 2 Hz like nuScenes, and writes the 13 tables, the map table with placeholder PNGs and the
map expansion, all loadable by nuscenes-devkit 1.2.0; with ``cameras=True`` also the six cameras'
images of every keyframe. The generator needs numpy and shapely (for
the drivable-area union); the devkit is imported only for its hard-coded scene-name split lists.

Modules: `config` (what to generate), `town` (road layout), `mapexp` (map-expansion records),
`signals`, `actors`, `pedestrians`, `traffic` (simulation), `scenario` (one scene), `annotate`
(keyframe boxes), `cameras` (rig, ground texture, images), `tables` (nuScenes records),
`dataroot` (files).
"""

from .config import SynthConfig
from .dataroot import write_dataroot

__all__ = ["SynthConfig", "write_dataroot"]
