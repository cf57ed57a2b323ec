"""Actor and ego states at a keyframe, expressed in a sample's planning frame.

Velocities used as *inputs* (risk fields, actor and ego histories) come from backward differences
of past keyframes only: the devkit's centred ``box_velocity`` looks one keyframe into the future,
which would leak the answer into the current risk field. An actor without an annotation at the
previous keyframe, or with a gap longer than `MAX_TIME_DIFF`, has velocity NaN ("unknown").

The planning frame (`planning_frame`) is a sample's LIDAR_TOP frame (x right, y forward), built
from the sample's ego pose and its ``lidar_translation`` / ``lidar_rotation`` (sensor -> ego). A
source without a LIDAR_TOP record writes a nominal planning sensor there instead: Argoverse 2's
`riskprep.sources.av2.PLANNING_TRANSLATION` / `PLANNING_ROTATION` (nuScenes' LIDAR_TOP position
on a rear-axle ego frame with x forward, turned by -90 deg yaw to x right, y forward).
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache

import numpy as np

from riskprep.geometry import Frame, lidar_origin_global, sensor_frame
from riskprep.sources.base import CanonicalLogs

MAX_TIME_DIFF = 1.5
"""Seconds; the devkit's one-sided limit for a velocity estimate."""


@dataclass(frozen=True)
class ActorStates:
    """Boxes of one keyframe in a planning frame. All arrays (N,) unless noted.

    Attributes:
        rows: box rows in the canonical boxes table.
        instance: integer instance ids.
        group: group codes (index into riskprep.sources.base.GROUPS).
        xy: (N, 2) box centres, metres.
        yaw: headings, radians CCW from +x.
        length, width: metres (length along the heading).
        velocity: (N, 2) m/s from past keyframes, NaN where unknown.
        lidar_pts: lidar point counts.
    """

    rows: np.ndarray
    instance: np.ndarray
    group: np.ndarray
    xy: np.ndarray
    yaw: np.ndarray
    length: np.ndarray
    width: np.ndarray
    velocity: np.ndarray
    lidar_pts: np.ndarray

    def select(self, mask: np.ndarray) -> ActorStates:
        return ActorStates(*(getattr(self, f)[mask] for f in self.__dataclass_fields__))


