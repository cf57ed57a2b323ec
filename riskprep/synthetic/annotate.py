"""From simulated tracks to keyframe annotations, the way a nuScenes annotator would see them.

At each keyframe (its jittered timestamp, states interpolated between simulation steps) every
object within the annotation range of the lidar is a candidate. Its *visible fraction* is the
share of its angular extent, seen from the lidar, not covered by closer objects taller than
`OCCLUDER_HEIGHT`. ``num_lidar_pts`` follows the density of a 32-beam lidar on the box face
(`POINT_DENSITY` / d^2 per m^2) times the visible fraction with a little deterministic noise, so
it falls with distance and is 0 for hidden boxes; ``visibility`` bins the visible fraction,
lowered with range. Objects with no lidar point beyond `ZERO_POINT_RANGE` are not annotated:
tracks then have natural gaps (occlusion, leaving and re-entering the range). Each scene is
guaranteed one instance annotated only once and one track with a gap long enough that the
devkit's ``box_velocity`` is NaN at its edges.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from riskprep.geometry import box_corners_xy, wrap_angle

from .actors import CYCLE_CATEGORIES
from .config import SIM_DT
from .scenario import EGO_CENTRE_AHEAD, SceneTracks

POINT_DENSITY = 7400.0
"""Lidar returns per m^2 of surface facing the sensor at 1 m (scales with 1/d^2)."""
OCCLUDER_HEIGHT = 1.2
"""Objects at least this tall (m) hide what is behind them."""
ZERO_POINT_RANGE = 30.0
"""Boxes without lidar points are annotated only within this distance, m."""
RAYS = 9
"""Rays per object for the visible fraction."""
GAP_KEYFRAMES = 6
"""Length of the guaranteed annotation gap, keyframes (3 s: NaN velocity on both edges)."""


@dataclass(frozen=True)
class SceneAnnotations:
    """Keyframe poses and boxes of one scene.

    Attributes:
        ego_pose: (K, 3) ego pose (rear axle) x, y (m) and yaw (rad) per keyframe.
        ego_speed: (K,) m/s.
        keyframe: (A,) keyframe index of each annotation; ``actor``: (A,) actor column.
        centre: (A, 3) box centre, m (z = half the height). size: (A, 3) width, length, height, m.
        yaw: (A,) rad. velocity: (A, 2) simulated velocity, m/s.
        lidar_pts, radar_pts: (A,) int. visibility: (A,) '1'..'4'. attributes: (A,) attribute names.
        distance: (A,) range from the lidar, m.
        crossing: (A,) a pedestrian on the road (crossing).
        forced_single, forced_gap: whether the guaranteed single annotation / gap had to be made.
    """

    ego_pose: np.ndarray
    ego_speed: np.ndarray
    keyframe: np.ndarray
    actor: np.ndarray
    centre: np.ndarray
    size: np.ndarray
    yaw: np.ndarray
    velocity: np.ndarray
    lidar_pts: np.ndarray
    radar_pts: np.ndarray
    visibility: np.ndarray
    attributes: tuple[tuple[str, ...], ...]
    distance: np.ndarray
    crossing: np.ndarray
    forced_single: bool
    forced_gap: bool


@dataclass(frozen=True)
class States:
    """Simulated states interpolated at K arbitrary times (between `SIM_DT` steps).

    Attributes:
        ego_pose: (K, 3) ego pose (rear axle) x, y (m), yaw (rad). ego_speed: (K,) m/s.
        x, y, yaw, speed: (K, N) actor box centres (m), yaws (rad), speeds (m/s); NaN where an
            actor does not exist. on_road: (K, N) bool (either neighbouring step).
    """

    ego_pose: np.ndarray
    ego_speed: np.ndarray
    x: np.ndarray
    y: np.ndarray
    yaw: np.ndarray
    speed: np.ndarray
    on_road: np.ndarray


def states_at(tracks: SceneTracks, times: np.ndarray) -> States:
    """The states of ``tracks`` at ``times`` (s from the scene start): positions and speeds
    linear between simulation steps, yaws along the shorter arc."""
    pos = np.clip(times / SIM_DT, 0, len(tracks.times) - 1 - 1e-9)
    i0 = np.floor(pos).astype(np.int64)
    f = pos - i0
    ego = tracks.ego
    ex, ey, espd = _interp(ego[:, 0], i0, f), _interp(ego[:, 1], i0, f), _interp(ego[:, 3], i0, f)
    eyaw = ego[i0, 2] + f * wrap_angle(ego[i0 + 1, 2] - ego[i0, 2])
    c, s = np.cos(eyaw), np.sin(eyaw)
    return States(
        ego_pose=np.stack([ex - EGO_CENTRE_AHEAD * c, ey - EGO_CENTRE_AHEAD * s, eyaw], -1),
        ego_speed=espd,
        x=_interp(tracks.x, i0, f),
        y=_interp(tracks.y, i0, f),
        yaw=tracks.yaw[i0] + f[:, None] * wrap_angle(tracks.yaw[i0 + 1] - tracks.yaw[i0]),
        speed=_interp(tracks.speed, i0, f),
        on_road=tracks.on_road[i0] | tracks.on_road[i0 + 1],
    )


def _interp(a: np.ndarray, i0: np.ndarray, f: np.ndarray) -> np.ndarray:
    return (
        a[i0] + f[:, None] * (a[i0 + 1] - a[i0]) if a.ndim == 2 else a[i0] + f * (a[i0 + 1] - a[i0])
    )


def visible_fraction(
    origin: np.ndarray,
    centre: np.ndarray,
    length: np.ndarray,
    width: np.ndarray,
    yaw: np.ndarray,
    occluder: np.ndarray,
) -> np.ndarray:
    """(N,) share of each box's angular extent seen from ``origin`` (2,) not hidden behind a
    closer box flagged in ``occluder`` (N,) bool; boxes are (N, 2) centres, sizes and yaws."""
    n = len(centre)
    if not n:
        return np.zeros(0)
    corners = box_corners_xy(centre, length, width, yaw) - origin
    rel = centre - origin
    dist = np.hypot(rel[:, 0], rel[:, 1])
    bearing = np.arctan2(rel[:, 1], rel[:, 0])
    off = wrap_angle(np.arctan2(corners[..., 1], corners[..., 0]) - bearing[:, None])
    lo, hi = off.min(axis=1), off.max(axis=1)
    # (N, R)
    rays = bearing[:, None] + lo[:, None] + (hi - lo)[:, None] * (np.arange(RAYS) + 0.5) / RAYS
    rel_rays = wrap_angle(rays[None] - bearing[:, None, None])  # (occluder, target, ray)
    inside = (rel_rays >= lo[:, None, None]) & (rel_rays <= hi[:, None, None])
    closer = (dist[:, None] < dist[None, :] - 0.5) & occluder[:, None]
    hidden = (inside & closer[:, :, None]).any(axis=0)
    return 1.0 - hidden.mean(axis=1)


def annotate_scene(
    tracks: SceneTracks,
    times: np.ndarray,
    lidar_offset: np.ndarray,
    range_m: float,
    rng: np.random.Generator,
) -> SceneAnnotations:
    """Annotations at keyframe ``times`` (s from the scene start) of one simulated scene.

    ``lidar_offset`` is the lidar's (x, y) in the ego frame (from the calibration), m."""
    st = states_at(tracks, times)
    pose, x, y, yaw = st.ego_pose, st.x, st.y, st.yaw
    c, s = np.cos(pose[:, 2]), np.sin(pose[:, 2])
    lx, ly = lidar_offset
    lidar = pose[:, :2] + np.stack([c * lx - s * ly, s * lx + c * ly], -1)
    speed, on_road = st.speed, st.on_road
    sizes = tracks.sizes
    occluder = sizes[:, 2] >= OCCLUDER_HEIGHT

    n_k, n_a = x.shape
    keep = np.zeros((n_k, n_a), dtype=bool)
    dist = np.full((n_k, n_a), np.inf)
    vis = np.zeros((n_k, n_a))
    pts = np.zeros((n_k, n_a), dtype=np.int64)
    for k in range(n_k):
        d = np.hypot(x[k] - lidar[k, 0], y[k] - lidar[k, 1])
        cand = np.nonzero(np.isfinite(d) & (d <= range_m))[0]
        if not len(cand):
            continue
        centre = np.stack([x[k, cand], y[k, cand]], -1)
        frac = visible_fraction(
            lidar[k], centre, sizes[cand, 1], sizes[cand, 0], yaw[k, cand], occluder[cand]
        )
        bearing = np.arctan2(centre[:, 1] - lidar[k, 1], centre[:, 0] - lidar[k, 0])
        phi = yaw[k, cand] - bearing
        face = sizes[cand, 2] * (
            sizes[cand, 1] * np.abs(np.sin(phi)) + sizes[cand, 0] * np.abs(np.cos(phi))
        )
        noise = np.exp(rng.normal(0.0, 0.25, size=len(cand)))
        n_pts = np.where(
            frac < 0.05,
            0,
            np.round(POINT_DENSITY * face / np.maximum(d[cand], 2.0) ** 2 * frac * noise),
        )
        dist[k, cand], vis[k, cand], pts[k, cand] = d[cand], frac, n_pts.astype(np.int64)
        keep[k, cand] = (n_pts > 0) | (d[cand] <= ZERO_POINT_RANGE)
    forced_single = _ensure_single(keep, dist, tracks.kinds)
    forced_gap = _ensure_gap(keep, dist, tracks.kinds)

    kf, act = np.nonzero(keep)
    order = np.lexsort((act, kf))
    kf, act = kf[order], act[order]
    d = dist[kf, act]
    score = vis[kf, act] * np.clip(1.0 - 0.3 * (d - 30.0) / 40.0, 0.7, 1.0)
    visibility = np.array(["1", "2", "3", "4"])[np.digitize(score, [0.4, 0.6, 0.8])]
    spd = speed[kf, act]
    cats = [tracks.categories[a] for a in act]
    kinds = [tracks.kinds[a] for a in act]
    moving_vehicle = np.array([k == "vehicle" for k in kinds]) & (spd > 0.3)
    radar = np.where(
        moving_vehicle,
        np.minimum(np.round(np.sqrt(pts[kf, act]) * 0.4) + 1, 30),
        np.where(
            np.array([k in ("vehicle", "parked") for k in kinds]),
            np.round(np.sqrt(pts[kf, act]) * 0.2),
            0,
        ),
    ).astype(np.int64)
    return SceneAnnotations(
        ego_pose=pose,
        ego_speed=st.ego_speed,
        keyframe=kf,
        actor=act,
        centre=np.stack([x[kf, act], y[kf, act], sizes[act, 2] / 2], -1),
        size=sizes[act],
        yaw=yaw[kf, act],
        velocity=np.stack([spd * np.cos(yaw[kf, act]), spd * np.sin(yaw[kf, act])], -1),
        lidar_pts=pts[kf, act],
        radar_pts=radar,
        visibility=visibility,
        attributes=tuple(
            _attributes(cat, kind, v) for cat, kind, v in zip(cats, kinds, spd, strict=True)
        ),
        distance=d,
        crossing=on_road[kf, act] & np.array([k == "pedestrian" for k in kinds], dtype=bool),
        forced_single=forced_single,
        forced_gap=forced_gap,
    )


