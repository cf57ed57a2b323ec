"""Exact oriented-rectangle intersection (separating axis theorem) for collision labels."""

from __future__ import annotations

import math

import numpy as np
from numba import njit

from riskprep.raster.grid import valid_box


@njit(cache=True, inline="always")
def _separated(
    nx: float,
    ny: float,
    dx: float,
    dy: float,
    ca: float,
    sa: float,
    hla: float,
    hwa: float,
    cb: float,
    sb: float,
    hlb: float,
    hwb: float,
) -> bool:
    """True if the axis n separates rectangles a and b (centre offset d = b - a)."""
    ra = hla * abs(ca * nx + sa * ny) + hwa * abs(-sa * nx + ca * ny)
    rb = hlb * abs(cb * nx + sb * ny) + hwb * abs(-sb * nx + cb * ny)
    return abs(dx * nx + dy * ny) > ra + rb


@njit(cache=True)
def rectangles_intersect(
    ax: float,
    ay: float,
    ayaw: float,
    al: float,
    aw: float,
    bx: float,
    by: float,
    byaw: float,
    bl: float,
    bw: float,
) -> bool:
    """Whether two closed oriented rectangles (centre, yaw, length along yaw, width) intersect.

    Touching counts as intersecting. Metres and radians.
    """
    ca, sa, cb, sb = math.cos(ayaw), math.sin(ayaw), math.cos(byaw), math.sin(byaw)
    dx, dy = bx - ax, by - ay
    hla, hwa, hlb, hwb = 0.5 * al, 0.5 * aw, 0.5 * bl, 0.5 * bw
    for nx, ny in ((ca, sa), (-sa, ca), (cb, sb), (-sb, cb)):
        if _separated(nx, ny, dx, dy, ca, sa, hla, hwa, cb, sb, hlb, hwb):
            return False
    return True


@njit(cache=True)
def footprint_collisions(
    xy: np.ndarray,
    yaw: np.ndarray,
    length: float,
    width: float,
    offset: float,
    boxes: np.ndarray,
    box_mask: np.ndarray,
) -> np.ndarray:
    """Collision of ego footprints along trajectories with object boxes at the same step.

    Args:
        xy: (K, T, 2) waypoints (lidar origin), metres; yaw: (K, T) headings, radians.
        length, width: ego footprint in metres; offset: footprint centre ahead of the waypoint
            along the heading, metres.
        boxes: (N, T, 5) object boxes ``(x, y, yaw, length, width)`` at each step.
        box_mask: (N, T) nonzero where the object exists at that step.
    Returns:
        (K, T) uint8, 1 where the footprint at step t intersects some box at step t. Boxes that fail
        `valid_box` and waypoints with a non-finite x, y or yaw collide with nothing.
    """
    k_n, t_n = yaw.shape
    out = np.zeros((k_n, t_n), dtype=np.uint8)
    for k in range(k_n):
        for t in range(t_n):
            cx = xy[k, t, 0] + offset * math.cos(yaw[k, t])
            cy = xy[k, t, 1] + offset * math.sin(yaw[k, t])
            if not (math.isfinite(cx) and math.isfinite(cy) and math.isfinite(yaw[k, t])):
                continue
            for n in range(boxes.shape[0]):
                bx, by, byaw, bl, bw = (
                    boxes[n, t, 0],
                    boxes[n, t, 1],
                    boxes[n, t, 2],
                    boxes[n, t, 3],
                    boxes[n, t, 4],
                )
                if (
                    box_mask[n, t]
                    and valid_box(bx, by, byaw, bl, bw)
                    and rectangles_intersect(cx, cy, yaw[k, t], length, width, bx, by, byaw, bl, bw)
                ):
                    out[k, t] = 1
                    break
    return out


@njit(cache=True)
def collision_kinds(
    xy: np.ndarray,
    yaw: np.ndarray,
    length: float,
    width: float,
    offset: float,
    boxes: np.ndarray,
    box_mask: np.ndarray,
) -> np.ndarray:
    """Whether the ego footprint at future step t meets an object that arrives there after t = 0
    (*incoming*) or one that already stood there at t = 0 (*persistent*).

    Args:
        xy: (K, T, 2) waypoints (lidar origin) at t = 1..T, metres; yaw: (K, T) headings, radians.
        length, width, offset: the ego footprint as in `footprint_collisions`.
        boxes: (N, T+1, 5) object boxes ``(x, y, yaw, length, width)`` at t = 0..T.
        box_mask: (N, T+1) nonzero where the object exists at that time.
    Returns:
        (K, T) uint8: 0 where the footprint at step t meets no box at t; 2 (persistent) where some
        object it meets at t also meets that footprint with its box at t = 0; 1 (incoming) where
        it meets objects at t none of which was there at t = 0. Invalid boxes and non-finite
        waypoints meet nothing, as in `footprint_collisions`.
    """
    k_n, t_n = yaw.shape
    out = np.zeros((k_n, t_n), dtype=np.uint8)
    for k in range(k_n):
        for t in range(t_n):
            cx = xy[k, t, 0] + offset * math.cos(yaw[k, t])
            cy = xy[k, t, 1] + offset * math.sin(yaw[k, t])
            if not (math.isfinite(cx) and math.isfinite(cy) and math.isfinite(yaw[k, t])):
                continue
            for n in range(boxes.shape[0]):
                if not _meets(
                    cx, cy, yaw[k, t], length, width, boxes[n, t + 1], box_mask[n, t + 1]
                ):
                    continue
                out[k, t] = 1
                if _meets(cx, cy, yaw[k, t], length, width, boxes[n, 0], box_mask[n, 0]):
                    out[k, t] = 2
                    break
    return out


@njit(cache=True, inline="always")
def _meets(
    cx: float, cy: float, yaw: float, length: float, width: float, box: np.ndarray, present: int
) -> bool:
    """Whether the footprint (centre, yaw, size) meets a present, valid box (x, y, yaw, l, w)."""
    return (
        present != 0
        and valid_box(box[0], box[1], box[2], box[3], box[4])
        and rectangles_intersect(cx, cy, yaw, length, width, box[0], box[1], box[2], box[3], box[4])
    )
