"""Distance to polylines within a truncation radius (exact point-to-segment distance).

`polyline_distance` gives, per cell, the distance from the cell centre to the nearest segment of
any polyline, for cells within ``radius`` (others keep their value, +inf when the caller starts
from `np.inf`). Line masks (d <= half width) and truncated proximity potentials are functions of
that field; `accumulate_tubes` sums Gaussian tubes around independent segments (pair potentials).
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

from riskprep.raster.grid import cell_span, cell_x, cell_y, col_of_x, row_of_y


@njit(cache=True, inline="always")
def point_segment_distance(
    px: float, py: float, ax: float, ay: float, bx: float, by: float
) -> float:
    """Euclidean distance from point p to segment [a, b] (a degenerate segment is a point)."""
    dx, dy = bx - ax, by - ay
    den = dx * dx + dy * dy
    t = 0.0
    if den > 0.0:
        t = ((px - ax) * dx + (py - ay) * dy) / den
        t = min(max(t, 0.0), 1.0)
    ex, ey = ax + t * dx - px, ay + t * dy - py
    return math.sqrt(ex * ex + ey * ey)


@njit(cache=True, inline="always")
def _finite_segment(ax: float, ay: float, bx: float, by: float) -> bool:
    """Whether both endpoints are finite; the kernels skip every other segment."""
    return math.isfinite(ax) and math.isfinite(ay) and math.isfinite(bx) and math.isfinite(by)


@njit(cache=True)
def polyline_distance(
    dist: np.ndarray,
    xy: np.ndarray,
    ring_start: np.ndarray,
    closed: bool,
    radius: float,
    x_min: float,
    y_max: float,
    res: float,
) -> None:
    """``dist[i, j] = min(dist[i, j], d)`` where d < radius is the distance to a polyline segment.

    Args:
        dist: (H, W) float64, updated in place.
        xy: (P, 2) float64 vertices in metres; ring_start: (R + 1,) int64 offsets of polylines.
        closed: also join each polyline's last vertex to its first (polygon outlines).
        radius: truncation radius in metres.
    Segments with a non-finite endpoint are skipped (the rest of their polyline is kept).
    """
    h, w = dist.shape
    for r in range(ring_start.shape[0] - 1):
        a, b = ring_start[r], ring_start[r + 1]
        last = b if closed else b - 1
        for p in range(a, last):
            q = p + 1 if p + 1 < b else a
            ax, ay, bx, by = xy[p, 0], xy[p, 1], xy[q, 0], xy[q, 1]
            if not _finite_segment(ax, ay, bx, by):
                continue
            r0, r1 = cell_span(
                row_of_y(max(ay, by) + radius, y_max, res),
                row_of_y(min(ay, by) - radius, y_max, res),
                h,
            )
            c0, c1 = cell_span(
                col_of_x(min(ax, bx) - radius, x_min, res),
                col_of_x(max(ax, bx) + radius, x_min, res),
                w,
            )
            for i in range(r0, r1):
                yc = cell_y(i, y_max, res)
                for j in range(c0, c1):
                    d = point_segment_distance(cell_x(j, x_min, res), yc, ax, ay, bx, by)
                    if d < radius and d < dist[i, j]:
                        dist[i, j] = d


@njit(cache=True)
def accumulate_tubes(
    out: np.ndarray,
    seg: np.ndarray,
    peak: np.ndarray,
    sigma: float,
    truncation: float,
    x_min: float,
    y_max: float,
    res: float,
) -> None:
    """``out += peak[n] * exp(-d^2 / (2 sigma^2))`` for d < truncation * sigma from segment n.

    Args:
        out: (H, W) float64, updated in place.
        seg: (N, 4) float64 segments ``(ax, ay, bx, by)`` in metres.
        peak: (N,) peak value of each tube.
        sigma: tube width in metres; truncation: cut-off in units of sigma.
    Segments with a non-finite endpoint or peak are skipped.
    """
    h, w = out.shape
    radius = truncation * sigma
    inv = 1.0 / (2.0 * sigma * sigma)
    for n in range(seg.shape[0]):
        ax, ay, bx, by = seg[n, 0], seg[n, 1], seg[n, 2], seg[n, 3]
        if not (_finite_segment(ax, ay, bx, by) and math.isfinite(peak[n])):
            continue
        r0, r1 = cell_span(
            row_of_y(max(ay, by) + radius, y_max, res),
            row_of_y(min(ay, by) - radius, y_max, res),
            h,
        )
        c0, c1 = cell_span(
            col_of_x(min(ax, bx) - radius, x_min, res),
            col_of_x(max(ax, bx) + radius, x_min, res),
            w,
        )
        for i in range(r0, r1):
            yc = cell_y(i, y_max, res)
            for j in range(c0, c1):
                d = point_segment_distance(cell_x(j, x_min, res), yc, ax, ay, bx, by)
                if d < radius:
                    out[i, j] += peak[n] * math.exp(-d * d * inv)
