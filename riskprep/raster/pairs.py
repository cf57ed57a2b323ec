"""Constant-velocity closest approach between two sets of actors (interaction and TTC fields).

`closest_approach` turns pairs into segments between the extrapolated positions at the time of
closest approach, each with a peak weight; `riskprep.raster.lines.accumulate_tubes` draws them.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit


@njit(cache=True)
def closest_approach(
    pa: np.ndarray,
    va: np.ndarray,
    ra: np.ndarray,
    wa: np.ndarray,
    pb: np.ndarray,
    vb: np.ndarray,
    rb: np.ndarray,
    wb: np.ndarray,
    upper_only: bool,
    horizon: float,
    max_distance: float,
    max_clearance: float,
    clearance_scale: float,
    time_scale: float,
    speed_scale: float,
) -> tuple[np.ndarray, np.ndarray]:
    """Segments and peaks of every retained pair (a, b); with ``upper_only`` only a < b.

    Args:
        pa, va: (Na, 2) positions (m) and velocities (m/s) of set A (NaN velocities replaced by
            the caller); ra: (Na,) footprint half widths (m); wa: (Na,) class weights.
        pb, vb, rb, wb: the same for set B.
        horizon: s, the time of closest approach is clipped to [0, horizon].
        max_distance: m, pairs farther apart now are skipped.
        max_clearance: m, pairs whose clearance at closest approach exceeds it are skipped.
        clearance_scale, time_scale, speed_scale: m, s, m/s of the weights.

    Returns:
        seg: (M, 4) ``(ax, ay, bx, by)`` extrapolated positions at t*.
        peak: (M,) ``sqrt(w_a w_b) exp(-c^2/(2 cs^2)) exp(-t*/ts) (1 - exp(-|dv|/ss))``; pairs
            whose peak is not finite and > 0 (a NaN or infinite input) are dropped.
    """
    na, nb = pa.shape[0], pb.shape[0]
    seg = np.empty((na * nb, 4), dtype=np.float64)
    peak = np.empty(na * nb, dtype=np.float64)
    m = 0
    for a in range(na):
        for b in range(a + 1 if upper_only else 0, nb):
            px, py = pb[b, 0] - pa[a, 0], pb[b, 1] - pa[a, 1]
            if px * px + py * py > max_distance * max_distance:
                continue
            wx, wy = vb[b, 0] - va[a, 0], vb[b, 1] - va[a, 1]
            ww = wx * wx + wy * wy
            t = 0.0
            if ww > 0.0:
                t = min(max(-(px * wx + py * wy) / ww, 0.0), horizon)
            dx, dy = px + wx * t, py + wy * t
            clearance = max(math.sqrt(dx * dx + dy * dy) - ra[a] - rb[b], 0.0)
            if clearance > max_clearance:
                continue
            weight = math.sqrt(wa[a] * wb[b]) * math.exp(
                -clearance * clearance / (2.0 * clearance_scale**2)
            )
            weight *= math.exp(-t / time_scale) * (1.0 - math.exp(-math.sqrt(ww) / speed_scale))
            if not 0.0 < weight < math.inf:  # NaN too
                continue
            seg[m, 0] = pa[a, 0] + va[a, 0] * t
            seg[m, 1] = pa[a, 1] + va[a, 1] * t
            seg[m, 2] = pb[b, 0] + vb[b, 0] * t
            seg[m, 3] = pb[b, 1] + vb[b, 1] * t
            peak[m] = weight
            m += 1
    return seg[:m], peak[:m]
