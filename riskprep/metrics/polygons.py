"""SparseDrive's collision test: exact polygon intersection (shapely) of the ego rectangle at the
heading estimated from the trajectory with the obstacle boxes of each step."""

from __future__ import annotations

import math

import numpy as np

from riskprep.geometry import box_corners_xy
from riskprep.metrics.protocols import EGO_LENGTH, EGO_OFFSET, EGO_WIDTH
from riskprep.predictions import (
    STEPS,
)
from riskprep.trajectory import central_headings


def box_corners(x: float, y: float, yaw: float, length: float, width: float) -> np.ndarray:
    """(4, 2) corners of one box (`riskprep.geometry.box_corners_xy`)."""
    return box_corners_xy(
        np.array([[x, y]]), np.array([length]), np.array([width]), np.array([yaw])
    )[0]


def sparsedrive_headings(xy: np.ndarray) -> np.ndarray:
    """SparseDrive's heading estimate of a (6, 2) trajectory (see the module docstring)."""
    if np.linalg.norm(xy[-1] - xy[0]) < 0.5:
        return np.full(len(xy), math.pi / 2)
    return central_headings(xy)


def polygon_hits(step: np.ndarray, corners: np.ndarray, xy: np.ndarray) -> np.ndarray:
    """(6,) whether the SparseDrive ego rectangle along ``xy`` (6, 2) intersects a box of its
    step (``step`` (n,), ``corners`` (n, 4, 2))."""
    import shapely

    yaw = sparsedrive_headings(xy)
    hits = np.zeros(STEPS, dtype=bool)
    for t in range(STEPS):
        sel = step == t
        if not sel.any():
            continue
        centre = xy[t] + EGO_OFFSET * np.array([math.cos(yaw[t]), math.sin(yaw[t])])
        ego = shapely.Polygon(box_corners(*centre, yaw[t], EGO_LENGTH, EGO_WIDTH))
        hits[t] = bool(shapely.intersects(ego, shapely.polygons(corners[sel])).any())
    return hits
