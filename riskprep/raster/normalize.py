"""Normalization N of composite fields (paper sec. III-B)."""

from __future__ import annotations

import math

import numpy as np
from numba import njit


@njit(cache=True)
def _kth(a: np.ndarray, k: int) -> float:
    """k-th smallest value of ``a`` (0-based); reorders ``a`` in place (quickselect)."""
    lo, hi = 0, a.shape[0] - 1
    while lo < hi:
        pivot = a[(lo + hi) // 2]
        i, j = lo, hi
        while i <= j:
            while a[i] < pivot:
                i += 1
            while a[j] > pivot:
                j -= 1
            if i <= j:
                a[i], a[j] = a[j], a[i]
                i += 1
                j -= 1
        if k <= j:
            hi = j
        elif k >= i:
            lo = i
        else:
            return a[k]
    return a[k]


@njit(cache=True)
def percentile(values: np.ndarray, q: float) -> float:
    """numpy's default (linear) percentile ``q`` in [0, 100] of a 1-D float64 array (copied)."""
    a = values.copy()
    pos = q / 100.0 * (a.shape[0] - 1)
    k = int(math.floor(pos))
    lo = _kth(a, k)
    if k + 1 >= a.shape[0]:
        return lo
    hi = a[k + 1]
    for i in range(k + 2, a.shape[0]):  # after selecting k, a[k+1:] >= a[k]; its minimum is order stat k+1
        if a[i] < hi:
            hi = a[i]
    return lo + (pos - k) * (hi - lo)


@njit(cache=True)
def normalize_field(
    field: np.ndarray, q_low: float, q_high: float, log_scale: float, degenerate: float, support_only: bool
) -> np.ndarray:
    """N(field): ``g = log1p(max(field, 0) / log_scale)``, 5th-95th percentile scaling, clip to [0, 1].

    Args:
        field: (H, W) raw nonnegative potential.
        q_low, q_high: spatial percentiles, over the nonzero cells of g if ``support_only`` else
            over all cells.
        log_scale: scale of the log compression.
        degenerate: a percentile range ``<= degenerate`` falls back to ``g / max(g)``.
    Returns:
        (H, W) float32 in [0, 1]; an all-zero field stays zero.
    """
    g = np.empty(field.size, dtype=np.float64)
    flat = field.ravel()
    gmax = 0.0
    nonzero = 0
    for i in range(flat.shape[0]):
        v = math.log1p(max(flat[i], 0.0) / log_scale)
        g[i] = v
        if v > 0.0:
            nonzero += 1
        if v > gmax:
            gmax = v
    out = np.zeros(field.size, dtype=np.float32)
    if gmax <= 0.0:
        return out.reshape(field.shape)
    domain = g
    if support_only:
        domain = np.empty(nonzero, dtype=np.float64)
        k = 0
        for i in range(g.shape[0]):
            if g[i] > 0.0:
                domain[k] = g[i]
                k += 1
    lo = percentile(domain, q_low)
    hi = percentile(domain, q_high)
    if hi - lo <= degenerate:
        for i in range(g.shape[0]):
            out[i] = g[i] / gmax
    else:
        inv = 1.0 / (hi - lo)
        for i in range(g.shape[0]):
            out[i] = min(max((g[i] - lo) * inv, 0.0), 1.0)
    return out.reshape(field.shape)
