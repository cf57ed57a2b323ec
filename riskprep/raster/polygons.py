"""Polygon fill with holes: even-odd scanline at cell-centre rows, union over polygons."""

from __future__ import annotations

import math

import numpy as np
from numba import njit

from riskprep.raster.grid import cell_y, col_of_x


@njit(cache=True)
def fill_polygons(
    out: np.ndarray,
    xy: np.ndarray,
    ring_start: np.ndarray,
    poly_start: np.ndarray,
    value: float,
    x_min: float,
    y_max: float,
    res: float,
) -> None:
    """Set ``out[i, j] = value`` for every cell centre inside any polygon (holes excluded).

    Args:
        out: (H, W) array, updated in place.
        xy: (P, 2) float64 vertices of all rings, metres; a ring is closed implicitly (its last
            vertex connects to its first; a repeated first vertex is harmless).
        ring_start: (R + 1,) int64 offsets of the rings in ``xy``.
        poly_start: (G + 1,) int64 offsets of each polygon's rings in the ring list; the first
            ring of a polygon is its exterior, the others its holes.
    Each polygon is filled by the even-odd rule over all of its rings, with the half-open
    crossing rule ``min(y0, y1) <= y < max(y0, y1)`` at row centres and columns whose centre x
    satisfies ``x_a <= x < x_b`` between crossing pairs. Polygons are combined by union.
    """
    h, w = out.shape
    n_poly = poly_start.shape[0] - 1
    for g in range(n_poly):
        r_first, r_last = poly_start[g], poly_start[g + 1]
        v0, v1 = ring_start[r_first], ring_start[r_last]
        if v1 - v0 < 3:
            continue
        ylo, yhi = xy[v0, 1], xy[v0, 1]
        for p in range(v0, v1):
            ylo = min(ylo, xy[p, 1])
            yhi = max(yhi, xy[p, 1])
        i0 = max(int(math.floor((y_max - yhi) / res - 0.5)), 0)
        i1 = min(int(math.ceil((y_max - ylo) / res - 0.5)) + 1, h)
        xs = np.empty(v1 - v0, dtype=np.float64)
        for i in range(i0, i1):
            yc = cell_y(i, y_max, res)
            n = 0
            for r in range(r_first, r_last):
                a, b = ring_start[r], ring_start[r + 1]
                for p in range(a, b):
                    q = p + 1 if p + 1 < b else a
                    ya, yb = xy[p, 1], xy[q, 1]
                    if (ya <= yc < yb) or (yb <= yc < ya):
                        t = (yc - ya) / (yb - ya)
                        xs[n] = xy[p, 0] + t * (xy[q, 0] - xy[p, 0])
                        n += 1
            if n < 2:
                continue
            cross = np.sort(xs[:n])
            for k in range(0, n - 1, 2):
                j0 = max(int(math.ceil(col_of_x(cross[k], x_min, res) - 0.5)), 0)
                j1 = min(int(math.ceil(col_of_x(cross[k + 1], x_min, res) - 0.5)), w)
                for j in range(j0, j1):
                    out[i, j] = value
