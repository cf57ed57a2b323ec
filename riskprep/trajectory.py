"""Trajectory geometry shared by the codebook, the labels and the evaluator (planning frame, m)."""

from __future__ import annotations

import numpy as np

RIGHT, LEFT, STRAIGHT = 0, 1, 2
COMMAND_THRESHOLD = 2.0
"""Metres: lateral x of the last valid GT waypoint >= +2 is right, <= -2 left, else straight
(VAD)."""


def command_of(future_xy: np.ndarray, mask: np.ndarray) -> int:
    """VAD navigation command of a GT future (T, 2) with validity mask (T,); straight if no
    valid step."""
    valid = np.flatnonzero(mask)
    if len(valid) == 0:
        return STRAIGHT
    x = future_xy[valid[-1], 0]
    if x >= COMMAND_THRESHOLD:
        return RIGHT
    if x <= -COMMAND_THRESHOLD:
        return LEFT
    return STRAIGHT


def reference_path(speed: float, heading: float, steps: int, dt: float) -> np.ndarray:
    """(steps, 2): straight line from the origin at constant ``speed`` (m/s) along ``heading``
    (rad)."""
    t = dt * np.arange(1, steps + 1)
    return np.stack([speed * t * np.cos(heading), speed * t * np.sin(heading)], axis=-1)


def _central_steps(xy: np.ndarray) -> np.ndarray:
    """(..., T, 2) displacements from waypoint t-1 to waypoint t+1 of paths (..., T, 2) that start
    at the origin (waypoint 0); backward at the last step."""
    xy = np.asarray(xy, dtype=np.float64)
    pts = np.concatenate([np.zeros(xy.shape[:-2] + (1, 2)), xy], axis=-2)  # (..., T+1, 2)
    # waypoint t+1 (the last repeats)
    nxt = np.concatenate([pts[..., 2:, :], pts[..., -1:, :]], axis=-2)
    return nxt - pts[..., :-1, :]


def central_headings(xy: np.ndarray) -> np.ndarray:
    """Headings (..., T) of paths (..., T, 2) that start at the origin: at step t the direction from
    waypoint t-1 to waypoint t+1 (the origin being waypoint 0), backward at the last step."""
    d = _central_steps(xy)
    return np.arctan2(d[..., 1], d[..., 0])


def path_headings(xy: np.ndarray, initial: float, min_step: float = 0.1) -> np.ndarray:
    """`central_headings` of paths (..., T, 2) starting at the origin with heading ``initial``,
    except that where the central displacement is shorter than ``min_step`` metres (standing still)
    the previous heading is kept."""
    d = _central_steps(xy)
    moving = np.linalg.norm(d, axis=-1) >= min_step
    heading = np.arctan2(d[..., 1], d[..., 0])
    out = np.empty(d.shape[:-1])
    prev = np.full(d.shape[:-2], float(initial))
    for t in range(d.shape[-2]):
        prev = np.where(moving[..., t], heading[..., t], prev)
        out[..., t] = prev
    return out


def prefix_errors(
    pred_xy: np.ndarray, gt_xy: np.ndarray, mask: np.ndarray, horizons: tuple[int, ...]
) -> np.ndarray:
    """Mean L2 (m) over the valid steps up to each horizon (in steps):
    (..., T, 2) -> (..., len(horizons)).

    A horizon without a valid step gives 0 (the mask of the GT future tells such samples apart).
    """
    err = np.linalg.norm(np.asarray(pred_xy) - np.asarray(gt_xy), axis=-1)  # (..., T)
    m = np.asarray(mask, dtype=np.float64)
    out = []
    for h in horizons:
        n = m[:h].sum()
        out.append((err[..., :h] * m[:h]).sum(-1) / n if n > 0 else np.zeros(err.shape[:-1]))
    return np.stack(out, axis=-1)
