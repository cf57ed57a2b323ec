"""The aggregate DRF potential: the weighted sum of the raw channels (`riskprep.fields`)."""

from __future__ import annotations

import numpy as np
from numba import njit


@njit(cache=True)
def weighted_sum(
    out: np.ndarray,
    static: np.ndarray,
    occ: np.ndarray,
    motion_v: np.ndarray,
    motion_vru: np.ndarray,
    inter: np.ndarray,
    ttc: np.ndarray,
    weights: np.ndarray,
) -> None:
    """``out = w0 static + w1 occ + w2 (motion_v + motion_vru) + w3 inter + w4 ttc`` cellwise,
    in that order (the same float64 operations as the numpy expression)."""
    w0, w1, w2, w3, w4 = weights[0], weights[1], weights[2], weights[3], weights[4]
    for i in range(out.shape[0]):
        for j in range(out.shape[1]):
            out[i, j] = (
                w0 * static[i, j]
                + w1 * occ[i, j]
                + w2 * (motion_v[i, j] + motion_vru[i, j])
                + w3 * inter[i, j]
                + w4 * ttc[i, j]
            )
