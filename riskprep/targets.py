"""World-model targets on the risk grid (paper sec. III-C, `riskprep.schema`).

For a sample at keyframe t = 0 and its future keyframes t = 1..T, in its planning frame, over the
dynamic actors (vehicles, pedestrians, cyclists):

- ``occ`` (T+1, H, W): any-actor occupancy (union of footprints) at t = 0..T;
- ``flow`` (T, 2, H, W) float32: for cells occupied at t by an instance also annotated at t-1, the
  backward displacement x - x' (metres, (dx, dy)) of its rigid motion from t-1 to t; ``flow_mask``
  marks those cells (where instances overlap, the later one in table order wins);
- ``source`` (T, H, W): cells occupied at t not explained by transport from inside the grid at
  t-1 (the instance appears, or comes from outside the grid);
- ``sink`` (T, H, W): cells occupied at t-1 whose occupant is gone at t (disappears or leaves the
  grid), at their t-1 location, which a zero-flow warp leaves in place;
- ``risk_fut`` (T, C_f, H, W): the DRF channels ``channels.risk_future`` at t = 1..T, with the GT
  ego future as the ego of the TTC field.

Future keyframes past the end of the scene are all zero (``ego_fut_mask`` marks them).
"""

from __future__ import annotations

import numpy as np

from riskprep.context import SampleContext
from riskprep.fields import EgoPose, footprints, frame_channels
from riskprep.raster.flow import transport_targets
from riskprep.raster.grid import RasterGrid
from riskprep.sources.base import DYNAMIC, CanonicalLogs, in_groups
from riskprep.spec import CacheSpec
from riskprep.states import ActorStates, EgoFuture, instance_slots


def _box_rows(a: ActorStates) -> np.ndarray:
    return np.column_stack([a.xy, a.yaw, a.length, a.width]).astype(np.float64)


def _matched(a: ActorStates, b: ActorStates) -> np.ndarray:
    """Rows of b's boxes for a's instances (NaN where a's instance is not in b)."""
    out = np.full((len(a.rows), 5), np.nan)
    slot, found = instance_slots(b.instance, a.instance)
    out[found] = _box_rows(b)[slot[found]]
    return out


def world_targets(
    logs: CanonicalLogs,
    rows: np.ndarray,
    ctx: SampleContext,
    ego: EgoFuture,
    grid: RasterGrid,
    spec: CacheSpec,
) -> dict[str, np.ndarray]:
    """Targets of one sample; ``rows`` (T+1,) are the keyframes t = 0..T (-1 past the scene end)."""
    t_n, h, w = len(rows) - 1, grid.height, grid.width
    occ = np.zeros((t_n + 1, h, w), dtype=np.uint8)
    flow = np.zeros((t_n, 2, h, w), dtype=np.float32)
    flow_mask = np.zeros((t_n, h, w), dtype=np.uint8)
    source = np.zeros((t_n, h, w), dtype=np.uint8)
    sink = np.zeros((t_n, h, w), dtype=np.uint8)
    risk_fut = np.zeros((t_n, len(spec.channels.risk_future), h, w), dtype=np.float32)
    states: list[ActorStates | None] = []
    mask = np.zeros((h, w))  # footprint work array
    for t, r in enumerate(rows):
        if r < 0:
            states.append(None)
            continue
        everything = ctx.actors(logs, int(r))
        dyn = everything.select(in_groups(everything.group, DYNAMIC))
        states.append(dyn)
        occ[t] = footprints(dyn, grid, mask) > 0
        if t >= 1:
            pose = EgoPose(ego.xy[t - 1], float(ego.yaw[t - 1]), _ego_velocity(ego, t - 1, spec))
            channels = spec.channels.risk_future
            frame_channels(ctx.maps, everything, pose, grid, spec, channels, risk_fut[t - 1])
    for t in range(1, t_n + 1):
        now, before = states[t], states[t - 1]
        if now is None or before is None:
            continue
        transport_targets(
            flow[t - 1],
            flow_mask[t - 1],
            source[t - 1],
            _box_rows(now),
            _matched(now, before),
            True,
            grid.x_min,
            grid.y_max,
            grid.res,
        )
        transport_targets(
            flow[t - 1],
            flow_mask[t - 1],
            sink[t - 1],
            _box_rows(before),
            _matched(before, now),
            False,
            grid.x_min,
            grid.y_max,
            grid.res,
        )
    return {
        "occ": occ,
        "flow": flow,
        "flow_mask": flow_mask,
        "source": source,
        "sink": sink,
        "risk_fut": risk_fut,
    }


def _ego_velocity(ego: EgoFuture, k: int, spec: CacheSpec) -> np.ndarray:
    """GT ego velocity at future step k from the previous future waypoint (the origin before
    step 0)."""
    prev = ego.xy[k - 1] if k > 0 else np.zeros(2)
    return (ego.xy[k] - prev) / spec.time.keyframe_interval
