"""A NAVSIM-style PDM score (PDMS) on nuScenes, from a risk cache, for any planner's plan.

NAVSIM (Dauner et al., NeurIPS 2024) scores a plan by multiplicative penalties for at-fault
collisions (NC) and leaving the drivable area (DAC) and a weighted mean of ego progress (EP), time
to collision within bound (TTC) and comfort (C)::

    PDMS = NC x DAC x (5 EP + 5 TTC + 2 C) / 12

computed here per sample with a complete 3 s future and averaged, from the definitions (NAVSIM's
documentation and paper), on the scene in time of `riskprep.metrics.motion` (the plan at 10 Hz,
the agents along their logged boxes). Every deviation from NAVSIM is in `DEVIATIONS`.

- **NC** ({0, 1/2, 1}): at each step, the ego rectangle (the cache's ego footprint, 4.084 x 1.85 m,
  0.5 m ahead of the waypoint along the heading) against every agent box of that step. A contact
  is at fault when the agent stands (`TRACK_STOPPED`), or the ego's front edge meets it while both
  move, or it is lateral while the ego is off its lane or across lanes (`EgoAreas`); not when the
  ego stands (`EGO_STOPPED`) or the agent is behind (`BEHIND_DEG`, a rear-end of the ego). An agent
  met without fault is ignored from then on. At fault: 0 for vehicles, pedestrians and cyclists,
  1/2 for static objects; NC is the least over the horizon.
- **DAC** ({0, 1}): 0 when a corner of the ego rectangle lies on a cell of the map raster that is
  neither ``drivable_area`` nor ``carpark_area`` at some step.
- **TTC** ({0, 1}): at each step where the ego moves (`TTC_MIN_SPEED`), the rectangle moved on at
  its current velocity by each of `TTC_LOOKAHEAD` seconds against the agents of that later step: 0
  when one is met that is ahead (`AHEAD_DEG`), or not behind while the ego is off its lane.
- **C** ({0, 1}): NAVSIM v1's bounds on the plan (`COMFORT`): longitudinal acceleration, lateral
  acceleration, jerk, longitudinal jerk, yaw rate, yaw acceleration.
- **EP** ([0, 1]): progress along a route. nuScenes has no route: the centreline is the GT future
  path from the origin, extended straight along its last heading (`ROUTE_EXTENSION` m); a plan's
  progress is the arc length between the projections of its first and last ego centre, at least 0;
  it is normalised by the best progress (times its NC x DAC) among the plan, the GT and the cache's
  oracle candidate, 1 where that best is below NAVSIM's `PROGRESS_FLOOR`.

Torch-free; the cache arrays read are in `FIELDS`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np
import shapely

from riskprep.errors import InputError
from riskprep.metrics.motion import DT, AgentTracks, EgoMotion, agent_tracks, ego_motion
from riskprep.metrics.protocols import EGO_LENGTH, EGO_OFFSET, EGO_WIDTH
from riskprep.sources.base import CATEGORIES, CATEGORY_GROUPS
from riskprep.store.reader import RiskCache

WEIGHTS = {"ep": 5.0, "ttc": 5.0, "c": 2.0}
"""NAVSIM's weights of the weighted sub-scores."""
COMFORT = {
    "lon_accel": (-4.05, 2.40),
    "lat_accel": (-4.89, 4.89),
    "jerk": (-8.37, 8.37),
    "lon_jerk": (-4.13, 4.13),
    "yaw_rate": (-0.95, 0.95),
    "yaw_accel": (-1.93, 1.93),
}
"""NAVSIM v1's comfort bounds (m/s^2, m/s^3, rad/s, rad/s^2), open intervals, checked against its
published constants."""
TTC_LOOKAHEAD = (0.0, 0.3, 0.6, 0.9)
"""Seconds the ego is projected ahead at its current velocity (NAVSIM's 0, 3, 6, 9 steps of
0.1 s)."""
TTC_MIN_SPEED = 5e-3
"""m/s: below it the ego counts as standing and has no TTC check (NAVSIM's)."""
EGO_STOPPED = 0.05
"""m/s: a contact of a standing ego is never its fault (nuPlan's)."""
TRACK_STOPPED = 0.1
"""m/s: an agent slower than this stands. nuPlan takes 5e-3 m/s of tracked velocities; the boxes
here are keyframe annotations whose centre jitters by centimetres, so the bound is above that
noise (our choice)."""
AHEAD_DEG = 30.0
"""An agent is ahead when the direction to its centre is within this of the ego's heading."""
BEHIND_DEG = 150.0
"""An agent is behind when that direction is more than this away from the ego's heading."""
PROGRESS_FLOOR = 5.0
"""m: below this best progress every plan's EP is 1 (0 where NC x DAC is 0), NAVSIM's."""
ROUTE_EXTENSION = 60.0
"""m the GT centreline is extended along its last heading (the stand-in for NAVSIM's route)."""
FIELDS = (
    "ego_fut",
    "ego_fut_mask",
    "ego_hist",
    "fut_boxes",
    "fut_boxes_mask",
    "fut_boxes_class",
    "candidates",
    "cand_err",
    "map_layers",
)
"""The cache arrays the PDM score reads."""
SUBSCORES = ("nc", "dac", "ttc", "c", "ep")
DEVIATIONS = (
    ("horizon", "3 s at 10 Hz (the 6 nuScenes waypoints), not NAVSIM's 4 s"),
    ("no tracker", "the plan itself is scored (monotone cubic through the waypoints), no LQR"),
    ("route", "the GT future path extended straight by 60 m stands in for the route centreline"),
    (
        "progress reference",
        "normalised by the best of the plan, the GT and the oracle candidate, not PDM-Closed's",
    ),
    (
        "at-fault rules",
        "lanes from the map raster's lane and divider layers (no lane graph); off-lane replaces "
        "NAVSIM's intersection rule in TTC; stopped agents below 0.1 m/s of keyframe motion",
    ),
    ("maps", "the cache's map raster (its resolution) instead of vector polygons"),
    ("agents", "keyframe boxes (2 Hz) interpolated; beyond 3 s nothing, so TTC looks no further"),
    ("traffic lights", "not modelled (nuScenes has no signal states): no red-light checks"),
    ("DDC", "driving direction compliance has weight 0 in PDMS and is not computed"),
)
"""Every deviation from NAVSIM, one line each (docs/metrics.md lists them)."""


