"""Benchmark: DRF tensor + map layers per frame vs nuscenes-devkit get_map_mask + cv2 boxes.

One core (the process is pinned), default spec (128 x 128 at 0.5 m), on each data source of
``--source`` (default both): the synthetic town at nuScenes density on the large map, and the real
nuScenes dataroot of ``--dataroot`` (default the reference v1.0-mini dataroot beside the
checkout, `bench_common.REAL_DATAROOT`, four map locations).
``--samples`` samples evenly spread over the source's samples are timed. Prints JSON lines, each
naming its source (``"source": "synthetic"`` / ``"real"``, with ``dataroot`` and ``version``):

- ``raster_sample``: risk_hist (T_h frames, all channels) + map layers per sample, and per frame
  amortized over the T_h history frames of a sample; ``map_vertices`` counts the vertices of the
  map index of every location the timed samples lie in, summed over those locations (one map on
  the synthetic town), ``map_vertices_per_location`` splits it;
- ``raster_frame``: one frame alone (map layers + every channel of the current frame);
- ``devkit_frame``: the devkit baseline, measured in the same run on the same source's maps and
  frames: ``NuScenesMap.get_map_mask`` of the eight devkit layers (it has no road_edge) at the same
  patch and resolution, with one ``NuScenesMap`` per location (each frame uses the map of its
  sample's location), plus ``cv2.fillPoly`` of the same actors' boxes into the three occupancy
  group masks; ``speedup`` = devkit / our lone frame (``raster_frame``), ``speedup_amortized`` =
  devkit / our frame amortized over a sample (``raster_sample``, what `rasterize_sample` costs per
  frame). Under Shapely 2 the devkit's ``mask_for_lines``
  raises on a divider clipped into several pieces (real maps); for the timing it draws each piece
  as the devkit means to (`riskprep.maps.devkit_line_masks`);
- ``jit``: first-call time in a fresh process with a cold numba cache (compile) and with the warm
  cache (load), each in its own subprocess.
"""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
from bench_common import (
    DEFAULT_SPEC,
    ROOT,
    add_source_options,
    add_town_options,
    add_workdir_option,
    chosen_sources,
    data_sources,
    emit,
    work_folder,
)

FIRST_CALL = """
import sys, time
t0 = time.perf_counter()
from riskprep.sample import SamplePipeline
from riskprep.sources import open_logs
from riskprep.spec import load_spec
t1 = time.perf_counter()
pipeline = SamplePipeline(open_logs(sys.argv[1]), load_spec(sys.argv[2]))
pipeline.rasterizer.map_index(pipeline.logs.sample_location(0))
t2 = time.perf_counter()
pipeline.rasterize(pipeline.context(0))
t3 = time.perf_counter()
print(t1 - t0, t2 - t1, t3 - t2)
"""


def _first_call(logs: Path, spec: Path, cache: str) -> dict:
    env = {**os.environ, "NUMBA_CACHE_DIR": cache}
    out = subprocess.run(
        [sys.executable, "-c", FIRST_CALL, str(logs), str(spec)],
        env=env,
        check=True,
        capture_output=True,
        text=True,
        cwd=ROOT,
    )
    imp, index, first = (float(v) for v in out.stdout.split())
    return {
        "import_s": round(imp, 3),
        "map_index_s": round(index, 3),
        "first_sample_s": round(first, 3),
    }


def _median_of(repeats: int, fn) -> float:
    """Median wall time (s) of ``repeats`` calls of ``fn`` (this machine is noisy)."""
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return float(np.median(times))


def _devkit_frame(nmap, frame, grid, actors, layers) -> None:
    import cv2

    from riskprep.geometry import box_corners_xy
    from riskprep.maps import devkit_patch

    patch, angle = devkit_patch(frame, grid)
    nmap.get_map_mask(patch, angle, layers, canvas_size=(grid.height, grid.width))

    corners = box_corners_xy(actors.xy, actors.length, actors.width, actors.yaw)
    px = np.stack(
        [(corners[..., 0] - grid.x_min) / grid.res, (grid.y_max - corners[..., 1]) / grid.res], -1
    )
    for g in (0, 1, 2):
        mask = np.zeros((grid.height, grid.width), np.uint8)
        polys = [
            np.round(p).astype(np.int32) for p, k in zip(px, actors.group, strict=True) if k == g
        ]
        if polys:
            cv2.fillPoly(mask, polys, 1)


