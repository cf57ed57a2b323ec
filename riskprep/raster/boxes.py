"""Oriented-box fill: exact cell-centre-in-rectangle test over each box's bounding cells."""

from __future__ import annotations

import math

import numpy as np
from numba import njit

from riskprep.raster.grid import cell_span, cell_x, cell_y, col_of_x, row_of_y, valid_box


@njit(cache=True)
def fill_boxes(
    out: np.ndarray,
    cx: np.ndarray,
    cy: np.ndarray,
    length: np.ndarray,
    width: np.ndarray,
    yaw: np.ndarray,
    value: np.ndarray,
    x_min: float,
    y_max: float,
    res: float,
) -> None:
    """Set ``out[i, j] = max(out[i, j], value[n])`` for every cell centre inside box n.

    Args:
        out: (H, W) float array, updated in place.
        cx, cy: (N,) box centres in metres (planning frame).
        length, width: (N,) metres; length runs along the heading.
        yaw: (N,) heading in radians, CCW from +x.
        value: (N,) value painted by each box.
    A centre is inside when ``|u| <= length/2`` and ``|v| <= width/2`` in the box frame. Boxes
    that fail `valid_box` or have a non-finite value are skipped.
    """
    h, w = out.shape
    for n in range(cx.shape[0]):
        if not (valid_box(cx[n], cy[n], yaw[n], length[n], width[n]) and math.isfinite(value[n])):
            continue
        c, s = math.cos(yaw[n]), math.sin(yaw[n])
        hl, hw = 0.5 * length[n], 0.5 * width[n]
        ex = abs(hl * c) + abs(hw * s)
        ey = abs(hl * s) + abs(hw * c)
        r0, r1 = cell_span(row_of_y(cy[n] + ey, y_max, res), row_of_y(cy[n] - ey, y_max, res), h)
        c0, c1 = cell_span(col_of_x(cx[n] - ex, x_min, res), col_of_x(cx[n] + ex, x_min, res), w)
        for i in range(r0, r1):
            dy = cell_y(i, y_max, res) - cy[n]
            for j in range(c0, c1):
                dx = cell_x(j, x_min, res) - cx[n]
                u = dx * c + dy * s
                v = -dx * s + dy * c
                if abs(u) <= hl and abs(v) <= hw and value[n] > out[i, j]:
                    out[i, j] = value[n]