def instance_slots(keys: np.ndarray, values: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """For each instance id in ``values``: its position in ``keys`` (unique ids) and whether it
    is there."""
    if len(keys) == 0:
        return np.zeros(len(values), dtype=np.int64), np.zeros(len(values), dtype=bool)
    order = np.argsort(keys)
    pos = np.clip(np.searchsorted(keys[order], values), 0, len(keys) - 1)
    return order[pos], keys[order][pos] == values


def planning_frame(logs: CanonicalLogs, row: int) -> Frame:
    """Global -> LIDAR_TOP frame of the keyframe at table row ``row``."""
    return sensor_frame(logs.ego_t[row], logs.ego_q[row], logs.lidar_t[row], logs.lidar_q[row])


@lru_cache(maxsize=4)
def past_box_velocity(logs: CanonicalLogs) -> np.ndarray:
    """(M, 3) global velocity of every box from its annotation at the previous keyframe, or NaN."""
    n_inst = int(logs.box_instance.max()) + 1 if len(logs.box_instance) else 1
    box_row = np.repeat(np.arange(len(logs.sample_tokens)), logs.box_end - logs.box_start)
    keys = box_row * n_inst + logs.box_instance
    order = np.argsort(keys, kind="stable")
    prev = logs.prev_row[box_row]
    want = np.where(prev >= 0, prev * n_inst + logs.box_instance, -1)
    pos = np.clip(np.searchsorted(keys[order], want), 0, len(keys) - 1)
    match = order[pos]
    found = (prev >= 0) & (keys[match] == want)
    dt = (logs.timestamps[box_row] - logs.timestamps[np.maximum(prev, 0)]) * 1e-6
    ok = found & (dt > 0) & (dt <= MAX_TIME_DIFF)
    vel = np.full((len(keys), 3), np.nan)
    vel[ok] = (logs.box_xyz[ok] - logs.box_xyz[match[ok]]) / dt[ok, None]
    return vel


def actor_states(logs: CanonicalLogs, row: int, frame: Frame) -> ActorStates:
    """Every box of keyframe ``row`` in ``frame`` (centre, yaw, size, past velocity)."""
    sl = slice(logs.box_start[row], logs.box_end[row])
    rows = np.arange(sl.start, sl.stop)
    vel = frame.vectors(past_box_velocity(logs)[sl])[:, :2]
    return ActorStates(
        rows=rows,
        instance=logs.box_instance[sl],
        group=logs.box_group[sl],
        xy=frame.points(logs.box_xyz[sl])[:, :2],
        yaw=frame.axis_yaws(logs.box_axis[sl]),
        length=logs.box_wlh[sl, 1],
        width=logs.box_wlh[sl, 0],
        velocity=vel,
        lidar_pts=logs.box_lidar_pts[sl],
    )


@dataclass(frozen=True)
class EgoStates:
    """The ego (lidar origin) at several keyframes in one planning frame. Arrays (T,) unless noted.

    Attributes:
        xy: (T, 2) lidar-origin positions, metres.
        yaw: heading of the vehicle's forward axis (ego +x), radians CCW from +x of the frame
            (about pi/2 at the current keyframe, since lidar +y is the ego's forward).
        velocity: (T, 2) m/s from the previous keyframe's pose, NaN where there is none.
    """

    xy: np.ndarray
    yaw: np.ndarray
    velocity: np.ndarray


def ego_states(logs: CanonicalLogs, rows: np.ndarray, frame: Frame) -> EgoStates:
    """Ego lidar-origin states at keyframes ``rows`` (any scene rows) in ``frame``."""
    rows = np.asarray(rows, dtype=np.int64)

    def origin(r: np.ndarray) -> np.ndarray:
        return frame.points(lidar_origin_global(logs.ego_t[r], logs.ego_q[r], logs.lidar_t[r]))[
            :, :2
        ]

    xy = origin(rows)
    yaw = frame.yaws(logs.ego_q[rows])  # the vehicle's forward (+x) axis
    prev = logs.prev_row[rows]
    velocity = np.full((len(rows), 2), np.nan)
    has = prev >= 0
    if has.any():
        dt = (logs.timestamps[rows[has]] - logs.timestamps[prev[has]]) * 1e-6
        velocity[has] = (xy[has] - origin(prev[has])) / dt[:, None]
    return EgoStates(xy=xy, yaw=yaw, velocity=velocity)


@dataclass(frozen=True)
class EgoFuture:
    """The GT ego future of one sample in its planning frame (VAD convention).

    Attributes:
        xy: (T, 2) float64 lidar-origin positions of the next T keyframes; past the end of the
            scene the last valid position is repeated.
        yaw: (T,) float64 vehicle heading at those keyframes (repeated likewise).
        mask: (T,) uint8, 1 where the keyframe exists.
    """

    xy: np.ndarray
    yaw: np.ndarray
    mask: np.ndarray


def history_rows(logs: CanonicalLogs, row: int, length: int) -> np.ndarray:
    """Rows of the ``length`` keyframes ending at ``row``, oldest first (missing: the earliest)."""
    rows = [row]
    for _ in range(length - 1):
        prev = logs.prev_row[rows[0]]
        rows.insert(0, prev if prev >= 0 else rows[0])
    return np.array(rows, dtype=np.int64)


def future_rows(logs: CanonicalLogs, row: int, length: int) -> np.ndarray:
    """Rows of the next ``length`` keyframes after ``row`` in its scene, -1 past the scene end."""
    out = np.full(length, -1, dtype=np.int64)
    r = row
    for k in range(length):
        r = logs.next_row[r] if r >= 0 else -1
        out[k] = r
    return out


def ego_future(logs: CanonicalLogs, row: int, frame: Frame, length: int) -> EgoFuture:
    """GT lidar-origin path of the next ``length`` keyframes of sample ``row`` in ``frame``."""
    rows = future_rows(logs, row, length)
    mask = (rows >= 0).astype(np.uint8)
    xy = np.zeros((length, 2))
    yaw = np.zeros(length)
    valid = rows[rows >= 0]
    if len(valid):
        states = ego_states(logs, valid, frame)
        n = len(valid)
        xy[:n], yaw[:n] = states.xy, states.yaw
        xy[n:], yaw[n:] = states.xy[-1], states.yaw[-1]
    else:  # the last keyframe of a scene: hold the current pose
        now = ego_states(logs, np.array([row]), frame)
        xy[:], yaw[:] = now.xy[0], now.yaw[0]
    return EgoFuture(xy, yaw, mask)


def ego_speed_heading(logs: CanonicalLogs, row: int, frame: Frame) -> tuple[float, float]:
    """Current ego speed (m/s, from the previous keyframe's pose; 0 at a scene's first keyframe)
    and heading (rad) in ``frame``: past poses only, no CAN bus, no future."""
    now = ego_states(logs, np.array([row]), frame)
    v = now.velocity[0]
    return (float(np.hypot(*v)) if np.all(np.isfinite(v)) else 0.0), float(now.yaw[0])