@dataclass(frozen=True)
class PdmsSet:
    """What the PDM score reads of the samples of a split.

    Attributes:
        tokens: (N,) sample tokens. full: (N,) bool, a complete 3 s future (the scored samples).
        gt: (N, 6, 2) GT path. oracle: (N, 6, 2) the candidate of lowest GT 3 s error.
        history: (N, T_h, 6) ``ego_hist``; past_known: (N,) bool, False at a scene's first
            keyframe (no past: its history rows are padding).
        boxes: (N, B, 7, 6) ``fut_boxes``; box_mask: (N, B, 7); fault: (N, B) NC of an at-fault
            contact with each box: 0 for agents, 0.5 for static objects, NaN for empty slots.
        drivable, lanes, dividers: (N, H, W) bool rasters (drivable area or carpark; lanes; lane
            or road dividers), None where the spec has no such layer.
        grid: ``(x_min, y_max, res)`` of the rasters.
    """

    tokens: np.ndarray
    full: np.ndarray
    gt: np.ndarray
    oracle: np.ndarray
    history: np.ndarray
    past_known: np.ndarray
    boxes: np.ndarray
    box_mask: np.ndarray
    fault: np.ndarray
    drivable: np.ndarray | None
    lanes: np.ndarray | None
    dividers: np.ndarray | None
    grid: tuple[float, float, float]


def _union(layers: np.ndarray, names: list[str], wanted: tuple[str, ...]) -> np.ndarray | None:
    idx = [names.index(n) for n in wanted if n in names]
    return (layers[:, idx] > 0).any(axis=1) if idx else None


