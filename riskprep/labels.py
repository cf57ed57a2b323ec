"""Planning labels and world-model targets of one sample (`riskprep.schema`), planning frame.

- ``ego_hist`` (T_h, 6): lidar-origin x, y, cos/sin of the vehicle heading, vx, vy from pose
  differences (past only). History frames before the scene start are extrapolated backward at the
  earliest known velocity with the earliest heading held (VAD extrapolates likewise); a keyframe
  without a previous one (the scene's first) takes that velocity too, 0 if none is known.
- ``ego_fut`` (T, 3) float64 + ``ego_fut_mask``: the GT lidar-origin path (x, y, heading) of the
  next keyframes, the last valid pose repeated past the scene end.
- ``command``: the VAD rule on the GT future (0 right, 1 left, 2 straight).
- ``candidates`` (K, T, 3): candidates 0..P-1 are the codebook prototypes of the sample's
  (speed bin, command) group, most frequent first, added to the straight constant-speed reference;
  the last ``len(candidates.slow_factors)`` candidates are kinematic: the reference at
  ``slow_factors`` times the current speed (default half speed, then standing still). They are there
  because the codebook reproduces typical GT motion, while in a hazard the useful fallbacks are to
  slow down or to stay, which the planner must always be able to choose. Headings follow the path
  (`riskprep.trajectory.path_headings`).
- ``cand_coll`` (K, T) + mask: the candidate ego footprint (``ego.length`` x ``ego.width``, rotated
  by the candidate heading, centre ``ego.lidar_offset`` ahead of the waypoint) intersects a GT
  object box (any annotated object, static ones included) at that future keyframe; exact
  separating-axis test. The mask is the future keyframe's existence.
- ``cand_err`` (K, 3): mean L2 to the GT future over the valid steps up to 1 / 2 / 3 s.
- ``actors`` (A_max, T_h, F) + mask: the A_max nearest dynamic actors annotated now within
  ``actors.radius`` (nearest first, ties by instance), their states at each history keyframe
  (features `riskprep.schema.ACTOR_FEATURES`; unknown velocity 0; mask 0 where not annotated or
  before the scene start).
- ``fut_boxes`` (B, T+1, 6) + mask + ``fut_boxes_class``: every annotated object (static ones
  included) within ``actors.box_radius`` of the lidar origin at some keyframe t = 0..T, nearest
  first, at every keyframe, with its category code and lidar point count: enough for the VAD,
  SparseDrive and UniAD protocols. Objects beyond ``actors.max_boxes`` are dropped and counted
  (``n_boxes_dropped``).
- ``occ, flow, flow_mask, source, sink, risk_fut``: `riskprep.targets.world_targets`.
"""

from __future__ import annotations

import numpy as np

from riskprep.codebook import Codebook
from riskprep.context import SampleContext
from riskprep.geometry import Frame
from riskprep.raster.collide import footprint_collisions
from riskprep.raster.grid import RasterGrid
from riskprep.schema import ACTOR_FEATURES, BOX_FEATURES
from riskprep.sources.base import CYCLIST, DYNAMIC, PEDESTRIAN, VEHICLE, CanonicalLogs, in_groups
from riskprep.spec import CacheSpec
from riskprep.states import (
    ego_future,
    ego_speed_heading,
    ego_states,
    future_rows,
    history_rows,
    instance_slots,
)
from riskprep.targets import world_targets
from riskprep.trajectory import command_of, path_headings, prefix_errors, reference_path


def ego_history(logs: CanonicalLogs, row: int, frame: Frame, spec: CacheSpec) -> np.ndarray:
    """(T_h, 6) float32 ego history, oldest first (see the module docstring)."""
    rows = history_rows(logs, row, spec.time.history)
    # index of the earliest real keyframe (padding repeats it)
    first = int(np.sum(rows == rows[0])) - 1
    states = ego_states(logs, rows, frame)
    known = np.flatnonzero(np.isfinite(states.velocity[:, 0]))
    v_ref = states.velocity[known[0]] if len(known) else np.zeros(2)  # earliest known velocity
    vel = np.where(np.isfinite(states.velocity), states.velocity, v_ref)
    xy, yaw = states.xy.copy(), states.yaw.copy()
    for k in range(first):  # before the scene start: constant-velocity extrapolation
        xy[k] = xy[first] - (first - k) * spec.time.keyframe_interval * v_ref
        yaw[k] = yaw[first]
    return np.column_stack([xy, np.cos(yaw), np.sin(yaw), vel]).astype(np.float32)


def candidate_set(
    speed: float, heading: float, command: int, codebook: Codebook, spec: CacheSpec
) -> np.ndarray:
    """(K, T, 3) float64 candidates (x, y, heading); order in the module docstring."""
    steps, dt = spec.time.future, spec.time.keyframe_interval
    ref = reference_path(speed, heading, steps, dt)
    paths = [ref + res for res in codebook.residuals(speed, command)]
    paths += [reference_path(f * speed, heading, steps, dt) for f in spec.candidates.slow_factors]
    xy = np.stack(paths)
    return np.concatenate([xy, path_headings(xy, heading)[..., None]], axis=-1)


