"""Normalization N of composite fields (paper sec. III-B): log compression, percentile scaling, clip."""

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
def _order_stat_pair(a: np.ndarray, k: int) -> tuple[float, float]:
    """Order statistics k and k + 1 of ``a`` (reordered in place); the second is a[k] at the end."""
    lo = _kth(a, k)
    if k + 1 >= a.shape[0]:
        return lo, lo
    hi = a[k + 1]
    for i in range(k + 2, a.shape[0]):  # after selecting k, a[k+1:] >= a[k]; its minimum is order stat k+1
        if a[i] < hi:
            hi = a[i]
    return lo, hi


@njit(cache=True)
def _percentiles_inplace(a: np.ndarray, q_low: float, q_high: float) -> tuple[float, float]:
    """numpy's linear percentiles q_low <= q_high of ``a`` (reordered in place) in ~1.5 selections."""
    n = a.shape[0]
    pos_hi, pos_lo = q_high / 100.0 * (n - 1), q_low / 100.0 * (n - 1)
    k_hi, k_lo = int(math.floor(pos_hi)), int(math.floor(pos_lo))
    h0, h1 = _order_stat_pair(a, k_hi)
    if k_lo + 1 <= k_hi:
        l0, l1 = _order_stat_pair(a[: k_hi + 1], k_lo)  # a[:k_hi+1] holds the k_hi + 1 smallest
    else:
        l0, l1 = h0, h1
    return l0 + (pos_lo - k_lo) * (l1 - l0), h0 + (pos_hi - k_hi) * (h1 - h0)


@njit(cache=True)
def percentile(values: np.ndarray, q: float) -> float:
    """numpy's default (linear) percentile ``q`` in [0, 100] of a 1-D float64 array (copied)."""
    return _percentiles_inplace(values.copy(), q, q)[0]


@njit(cache=True)
def _scale(g: np.ndarray, q_low: float, q_high: float, degenerate: float, support_only: bool) -> np.ndarray:
    """Percentile scaling of a log-compressed field g (1-D, >= 0) to float32 [0, 1]."""
    gmax = 0.0
    nonzero = 0
    for i in range(g.shape[0]):
        if g[i] > 0.0:
            nonzero += 1
            gmax = max(gmax, g[i])
    out = np.zeros(g.shape[0], dtype=np.float32)
    if gmax <= 0.0:
        return out
    if support_only:
        domain = np.empty(nonzero, dtype=np.float64)
        k = 0
        for i in range(g.shape[0]):
            if g[i] > 0.0:
                domain[k] = g[i]
                k += 1
    else:
        domain = g.copy()
    lo, hi = _percentiles_inplace(domain, q_low, q_high)
    if hi - lo <= degenerate:
        inv = 1.0 / gmax
        for i in range(g.shape[0]):
            out[i] = g[i] * inv
    else:
        inv = 1.0 / (hi - lo)
        for i in range(g.shape[0]):
            out[i] = min(max((g[i] - lo) * inv, 0.0), 1.0)
    return out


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
    g = np.log1p(np.maximum(field, 0.0).ravel() / log_scale)  # numpy's vectorized log1p
    return _scale(g, q_low, q_high, degenerate, support_only).reshape(field.shape)
