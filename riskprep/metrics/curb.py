"""The curb rate (BEV-Planner's idea): the share of future steps at which the ego rectangle leaves
the drivable area of the cache's current-frame map raster."""

from __future__ import annotations

import math

import numpy as np

from riskprep.metrics.polygons import sparsedrive_headings
from riskprep.metrics.protocols import EGO_LENGTH, EGO_OFFSET, EGO_WIDTH

CURB_LATTICE = (5, 3)
"""The fewest footprint sample points of the curb metric: along the length x across the width."""


def footprint_points(xy: np.ndarray, spacing: float = 0.25) -> np.ndarray:
    """(N, 6, P, 2) points of the ego rectangle (4.084 x 1.85 m, centre 0.5 m ahead along the
    `sparsedrive_headings` heading) at each waypoint of (N, 6, 2) paths: a lattice edge to edge
    (corners, edge midpoints and centre included), at most ``spacing`` apart, at least
    `CURB_LATTICE`."""
    xy = np.asarray(xy, np.float64)
    yaw = np.stack([sparsedrive_headings(p) for p in xy]) if len(xy) else np.zeros(xy.shape[:2])
    fwd = np.stack([np.cos(yaw), np.sin(yaw)], -1)[:, :, None, :]
    left = np.stack([-np.sin(yaw), np.cos(yaw)], -1)[:, :, None, :]
    n_len = max(CURB_LATTICE[0], math.ceil(EGO_LENGTH / spacing) + 1)
    n_wid = max(CURB_LATTICE[1], math.ceil(EGO_WIDTH / spacing) + 1)
    n_len, n_wid = n_len + (n_len + 1) % 2, n_wid + (n_wid + 1) % 2  # odd: midpoints included
    u, v = np.meshgrid(
        np.linspace(-EGO_LENGTH / 2, EGO_LENGTH / 2, n_len),
        np.linspace(-EGO_WIDTH / 2, EGO_WIDTH / 2, n_wid),
        indexing="ij",
    )
    u, v = u.ravel()[:, None], v.ravel()[:, None]
    return xy[:, :, None, :] + (EGO_OFFSET + u) * fwd + v * left


def curb_flags(xy: np.ndarray, offroad: np.ndarray, grid: tuple[float, float, float]) -> np.ndarray:
    """(N, 6) bool: the ego footprint at each waypoint of (N, 6, 2) paths leaves the road, i.e. a
    `footprint_points` point (at most half a cell apart) lies in a cell where ``offroad``
    (N, H, W) is set (`offroad_cells`).
    ``grid`` is ``(x_min, y_max, res)``: cell (i, j) spans x in [x_min + j res, x_min + (j+1) res),
    y in (y_max - (i+1) res, y_max - i res]. A point outside the raster is unknown and never
    counts."""
    x_min, y_max, res = grid
    n, h, w = offroad.shape
    pts = footprint_points(xy, spacing=res / 2)
    col = np.floor((pts[..., 0] - x_min) / res)
    row = np.floor((y_max - pts[..., 1]) / res)
    inside = (row >= 0) & (row < h) & (col >= 0) & (col < w)
    r = np.where(inside, row, 0).astype(np.int64)
    c = np.where(inside, col, 0).astype(np.int64)
    hit = offroad[np.arange(n)[:, None, None], r, c] & inside
    return hit.any(axis=-1)
