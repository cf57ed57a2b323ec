"""Polygon fill with holes: even-odd scanline at cell-centre rows, union over polygons."""

from __future__ import annotations

import math

import numpy as np
from numba import njit

from riskprep.raster.grid import cell_span, cell_y, clip_cells, col_of_x, row_of_y


@njit(cache=True)
def _finite(xy: np.ndarray, a: int, b: int) -> bool:
    """Whether vertices ``xy[a:b]`` are all finite."""
    for p in range(a, b):
        if not (math.isfinite(xy[p, 0]) and math.isfinite(xy[p, 1])):
            return False
    return True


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
    satisfies ``x_a <= x < x_b`` between crossing pairs. Polygons are combined by union. A polygon
    with a non-finite vertex (in any of its rings) is skipped.
    """
    h, w = out.shape
    band_hi = y_max - 0.5 * res  # centre of row 0
    band_lo = y_max - (h - 0.5) * res  # centre of the last row
    n_poly = poly_start.shape[0] - 1
    for g in range(n_poly):
        r_first, r_last = poly_start[g], poly_start[g + 1]
        v0, v1 = ring_start[r_first], ring_start[r_last]
        if v1 - v0 < 3 or not _finite(xy, v0, v1):
            continue
        # Edges that cross some row centre of the grid: only they can change the parity there.
        edges = np.empty((v1 - v0, 4), dtype=np.float64)
        n_edges = 0
        for r in range(r_first, r_last):
            a, b = ring_start[r], ring_start[r + 1]
            for p in range(a, b):
                q = p + 1 if p + 1 < b else a
                ya, yb = xy[p, 1], xy[q, 1]
                if ya != yb and max(ya, yb) >= band_lo and min(ya, yb) <= band_hi:
                    edges[n_edges, 0] = xy[p, 0]
                    edges[n_edges, 1] = ya
                    edges[n_edges, 2] = xy[q, 0]
                    edges[n_edges, 3] = yb
                    n_edges += 1
        if n_edges < 2:
            continue
        ylo, yhi = edges[0, 1], edges[0, 1]
        for e in range(n_edges):
            ylo = min(ylo, edges[e, 1], edges[e, 3])
            yhi = max(yhi, edges[e, 1], edges[e, 3])
        i0, i1 = cell_span(row_of_y(yhi, y_max, res), row_of_y(ylo, y_max, res), h)
        xs = np.empty(n_edges, dtype=np.float64)
        for i in range(i0, i1):
            yc = cell_y(i, y_max, res)
            n = 0
            for e in range(n_edges):
                ya, yb = edges[e, 1], edges[e, 3]
                if (ya <= yc < yb) or (yb <= yc < ya):
                    xs[n] = edges[e, 0] + (yc - ya) / (yb - ya) * (edges[e, 2] - edges[e, 0])
                    n += 1
            if n < 2:
                continue
            cross = np.sort(xs[:n])
            for k in range(0, n - 1, 2):
                j0 = max(int(math.ceil(clip_cells(col_of_x(cross[k], x_min, res) - 0.5, w))), 0)
                j1 = min(int(math.ceil(clip_cells(col_of_x(cross[k + 1], x_min, res) - 0.5, w))), w)
                for j in range(j0, j1):
                    out[i, j] = value
