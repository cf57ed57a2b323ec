"""Normalization N of composite fields (paper sec. III-B): log compression, percentile
scaling, clip."""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numba import njit

from riskprep.errors import InputError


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


BUCKETS = 1024
"""Buckets of the order-statistic search (a tuning constant of the algorithm, not of the field)."""


@njit(cache=True, inline="always")
def _bucket(x: float, lo: float, hi: float) -> int:
    """``floor((x - lo) / (hi - lo) * (BUCKETS - 1))`` for finite lo <= x <= hi, lo < hi: in
    [0, BUCKETS) and non-decreasing in x for any magnitudes (the values are halved where
    ``hi - lo`` overflows)."""
    span = hi - lo
    if span == math.inf:
        return int((0.5 * x - 0.5 * lo) / (0.5 * hi - 0.5 * lo) * (BUCKETS - 1))
    return int((x - lo) / span * (BUCKETS - 1))


@njit(cache=True)
def _order_stats(a: np.ndarray, ks: np.ndarray) -> np.ndarray:
    """Exact order statistics ``a[ks]`` of the sorted finite values of 1-D ``a`` (ks ascending,
    0-based).

    One pass buckets the values by `_bucket`, a non-decreasing function of v, so the k-th smallest
    value lies in the bucket where the cumulative count passes k; a quickselect among that
    bucket's few values finishes the job. Any monotone bucketing gives the same exact result.
    """
    n = a.shape[0]
    lo, hi = a[0], a[0]
    for i in range(n):
        lo = min(lo, a[i])
        hi = max(hi, a[i])
    out = np.empty(ks.shape[0], dtype=np.float64)
    if hi == lo:
        out[:] = lo
        return out
    bucket = np.empty(n, dtype=np.int32)
    count = np.zeros(BUCKETS + 1, dtype=np.int64)
    for i in range(n):
        b = _bucket(a[i], lo, hi)
        bucket[i] = b
        count[b + 1] += 1
    for b in range(BUCKETS):
        count[b + 1] += count[b]  # count[b] = number of values in buckets < b
    # bucket of each k: count[b] <= k < count[b + 1]
    target = np.searchsorted(count, ks, side="right") - 1
    wanted = np.full(BUCKETS, -1, dtype=np.int64)
    start = np.zeros(ks.shape[0] + 1, dtype=np.int64)
    slots = 0
    for j in range(ks.shape[0]):  # one slot per distinct bucket, in ascending bucket order
        b = target[j]
        if wanted[b] < 0:
            wanted[b] = slots
            start[slots + 1] = start[slots] + count[b + 1] - count[b]
            slots += 1
    members = np.empty(start[slots], dtype=np.float64)
    fill = start[:slots].copy()
    for i in range(n):  # one pass gathers the members of every wanted bucket
        w = wanted[bucket[i]]
        if w >= 0:
            members[fill[w]] = a[i]
            fill[w] += 1
    for j in range(ks.shape[0]):
        b = target[j]
        w = wanted[b]
        out[j] = _kth(members[start[w] : start[w + 1]].copy(), ks[j] - count[b])
    return out


@njit(cache=True)
def _linear_percentiles(
    values: np.ndarray, zeros: int, q_low: float, q_high: float
) -> tuple[float, float]:
    """numpy's linear percentiles q_low <= q_high of ``zeros`` zeros together with the 1-D
    ``values`` (all > 0 when ``zeros`` > 0: the zeros are then the smallest values)."""
    total = values.shape[0] + zeros
    pos_lo, pos_hi = q_low / 100.0 * (total - 1), q_high / 100.0 * (total - 1)
    k_lo, k_hi = int(math.floor(pos_lo)), int(math.floor(pos_hi))
    ks = np.array([k_lo, min(k_lo + 1, total - 1), k_hi, min(k_hi + 1, total - 1)], dtype=np.int64)
    stats = np.zeros(4, dtype=np.float64)  # order statistics below the zero count are 0
    above = ks >= zeros
    if above.any():
        stats[above] = _order_stats(values, ks[above] - zeros)
    return stats[0] + (pos_lo - k_lo) * (stats[1] - stats[0]), stats[2] + (pos_hi - k_hi) * (
        stats[3] - stats[2]
    )