def load_pdms_set(cache: RiskCache, split: str | None = "val") -> PdmsSet:
    """The `PdmsSet` of every sample of ``split`` (all splits if None)."""
    rows = cache.select(split=split)
    if len(rows) == 0:
        raise InputError(f"{cache.url}: no samples in split {split!r}")
    missing = [f for f in FIELDS if f not in cache.arrays]
    if missing:
        raise InputError(f"{cache.url}: the PDM score reads {', '.join(missing)}, not opened")
    data = cache.read_rows(rows, FIELDS)
    names = list(cache.spec.channels.map)
    layers = data["map_layers"]
    group = np.array([CATEGORY_GROUPS[c] for c in CATEGORIES] + ["empty"], dtype=object)[
        data["fut_boxes_class"]
    ]
    fault = np.where(group == "static", 0.5, np.where(group == "empty", np.nan, 0.0))
    best = data["cand_err"][..., -1].argmin(axis=1)
    g = cache.spec.grid
    return PdmsSet(
        tokens=cache.columns["token"][rows],
        full=data["ego_fut_mask"].astype(bool).all(axis=1),
        gt=data["ego_fut"][..., :2].astype(np.float64),
        oracle=data["candidates"][np.arange(len(rows)), best, :, :2].astype(np.float64),
        history=data["ego_hist"].astype(np.float64),
        past_known=cache.columns["index_in_scene"][rows] > 0,
        boxes=data["fut_boxes"].astype(np.float64),
        box_mask=data["fut_boxes_mask"].astype(bool),
        fault=fault,
        drivable=_union(layers, names, ("drivable_area", "carpark_area")),
        lanes=_union(layers, names, ("lane",)),
        dividers=_union(layers, names, ("lane_divider", "road_divider")),
        grid=(float(g.x_min), float(g.y_max), float(g.resolution)),
    )


# ------------------------------------------------------------------------------------- geometry


def footprints(ego: EgoMotion) -> np.ndarray:
    """(S, 5) the ego rectangle ``(x, y, yaw, length, width)`` at each step."""
    c, s = np.cos(ego.heading), np.sin(ego.heading)
    centre = ego.xy + EGO_OFFSET * np.stack([c, s], -1)
    n = len(ego.heading)
    return np.column_stack([centre, ego.heading, np.full(n, EGO_LENGTH), np.full(n, EGO_WIDTH)])


def corners(rect: np.ndarray) -> np.ndarray:
    """(..., 4, 2) corners of rectangles (..., 5): front left, front right, rear right, rear
    left."""
    c, s = np.cos(rect[..., 2]), np.sin(rect[..., 2])
    fwd = np.stack([c, s], -1) * (rect[..., 3:4] / 2)
    left = np.stack([-s, c], -1) * (rect[..., 4:5] / 2)
    centre = rect[..., :2]
    return np.stack(
        [centre + fwd + left, centre + fwd - left, centre - fwd - left, centre - fwd + left], -2
    )


