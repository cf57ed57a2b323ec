"""Rigid-instance transport targets: backward flow, source and sink events on the risk grid."""

from __future__ import annotations

import math

import numpy as np
from numba import njit

from riskprep.raster.grid import cell_span, cell_x, cell_y, col_of_x, row_of_y, valid_box


@njit(cache=True, inline="always")
def _outside(x: float, y: float, x_min: float, y_max: float, res: float, h: int, w: int) -> bool:
    c, r = col_of_x(x, x_min, res), row_of_y(y, y_max, res)
    return c < 0.0 or c >= w or r < 0.0 or r >= h


@njit(cache=True)
def transport_targets(
    flow: np.ndarray,
    flow_mask: np.ndarray,
    events: np.ndarray,
    boxes: np.ndarray,
    other: np.ndarray,
    backward: bool,
    x_min: float,
    y_max: float,
    res: float,
) -> None:
    """Paint transport targets of the boxes of one keyframe.

    Each box n (rows of ``boxes``: x, y, yaw, length, width, metres/radians) is matched to the
    same instance at the other keyframe (``other[n]``, NaN row where the instance is absent; a row
    with any non-finite x, y or yaw counts as absent). Boxes that fail `valid_box` are skipped. For
    every cell centre x inside box n, the rigid motion maps x to
    ``x' = c' + R(yaw') R(yaw)^T (x - c)``.

    backward=True (boxes at t, other at t-1): ``flow[:, i, j] = x - x'`` (metres, the displacement
    the backward warp W(O_{t-1}, F)(x) = O_{t-1}(x - F) needs), ``flow_mask = 1``, and
    ``events = 1`` (source) where the instance is absent at t-1 or x' lies outside the grid.
    backward=False (boxes at t-1, other at t): ``events = 1`` (sink) where the instance is absent
    at t or x' lies outside the grid; flow is not touched.

    Args:
        flow: (2, H, W) float32 (dx, dy); flow_mask, events: (H, W) uint8; all updated in place.
    """
    h, w = events.shape
    for n in range(boxes.shape[0]):
        if not valid_box(boxes[n, 0], boxes[n, 1], boxes[n, 2], boxes[n, 3], boxes[n, 4]):
            continue
        cx, cy, yaw, hl, hw = (
            boxes[n, 0],
            boxes[n, 1],
            boxes[n, 2],
            0.5 * boxes[n, 3],
            0.5 * boxes[n, 4],
        )
        c, s = math.cos(yaw), math.sin(yaw)
        present = (
            math.isfinite(other[n, 0]) and math.isfinite(other[n, 1]) and math.isfinite(other[n, 2])
        )
        oc, os_ = (math.cos(other[n, 2]), math.sin(other[n, 2])) if present else (1.0, 0.0)
        ex, ey = abs(hl * c) + abs(hw * s), abs(hl * s) + abs(hw * c)
        r0, r1 = cell_span(row_of_y(cy + ey, y_max, res), row_of_y(cy - ey, y_max, res), h)
        c0, c1 = cell_span(col_of_x(cx - ex, x_min, res), col_of_x(cx + ex, x_min, res), w)
        for i in range(r0, r1):
            yc = cell_y(i, y_max, res)
            for j in range(c0, c1):
                xc = cell_x(j, x_min, res)
                u = (xc - cx) * c + (yc - cy) * s
                v = -(xc - cx) * s + (yc - cy) * c
                if abs(u) > hl or abs(v) > hw:
                    continue
                if not present:
                    events[i, j] = 1
                    continue
                xo = other[n, 0] + u * oc - v * os_
                yo = other[n, 1] + u * os_ + v * oc
                if backward:
                    flow[0, i, j] = xc - xo
                    flow[1, i, j] = yc - yo
                    flow_mask[i, j] = 1
                if _outside(xo, yo, x_min, y_max, res, h, w):
                    events[i, j] = 1