def bench_source(data, spec, spec_path: Path, samples: int, repeats: int) -> None:
    """The four lines of one data source (`bench_common.data_sources`)."""
    from nuscenes.map_expansion.map_api import NuScenesMap

    from riskprep.fields import EgoPose, frame_channels, map_context
    from riskprep.maps import devkit_line_masks
    from riskprep.sample import SamplePipeline
    from riskprep.sources import open_logs
    from riskprep.spec import MAP_LAYERS
    from riskprep.states import actor_states, ego_states, planning_frame

    logs = open_logs(data.logs)
    pipeline = SamplePipeline(logs, spec)
    fr = pipeline.rasterizer

    def rasterize(r: int) -> dict:
        return pipeline.rasterize(pipeline.context(r))

    rows = np.linspace(0, len(logs.sample_tokens) - 1, samples).astype(int)
    locations = sorted({logs.sample_location(int(r)) for r in rows})
    # map index of every location (built once, as a build's work unit does), then JIT warm-up
    vertices = {loc: len(fr.map_index(loc).packed.xy) for loc in locations}
    rasterize(int(rows[0]))
    n_actors = np.mean(
        [len(actor_states(logs, int(r), planning_frame(logs, int(r))).rows) for r in rows]
    )

    per_sample = _median_of(repeats, lambda: [rasterize(int(r)) for r in rows]) / len(rows)
    amortized = per_sample / spec.time.history
    emit(
        {
            "bench": "raster_sample",
            **data.fields,
            "samples": len(rows),
            "ms_per_sample": round(per_sample * 1e3, 3),
            "ms_per_frame_amortized": round(per_sample * 1e3 / spec.time.history, 3),
            "history": spec.time.history,
            "channels": len(spec.channels.risk),
            "grid": [spec.grid.height, spec.grid.width],
            "actors_per_frame": round(float(n_actors), 1),
            "map_vertices": sum(vertices.values()),
            "map_vertices_per_location": vertices,
            "target_ms_per_frame": 2.0,
        }
    )

    contexts = []
    for r in rows:
        frame = planning_frame(logs, int(r))
        ego = ego_states(logs, np.array([r]), frame)
        contexts.append(
            (
                int(r),
                frame,
                actor_states(logs, int(r), frame),
                EgoPose(ego.xy[0], float(ego.yaw[0]), ego.velocity[0]),
            )
        )

    def one_frame() -> None:
        for r, frame, actors, pose in contexts:
            ctx = map_context(fr.map_raster(r, frame), spec)
            frame_channels(ctx, actors, pose, fr.grid, spec, spec.channels.risk)

    ours = _median_of(repeats, one_frame) / len(contexts)
    emit(
        {
            "bench": "raster_frame",
            **data.fields,
            "ms_per_frame": round(ours * 1e3, 3),
            "target_ms": 2.0,
            "what": "map layers + every channel of one frame, nothing shared",
        }
    )

    # the devkit baseline on the same frames, each with the map of its sample's location
    nmaps = {loc: NuScenesMap(dataroot=str(data.dataroot), map_name=loc) for loc in locations}
    devkit_layers = [m for m in MAP_LAYERS if m != "road_edge"]
    frames = [(nmaps[logs.sample_location(r)], f, a) for r, f, a, _ in contexts]
    with devkit_line_masks():
        for loc in locations:  # warm-up: each map's first call
            nmap, f, a = next(c for c in frames if c[0] is nmaps[loc])
            _devkit_frame(nmap, f, fr.grid, a, devkit_layers)
        devkit = _median_of(
            repeats,
            lambda: [_devkit_frame(m, f, fr.grid, a, devkit_layers) for m, f, a in frames],
        ) / len(frames)
    emit(
        {
            "bench": "devkit_frame",
            **data.fields,
            "ms_per_frame": round(devkit * 1e3, 3),
            "what": "get_map_mask(8 layers) + cv2.fillPoly occupancy of the same actors",
            "maps": len(nmaps),
            "speedup": round(devkit / ours, 1),
            "speedup_amortized": round(devkit / amortized, 1),
            "target_speedup": 20,
        }
    )

    with tempfile.TemporaryDirectory() as cache:
        cold = _first_call(data.logs, spec_path, cache)
        warm = _first_call(data.logs, spec_path, cache)
    emit({"bench": "jit", **data.fields, "cold_cache": cold, "warm_cache": warm})


def main() -> None:
    p = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    add_town_options(p, 6, "6x4")
    p.add_argument("--spec", type=Path, default=DEFAULT_SPEC)
    p.add_argument("--samples", type=int, default=60, help="samples timed per source")
    p.add_argument("--repeats", type=int, default=5, help="timed passes; the median is reported")
    add_workdir_option(p)
    add_source_options(p)
    args = p.parse_args()
    names = chosen_sources(p, args)
    os.sched_setaffinity(0, {min(os.sched_getaffinity(0))})
    from riskprep.spec import load_spec

    spec = load_spec(args.spec)
    with work_folder(args.workdir) as work:
        for _, data in data_sources(args, names, work):
            bench_source(data, spec, args.spec, args.samples, args.repeats)


if __name__ == "__main__":
    main()