def rectangles_meet(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Whether closed rectangles ``(x, y, yaw, length, width)`` (broadcast) intersect: the
    separating-axis test on the four edge normals; touching counts."""
    d = b[..., :2] - a[..., :2]
    out = np.ones(np.broadcast_shapes(a.shape[:-1], b.shape[:-1]), dtype=bool)
    ca, sa, cb, sb = np.cos(a[..., 2]), np.sin(a[..., 2]), np.cos(b[..., 2]), np.sin(b[..., 2])
    for nx, ny in ((ca, sa), (-sa, ca), (cb, sb), (-sb, cb)):
        ra = a[..., 3] / 2 * np.abs(ca * nx + sa * ny) + a[..., 4] / 2 * np.abs(-sa * nx + ca * ny)
        rb = b[..., 3] / 2 * np.abs(cb * nx + sb * ny) + b[..., 4] / 2 * np.abs(-sb * nx + cb * ny)
        out &= np.abs(d[..., 0] * nx + d[..., 1] * ny) <= ra + rb
    return out


def bearing_deg(ego: EgoMotion, step: int, point: np.ndarray) -> float:
    """The angle (deg, 0..180) between the ego's heading at ``step`` and the direction from its
    reference point (the waypoint) to ``point``."""
    d = np.asarray(point) - ego.xy[step]
    return abs(
        math.degrees(float(np.angle(np.exp(1j * (math.atan2(d[1], d[0]) - ego.heading[step])))))
    )


def _cells(raster: np.ndarray, grid: tuple[float, float, float], pts: np.ndarray) -> np.ndarray:
    """The raster value at points (..., 2); -1 outside it (unknown)."""
    x_min, y_max, res = grid
    h, w = raster.shape
    col = np.floor((pts[..., 0] - x_min) / res)
    row = np.floor((y_max - pts[..., 1]) / res)
    inside = (row >= 0) & (row < h) & (col >= 0) & (col < w)
    r, c = np.where(inside, row, 0).astype(int), np.where(inside, col, 0).astype(int)
    return np.where(inside, raster[r, c].astype(np.int8), -1)


@dataclass(frozen=True)
class EgoAreas:
    """Where the ego is at each step (the at-fault rules' map context).

    Attributes:
        off_road: (S,) bool, a corner lies on a cell that is neither drivable area nor carpark.
        off_lane: (S,) bool, a corner lies off the lane layer, or the ego's longitudinal centre
            line meets a lane or road divider: the ego is not within one lane.
    """

    off_road: np.ndarray
    off_lane: np.ndarray


def ego_areas(rect: np.ndarray, ps: PdmsSet, i: int) -> EgoAreas:
    """`EgoAreas` of the ego rectangles (S, 5) in sample ``i``'s map raster (outside the raster:
    unknown, never counted)."""
    pts = corners(rect)
    s = len(rect)
    off_road = (
        (_cells(ps.drivable[i], ps.grid, pts) == 0).any(-1)
        if ps.drivable is not None
        else np.zeros(s, bool)
    )
    off_lane = np.zeros(s, bool)
    if ps.lanes is not None:
        off_lane |= (_cells(ps.lanes[i], ps.grid, pts) == 0).any(-1)
    if ps.dividers is not None:
        u = np.linspace(-0.5, 0.5, 5)[None, :, None]
        c, sn = np.cos(rect[:, 2]), np.sin(rect[:, 2])
        axis = rect[:, None, :2] + u * rect[:, None, 3:4] * np.stack([c, sn], -1)[:, None]
        off_lane |= (_cells(ps.dividers[i], ps.grid, axis) == 1).any(-1)
    return EgoAreas(off_road, off_lane)


# ------------------------------------------------------------------------------------ sub-scores


def no_at_fault_collisions(
    ego: EgoMotion, rect: np.ndarray, areas: EgoAreas, agents: AgentTracks, fault: np.ndarray
) -> float:
    """NC of one plan (module docstring)."""
    meets = rectangles_meet(rect[None], agents.boxes) & agents.present  # (N, S)
    score, cleared = 1.0, set()
    for step in range(len(rect)):
        for n in np.flatnonzero(meets[:, step]):
            if n in cleared or not np.isfinite(fault[n]):
                continue
            box = agents.boxes[n, step]
            if ego.speed[step] <= EGO_STOPPED:
                at_fault = False
            elif agents.speed[n, step] < TRACK_STOPPED:
                at_fault = True
            elif bearing_deg(ego, step, box[:2]) > BEHIND_DEG:
                at_fault = False  # the agent runs into the ego from behind
            else:
                front = shapely.LineString(corners(rect[step])[:2])
                hits_front = shapely.intersects(front, shapely.Polygon(corners(box)))
                at_fault = bool(hits_front) or bool(areas.off_lane[step] or areas.off_road[step])
            if at_fault:
                score = min(score, float(fault[n]))
            else:
                cleared.add(n)
    return score


def time_to_collision_within_bound(
    ego: EgoMotion, rect: np.ndarray, areas: EgoAreas, agents: AgentTracks, fault: np.ndarray
) -> float:
    """TTC of one plan (module docstring)."""
    s = len(rect)
    offsets = np.array([int(round(t / DT)) for t in TTC_LOOKAHEAD])
    later = np.arange(s)[:, None] + offsets[None, :]  # (S, L) the step each projection meets
    valid = (later < s) & (ego.speed[:, None] >= TTC_MIN_SPEED)
    later = np.minimum(later, s - 1)
    heading = np.stack([np.cos(ego.heading), np.sin(ego.heading)], -1)
    moved = np.repeat(rect[:, None], len(offsets), axis=1)  # (S, L, 5)
    moved[..., :2] += (heading * ego.speed[:, None])[:, None] * (offsets * DT)[None, :, None]
    meets = rectangles_meet(moved[None], agents.boxes[:, later])  # (N, S, L)
    meets &= agents.present[:, later] & valid[None] & np.isfinite(fault)[:, None, None]
    cleared: set[int] = set()
    for n, step, k in sorted(zip(*np.nonzero(meets), strict=True), key=lambda e: (e[1], e[2])):
        if n in cleared:
            continue
        angle = bearing_deg(ego, step, agents.boxes[n, later[step, k], :2])
        off = areas.off_lane[step] or areas.off_road[step]
        if angle < AHEAD_DEG or (off and angle <= BEHIND_DEG):
            return 0.0
        cleared.add(n)
    return 1.0


def comfortable(ego: EgoMotion) -> float:
    """C of one plan: every `COMFORT` quantity within its bounds at every step."""
    return float(
        all(
            ((lo < getattr(ego, k)) & (getattr(ego, k) < hi)).all()
            for k, (lo, hi) in COMFORT.items()
        )
    )


def route(gt: np.ndarray, history: np.ndarray) -> shapely.LineString:
    """The centreline of `ROUTE_EXTENSION`: the origin, the GT path, and its extension straight
    along the direction of its last 0.5 m or more (the current heading when it barely moves)."""
    path = np.r_[np.zeros((1, 2)), np.asarray(gt, np.float64)]
    path = path[np.r_[True, np.linalg.norm(np.diff(path, axis=0), axis=-1) > 1e-6]]
    far = np.flatnonzero(np.linalg.norm(path - path[-1], axis=-1) >= 0.5)
    d = path[-1] - path[far[-1]] if len(far) else np.array([history[-1, 2], history[-1, 3]])
    d = d / np.linalg.norm(d)
    return shapely.LineString(np.r_[path, path[-1:] + ROUTE_EXTENSION * d])


def progress(rect: np.ndarray, centreline: shapely.LineString) -> float:
    """Raw progress (m, >= 0) of the ego centre from the first to the last step along the route."""
    start, end = (centreline.project(shapely.Point(*rect[k, :2])) for k in (0, -1))
    return max(float(end - start), 0.0)


# ------------------------------------------------------------------------------------ aggregate


def _plan_scores(ps: PdmsSet, i: int, plan: np.ndarray, agents: AgentTracks) -> dict[str, float]:
    ego = ego_motion(plan, ps.history[i], bool(ps.past_known[i]))
    rect = footprints(ego)
    areas = ego_areas(rect, ps, i)
    return {
        "nc": no_at_fault_collisions(ego, rect, areas, agents, ps.fault[i]),
        "dac": float(not areas.off_road.any()),
        "ttc": time_to_collision_within_bound(ego, rect, areas, agents, ps.fault[i]),
        "c": comfortable(ego),
        "progress": progress(rect, route(ps.gt[i], ps.history[i])),
    }


def reference_progress(ps: PdmsSet, keep: np.ndarray) -> np.ndarray:
    """(n,) the best NC x DAC-weighted progress of the references (the GT and the oracle
    candidate) of the samples at positions ``keep``: what every plan's EP is normalised with
    (together with its own), computed once for all planners."""
    out = np.empty(len(keep))
    for j, i in enumerate(keep):
        agents = agent_tracks(ps.boxes[i], ps.box_mask[i])
        refs = [_plan_scores(ps, int(i), p, agents) for p in (ps.gt[i], ps.oracle[i])]
        out[j] = max(r["progress"] * r["nc"] * r["dac"] for r in refs)
    return out


def sample_pdms(ps: PdmsSet, i: int, plan: np.ndarray, reference: float) -> dict[str, float]:
    """The PDM score and its sub-scores of ``plan`` (6, 2) for sample ``i``, ``reference`` its
    `reference_progress` (module docstring)."""
    own = _plan_scores(ps, i, plan, agent_tracks(ps.boxes[i], ps.box_mask[i]))
    multiplier = own["nc"] * own["dac"]
    best = max(own["progress"] * multiplier, reference)
    ep = own["progress"] * multiplier / best if best > PROGRESS_FLOOR else float(multiplier > 0)
    out = {k: own[k] for k in ("nc", "dac", "ttc", "c")} | {"ep": ep}
    total = sum(WEIGHTS.values())
    out["pdms"] = (
        multiplier
        * (WEIGHTS["ep"] * ep + WEIGHTS["ttc"] * out["ttc"] + WEIGHTS["c"] * out["c"])
        / total
    )
    return out


def pdms_table(
    ps: PdmsSet, keep: np.ndarray, pred: np.ndarray, reference: np.ndarray | None = None
) -> np.ndarray:
    """(n, 6) per-sample ``nc, dac, ttc, c, ep, pdms`` of predictions (n, 6, 2) of the samples at
    positions ``keep`` (``reference``: their `reference_progress`, computed when None)."""
    reference = reference_progress(ps, keep) if reference is None else reference
    rows = [
        sample_pdms(ps, int(i), p, float(r)) for i, p, r in zip(keep, pred, reference, strict=True)
    ]
    return np.array([[r[k] for k in (*SUBSCORES, "pdms")] for r in rows]).reshape(-1, 6)


def pdms_summary(per_sample: np.ndarray) -> dict[str, Any]:
    """The means of `pdms_table` rows: ``pdms`` and each sub-score."""
    n = len(per_sample)
    means = per_sample.mean(axis=0) if n else np.full(6, np.nan)
    return {k: float(v) for k, v in zip((*SUBSCORES, "pdms"), means, strict=True)}
