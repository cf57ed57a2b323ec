"""The anisotropic motion kernel ``eq:drf_motion_kernel``, accumulated over actors."""

from __future__ import annotations

import math

import numpy as np
from numba import njit

from riskprep.raster.grid import cell_span, cell_x, cell_y, col_of_x, row_of_y, valid_box


@njit(cache=True, inline="always")
def _usable_extent(a: float) -> bool:
    """Whether the extent a > 0 has a square that neither underflows to 0 nor overflows
    (1/a^2 is used)."""
    return a > 0.0 and 0.0 < a * a < math.inf


@njit(cache=True)
def accumulate_motion(
    out: np.ndarray,
    cx: np.ndarray,
    cy: np.ndarray,
    yaw: np.ndarray,
    sx: np.ndarray,
    sy: np.ndarray,
    amplitude: np.ndarray,
    direction: np.ndarray,
    offroad: np.ndarray,
    drivable: np.ndarray,
    truncation: float,
    eps: float,
    x_min: float,
    y_max: float,
    res: float,
) -> None:
    """``out += phi_n`` with ``phi_n = A_n * omega_n * exp(-u^2/(s_x^2+eps) - v^2/(s_y^2+eps))``.

    Args:
        out: (H, W) float64, updated in place.
        cx, cy, yaw: (N,) actor centres (m) and headings (rad) in the planning frame.
        sx, sy: (N,) longitudinal / lateral extents in metres (> 0).
        amplitude: (N,) class amplitudes A_n.
        direction: (N,) signed directional gain a_n in (-1, 1):
            ``omega = 1 + a_n u / sqrt(u^2 + s_x^2)``.
        offroad: (N,) weight applied where ``drivable == 0``.
        drivable: (H, W) drivable-area mask (nonzero = drivable).
        truncation: phi = 0 where ``u^2/s_x^2 + v^2/s_y^2 > truncation^2``.
        eps: epsilon_ker in m^2.
    u is the offset along the heading, v across it (left positive). Actors with a non-finite
    centre, heading, amplitude, direction or offroad weight, or an extent that is not
    `_usable_extent` (<= 0, NaN, or outside about [1e-154, 1e154] m) are skipped.
    """
    h, w = out.shape
    t2 = truncation * truncation
    for n in range(cx.shape[0]):
        ax, ay = sx[n], sy[n]
        if not (
            valid_box(cx[n], cy[n], yaw[n], ax, ay)
            and _usable_extent(ax)
            and _usable_extent(ay)
            and math.isfinite(amplitude[n])
            and math.isfinite(direction[n])
            and math.isfinite(offroad[n])
        ):
            continue
        c, s = math.cos(yaw[n]), math.sin(yaw[n])
        ex = truncation * math.sqrt((ax * c) ** 2 + (ay * s) ** 2)
        ey = truncation * math.sqrt((ax * s) ** 2 + (ay * c) ** 2)
        r0, r1 = cell_span(row_of_y(cy[n] + ey, y_max, res), row_of_y(cy[n] - ey, y_max, res), h)
        c0, c1 = cell_span(col_of_x(cx[n] - ex, x_min, res), col_of_x(cx[n] + ex, x_min, res), w)
        kx, ky = 1.0 / (ax * ax + eps), 1.0 / (ay * ay + eps)
        # Per row, the truncation ellipse u^2/sx^2 + v^2/sy^2 <= T^2 is qa*dx^2 + qb*dx + qc <= 0.
        ia, ib = 1.0 / (ax * ax), 1.0 / (ay * ay)
        qa = c * c * ia + s * s * ib
        for i in range(r0, r1):
            dy = cell_y(i, y_max, res) - cy[n]
            qb = 2.0 * dy * c * s * (ia - ib)
            qc = dy * dy * (s * s * ia + c * c * ib) - t2
            disc = qb * qb - 4.0 * qa * qc
            if disc < 0.0:
                continue
            root = math.sqrt(disc)
            lo, hi = (-qb - root) / (2.0 * qa), (-qb + root) / (2.0 * qa)
            j0, j1 = cell_span(
                col_of_x(cx[n] + lo, x_min, res), col_of_x(cx[n] + hi, x_min, res), w
            )
            for j in range(max(j0, c0), min(j1, c1)):
                dx = cell_x(j, x_min, res) - cx[n]
                u = dx * c + dy * s
                v = -dx * s + dy * c
                if u * u / (ax * ax) + v * v / (ay * ay) > t2:
                    continue
                omega = 1.0 + direction[n] * u / math.sqrt(u * u + ax * ax)
                phi = amplitude[n] * omega * math.exp(-u * u * kx - v * v * ky)
                if drivable[i, j] == 0:
                    phi *= offroad[n]
                out[i, j] += phi