def _attributes(category: str, kind: str, speed: float) -> tuple[str, ...]:
    if kind == "static":
        return ()
    if category in CYCLE_CATEGORIES:
        return ("cycle.without_rider",) if kind == "parked" else ("cycle.with_rider",)
    if kind == "parked":
        return ("vehicle.parked",)
    if kind == "vehicle":
        return ("vehicle.moving",) if speed > 0.3 else ("vehicle.stopped",)
    return ("pedestrian.moving",) if speed > 0.2 else ("pedestrian.standing",)


def _ensure_single(keep: np.ndarray, dist: np.ndarray, kinds: tuple[str, ...]) -> bool:
    """Make sure one instance is annotated exactly once (keep its farthest sighting of a far
    static object or pedestrian seen only briefly). Returns whether annotations were dropped."""
    count = keep.sum(axis=0)
    if (count == 1).any() or not (count >= 2).any():
        return False
    mean_d = np.where(keep, dist, 0.0).sum(axis=0) / np.maximum(count, 1)
    prefer = np.array([k in ("static", "pedestrian", "parked") for k in kinds]) & (count >= 2)
    pool = np.nonzero(prefer if prefer.any() else count >= 2)[0]
    a = pool[np.lexsort((pool, count[pool], -mean_d[pool]))[0]]
    k_far = int(np.argmax(np.where(keep[:, a], dist[:, a], -1.0)))
    keep[:, a] = False
    keep[k_far, a] = True
    return True


def _ensure_gap(keep: np.ndarray, dist: np.ndarray, kinds: tuple[str, ...]) -> bool:
    """Make sure one track has a gap of at least `GAP_KEYFRAMES` between two annotations: hide
    a distant object for 3 s in the middle of its longest run. Returns whether it had to."""
    n_k = keep.shape[0]
    best, best_key = None, None
    for a in range(keep.shape[1]):
        idx = np.nonzero(keep[:, a])[0]
        if len(idx) >= 2 and (np.diff(idx) > GAP_KEYFRAMES).any():
            return False
        if len(idx) >= GAP_KEYFRAMES + 8 and idx[-1] - idx[0] + 1 == len(idx):
            key = (kinds[a] != "vehicle", -float(np.mean(dist[idx, a])), a)
            if best_key is None or key < best_key:
                best, best_key = a, key
    if best is None:
        return False
    idx = np.nonzero(keep[:, best])[0]
    start = idx[0] + (len(idx) - GAP_KEYFRAMES) // 2
    keep[start : min(start + GAP_KEYFRAMES, n_k), best] = False
    return True