def _actor_features(
    logs: CanonicalLogs, ctx: SampleContext, spec: CacheSpec
) -> tuple[np.ndarray, np.ndarray]:
    a_max, th = spec.actors.max_actors, spec.time.history
    feats = np.zeros((a_max, th, len(ACTOR_FEATURES)), dtype=np.float32)
    mask = np.zeros((a_max, th), dtype=np.uint8)
    now = ctx.actors(logs, ctx.row)
    dist = np.hypot(now.xy[:, 0], now.xy[:, 1])
    keep = in_groups(now.group, DYNAMIC) & (dist <= spec.actors.radius)
    chosen = now.instance[keep][np.lexsort((now.instance[keep], dist[keep]))[:a_max]]
    rows = history_rows(logs, ctx.row, th)
    # group code -> one-hot columns
    onehot = np.zeros((len(ACTOR_FEATURES) - 8, 4), dtype=np.float32)
    onehot[0, VEHICLE], onehot[1, PEDESTRIAN], onehot[2, CYCLIST] = 1.0, 1.0, 1.0
    for k, r in enumerate(rows):
        if k + 1 < th and r == rows[k + 1]:
            continue  # a repeated row stands for a keyframe before the scene start
        st = ctx.actors(logs, int(r))
        slot, found = instance_slots(chosen, st.instance)
        if not found.any():
            continue
        s, sel = slot[found], found
        vel = np.where(np.isfinite(st.velocity[sel]), st.velocity[sel], 0.0)
        feats[s, k, :8] = np.column_stack(
            [
                st.xy[sel],
                np.cos(st.yaw[sel]),
                np.sin(st.yaw[sel]),
                vel,
                st.length[sel],
                st.width[sel],
            ]
        )
        feats[s, k, 8:] = onehot[:, st.group[sel]].T
        mask[s, k] = 1
    return feats, mask


def _object_boxes(logs: CanonicalLogs, rows: np.ndarray, ctx: SampleContext):
    """All objects at keyframes ``rows`` (t = 0..T): (N, T+1, 5) boxes, mask, category, lidar
    points."""
    per_t = [ctx.actors(logs, int(r)) if r >= 0 else None for r in rows]
    instances = np.unique(np.concatenate([st.instance for st in per_t if st is not None]))
    n, t_n = len(instances), len(rows)
    boxes = np.zeros((n, t_n, 5))
    pts = np.zeros((n, t_n))
    mask = np.zeros((n, t_n), dtype=np.uint8)
    category = np.full(n, -1, dtype=np.int16)
    for t, st in enumerate(per_t):
        if st is None:
            continue
        k = np.searchsorted(instances, st.instance)
        boxes[k, t] = np.column_stack([st.xy, st.yaw, st.length, st.width])
        pts[k, t] = st.lidar_pts
        mask[k, t] = 1
        category[k] = logs.box_category[st.rows]
    return boxes, mask, category, pts


class Labeller:
    """Labels and targets of samples of one canonical-logs folder for one spec and codebook."""

    def __init__(
        self,
        logs: CanonicalLogs,
        spec: CacheSpec,
        codebook: Codebook,
    ) -> None:
        self.logs, self.spec, self.codebook = logs, spec, codebook
        self.grid = RasterGrid.from_spec(spec.grid)

    def label(self, ctx: SampleContext) -> dict[str, np.ndarray]:
        """Every label and target of `riskprep.schema` for the sample of ``ctx``."""
        logs, spec, row, frame = self.logs, self.spec, ctx.row, ctx.frame
        t_n = spec.time.future
        fut = ego_future(logs, row, frame, t_n)
        command = command_of(fut.xy, fut.mask)
        speed, heading = ego_speed_heading(logs, row, frame)
        cands = candidate_set(speed, heading, command, self.codebook, spec)
        rows = np.r_[row, future_rows(logs, row, t_n)]
        boxes, box_mask, category, pts = _object_boxes(logs, rows, ctx)
        e = spec.ego
        coll = footprint_collisions(
            np.ascontiguousarray(cands[..., :2]),
            np.ascontiguousarray(cands[..., 2]),
            e.length,
            e.width,
            e.lidar_offset,
            np.ascontiguousarray(boxes[:, 1:]),
            np.ascontiguousarray(box_mask[:, 1:]),
        )
        horizons = tuple(int(round(s / spec.time.keyframe_interval)) for s in (1.0, 2.0, 3.0))
        actors, actors_mask = _actor_features(logs, ctx, spec)
        out = {
            "ego_hist": ego_history(logs, row, frame, spec),
            "ego_fut": np.column_stack([fut.xy, fut.yaw]),
            "ego_fut_mask": fut.mask,
            "command": np.uint8(command),
            "candidates": cands.astype(np.float32),
            "cand_coll": coll * fut.mask[None, :],
            "cand_coll_mask": np.repeat(fut.mask[None, :], len(cands), axis=0),
            "cand_err": prefix_errors(cands[..., :2], fut.xy, fut.mask, horizons).astype(
                np.float32
            ),
            "actors": actors,
            "actors_mask": actors_mask,
            **self._fut_boxes(boxes, box_mask, category, pts),
            **world_targets(logs, rows, ctx, fut, self.grid, spec),
        }
        return out

    def _fut_boxes(self, boxes, mask, category, pts) -> dict[str, np.ndarray]:
        spec = self.spec
        nb, t1 = spec.actors.max_boxes, boxes.shape[1]
        dist = np.where(mask > 0, np.hypot(boxes[..., 0], boxes[..., 1]), np.inf).min(axis=1)
        near = np.flatnonzero(dist <= spec.actors.box_radius)
        near = near[np.argsort(dist[near], kind="stable")]
        keep = near[:nb]
        out = np.zeros((nb, t1, len(BOX_FEATURES)), dtype=np.float32)
        out[: len(keep), :, :5] = boxes[keep]
        out[: len(keep), :, 5] = pts[keep]
        out_mask = np.zeros((nb, t1), dtype=np.uint8)
        out_mask[: len(keep)] = mask[keep]
        cls = np.full(nb, -1, dtype=np.int16)
        cls[: len(keep)] = category[keep]
        return {
            "fut_boxes": out,
            "fut_boxes_mask": out_mask,
            "fut_boxes_class": cls,
            "n_boxes_dropped": np.int32(len(near) - len(keep)),
        }
