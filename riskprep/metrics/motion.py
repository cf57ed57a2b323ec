"""The scene in time for the PDM score (`riskprep.metrics.pdms`): the ego along a plan and the
agents along their logged boxes, at 10 Hz over the 3 s horizon, in the planning frame.

**The ego.** NAVSIM tracks a plan with an LQR controller for 4 s; we score the plan itself, no
tracker. The six waypoints (0.5 s apart) are joined to the ego's past (``ego_hist``, the lidar
origin at t = -1.5 .. 0 s; only t = 0 at a scene's first keyframe, whose past the cache does not
know) and interpolated per coordinate by a monotone piecewise-cubic (PCHIP, which does not
overshoot: a plan that stops stays stopped) at every `DT`. Velocity and acceleration are central
differences of those positions (where NAVSIM reads its tracker's states); the heading is the
direction of motion (held while the ego stands, `STANDING`). The comfort quantities are then
filtered as NAVSIM filters its states: accelerations by a Savitzky-Golay filter of `ACCEL_WINDOW`
steps, jerks, yaw rate and yaw acceleration as Savitzky-Golay derivatives over `DERIV_WINDOW` steps
(both of order 2) of the filtered accelerations, the heading and the yaw rate. The past is included
so that the filters at t = 0 have data on both sides. Longitudinal and lateral parts are taken along
and across the heading.

**The agents** follow their keyframe boxes (``fut_boxes``, t = 0 .. 3 s every 0.5 s), as NAVSIM
interpolates its 2 Hz logs: between two keyframes where a box exists, its centre linearly and its
yaw by the shortest angle; a box exists at a 10 Hz step only between (or at) keyframes where it is
annotated. Its speed at a step is its displacement between those keyframes over 0.5 s.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass

import numpy as np
from scipy.interpolate import PchipInterpolator
from scipy.signal import savgol_filter

from riskprep.geometry import wrap_angle

DT = 0.1
"""Simulation step, seconds (10 Hz, NAVSIM's)."""
KEYFRAME = 0.5
"""Keyframe interval of the plan and of the boxes, seconds."""
HORIZON = 3.0
"""Scored horizon, seconds (the 6 nuScenes waypoints; NAVSIM: 4 s)."""
ACCEL_WINDOW = 8
"""Savitzky-Golay window (steps) of the accelerations (NAVSIM's)."""
DERIV_WINDOW = 15
"""Savitzky-Golay window (steps) of jerk, yaw rate and yaw acceleration (NAVSIM's)."""
ORDER = 2
"""Polynomial order of both filters (NAVSIM's)."""
STANDING = 0.1
"""Speed (m/s) below which the ego's heading is held instead of taken from its motion."""


def times() -> np.ndarray:
    """(S,) the scored times 0, DT, ..., HORIZON."""
    return np.round(np.arange(0.0, HORIZON + DT / 2, DT), 9)


@dataclass(frozen=True)
class EgoMotion:
    """The ego along a plan at the scored times (`times`), lidar origin in the planning frame.

    Attributes:
        xy: (S, 2) positions, m.
        heading: (S,) yaw, rad, CCW from +x.
        velocity: (S, 2) m/s. speed: (S,) m/s.
        lon_accel, lat_accel: (S,) m/s^2 along and across the heading.
        jerk, lon_jerk: (S,) m/s^3: the rate of change of the acceleration's magnitude and of
            its longitudinal part (NAVSIM's definitions).
        yaw_rate: (S,) rad/s. yaw_accel: (S,) rad/s^2.
    """

    xy: np.ndarray
    heading: np.ndarray
    velocity: np.ndarray
    speed: np.ndarray
    lon_accel: np.ndarray
    lat_accel: np.ndarray
    jerk: np.ndarray
    lon_jerk: np.ndarray
    yaw_rate: np.ndarray
    yaw_accel: np.ndarray


@functools.lru_cache(maxsize=16)
def _filter(n: int, window: int, deriv: int) -> np.ndarray:
    """(n, n) the Savitzky-Golay filter of order `ORDER` (its ``interp`` edges) as a matrix: the
    filter is linear, so one matrix product applies it to a signal of length ``n``."""
    window = min(window, n - (n + 1) % 2) if deriv else min(window, n)
    return savgol_filter(np.eye(n), window, ORDER, deriv=deriv, delta=DT, axis=0, mode="interp")


def _smooth(x: np.ndarray) -> np.ndarray:
    return _filter(len(x), ACCEL_WINDOW, 0) @ x


def _derivative(x: np.ndarray) -> np.ndarray:
    return _filter(len(x), DERIV_WINDOW, 1) @ x


def ego_motion(plan: np.ndarray, history: np.ndarray, past_known: bool = True) -> EgoMotion:
    """`EgoMotion` of a plan.

    Args:
        plan: (6, 2) waypoints at 0.5 .. 3 s.
        history: (T_h, 6) ``ego_hist`` rows (x, y, cos, sin, vx, vy), oldest first, the last at
            t = 0.
        past_known: False at a scene's first keyframe: only the last history row is used.
    """
    past = np.asarray(history, np.float64)[(0 if past_known else -1) :]
    t_past = KEYFRAME * (np.arange(len(past)) - (len(past) - 1))
    t_plan = KEYFRAME * np.arange(1, len(plan) + 1)
    curve = PchipInterpolator(
        np.r_[t_past, t_plan], np.r_[past[:, :2], np.asarray(plan, np.float64)], axis=0
    )
    dense_t = np.round(np.arange(t_past[0], HORIZON + DT / 2, DT), 9)
    scored = dense_t >= -1e-9
    dense = curve(dense_t)
    velocity = np.gradient(dense, DT, axis=0)
    accel = np.gradient(velocity, DT, axis=0)
    speed = np.linalg.norm(velocity, axis=-1)
    heading = np.empty(len(dense_t))
    prev = float(np.arctan2(past[-1, 3], past[-1, 2]))
    start = np.flatnonzero(speed >= STANDING)
    if len(start) and dense_t[start[0]] < -1e-9:  # moving in the past: its first direction
        prev = float(np.arctan2(velocity[start[0], 1], velocity[start[0], 0]))
    for i, (v, s) in enumerate(zip(velocity, speed, strict=True)):
        prev = float(np.arctan2(v[1], v[0])) if s >= STANDING else prev
        heading[i] = prev
    heading = np.unwrap(heading)
    along = np.stack([np.cos(heading), np.sin(heading)], -1)
    across = np.stack([-np.sin(heading), np.cos(heading)], -1)
    lon, lat = np.sum(accel * along, -1), np.sum(accel * across, -1)
    magnitude = np.linalg.norm(accel, axis=-1)
    yaw_rate = _derivative(heading)
    return EgoMotion(
        xy=dense[scored],
        heading=wrap_angle(heading[scored]),
        velocity=velocity[scored],
        speed=speed[scored],
        lon_accel=_smooth(lon)[scored],
        lat_accel=_smooth(lat)[scored],
        jerk=_derivative(_smooth(magnitude))[scored],
        lon_jerk=_derivative(_smooth(lon))[scored],
        yaw_rate=yaw_rate[scored],
        yaw_accel=_derivative(yaw_rate)[scored],
    )


@dataclass(frozen=True)
class AgentTracks:
    """The agents at the scored times.

    Attributes:
        boxes: (N, S, 5) ``(x, y, yaw, length, width)``.
        present: (N, S) bool, the box exists at that step.
        speed: (N, S) m/s (0 where not present).
    """

    boxes: np.ndarray
    present: np.ndarray
    speed: np.ndarray


def agent_tracks(boxes: np.ndarray, mask: np.ndarray) -> AgentTracks:
    """`AgentTracks` of keyframe boxes (N, 7, >= 5) ``(x, y, yaw, length, width, ...)`` at t = 0 ..
    3 s with their mask (N, 7)."""
    boxes = np.asarray(boxes, np.float64)[..., :5]
    mask = np.asarray(mask, bool)
    t = times()
    k = np.minimum((t / KEYFRAME + 1e-9).astype(int), boxes.shape[1] - 2)  # left keyframe
    f = (t - k * KEYFRAME) / KEYFRAME  # 0 .. 1 within it
    at_left = f < 1e-9
    at_right = f > 1 - 1e-9
    a, b = boxes[:, k], boxes[:, k + 1]
    both = mask[:, k] & mask[:, k + 1]
    present = both | (mask[:, k] & at_left) | (mask[:, k + 1] & at_right)
    out = np.where(at_left[None, :, None], a, np.where(at_right[None, :, None], b, a))
    out = out.copy()
    lerp = both & ~at_left & ~at_right
    ff = f[None, :]
    out[..., 0] = np.where(lerp, a[..., 0] + ff * (b[..., 0] - a[..., 0]), out[..., 0])
    out[..., 1] = np.where(lerp, a[..., 1] + ff * (b[..., 1] - a[..., 1]), out[..., 1])
    out[..., 2] = np.where(lerp, a[..., 2] + ff * wrap_angle(b[..., 2] - a[..., 2]), out[..., 2])
    moved = np.linalg.norm(b[..., :2] - a[..., :2], axis=-1) / KEYFRAME
    speed = np.where(both, moved, 0.0)
    return AgentTracks(out, present, np.where(present, speed, 0.0))