@njit(cache=True)
def percentile(values: np.ndarray, q: float) -> float:
    """numpy's default (linear) percentile ``q`` in [0, 100] of a 1-D float64 array.

    Raises ValueError for q outside [0, 100] and for an empty or non-finite array.
    """
    if not 0.0 <= q <= 100.0:
        raise ValueError("percentile: q must be in [0, 100]")
    if values.shape[0] == 0 or not np.all(np.isfinite(values)):
        raise ValueError("percentile: values must be a non-empty finite array")
    return _linear_percentiles(values, 0, q, q)[0]


def normalize_field(
    field: np.ndarray,
    q_low: float,
    q_high: float,
    log_scale: float,
    degenerate: float,
    support_only: bool,
) -> np.ndarray:
    """N(field): ``g = log1p(max(field, 0) / log_scale)``, 5th-95th percentile scaling, clip to
    [0, 1].

    Args:
        field: (H, W) raw nonnegative potential (computed in float64).
        q_low, q_high: spatial percentiles, over the nonzero cells of g if ``support_only`` else
            over all cells.
        log_scale: scale of the log compression.
        degenerate: a percentile range ``<= degenerate`` falls back to ``g / max(g)``.
    Returns:
        (H, W) float32 in [0, 1]; an all-zero field stays zero. Non-finite cells count as 0.
    Raises:
        InputError: unless ``0 <= q_low <= q_high <= 100`` and ``log_scale > 0``.
    """
    flat = np.ascontiguousarray(field, dtype=np.float64).ravel()
    out = np.empty(flat.size, dtype=np.float32)
    normalize_into(
        out, flat, q_low, q_high, log_scale, degenerate, support_only, Scratch.of_size(flat.size)
    )
    return out.reshape(np.shape(field))


@dataclass(frozen=True)
class Scratch:
    """Work buffers of `normalize_into` for fields of ``size`` cells, reusable across calls (a
    rasterizer keeps one, so normalizing a frame allocates nothing)."""

    g: np.ndarray
    support: np.ndarray

    @classmethod
    def of_size(cls, size: int) -> Scratch:
        return cls(np.empty(size, dtype=np.float64), np.empty(size, dtype=np.float64))


def normalize_into(
    out: np.ndarray,
    flat: np.ndarray,
    q_low: float,
    q_high: float,
    log_scale: float,
    degenerate: float,
    support_only: bool,
    scratch: Scratch,
) -> None:
    """`normalize_field` of the 1-D float64 ``flat`` written into the 1-D float32 ``out``."""
    if not (0.0 <= q_low <= q_high <= 100.0 and log_scale > 0.0):
        raise InputError(
            f"normalization needs 0 <= q_low <= q_high <= 100 and log_scale > 0, "
            f"got q_low={q_low}, q_high={q_high}, log_scale={log_scale}"
        )
    g, support = scratch.g, scratch.support
    _normalize(out, flat, 1.0 / log_scale, q_low, q_high, degenerate, support_only, g, support)


@njit(cache=True)
def _normalize(
    out: np.ndarray,
    flat: np.ndarray,
    inv_scale: float,
    q_low: float,
    q_high: float,
    degenerate: float,
    support_only: bool,
    g: np.ndarray,
    support: np.ndarray,
) -> None:
    """Log compression and percentile scaling of ``flat`` into ``out`` (``g``, ``support``: work
    buffers of the same size).

    ``g = log1p(flat * inv_scale)`` on the support, the cells where it is finite and > 0; every
    other cell (a raw value <= 0, NaN, +inf, or one whose product overflows) counts as 0, which is
    ``max(field, 0)``. Only the support is searched: percentiles over all cells follow from those
    of the support and the number of zeros (the smallest values).
    """
    n = flat.shape[0]
    m = 0
    gmax = 0.0
    for i in range(n):
        x = flat[i]
        v = math.log1p(x * inv_scale) if x > 0.0 else 0.0
        if 0.0 < v < math.inf:
            support[m] = v
            m += 1
            if v > gmax:
                gmax = v
        else:
            v = 0.0
        g[i] = v
    if m == 0:
        out[:] = 0.0
        return
    lo, hi = _linear_percentiles(support[:m], 0 if support_only else n - m, q_low, q_high)
    if hi - lo <= degenerate:
        inv = 1.0 / gmax
        for i in range(n):
            out[i] = g[i] * inv
    else:
        inv = 1.0 / (hi - lo)
        for i in range(n):
            out[i] = min(max((g[i] - lo) * inv, 0.0), 1.0)
