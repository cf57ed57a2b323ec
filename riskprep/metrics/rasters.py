"""The VAD and UniAD collision rasters: their 200 x 200 grids at 0.5 m, obstacle boxes filled with
``cv2.fillPoly``, the 32-cell ego footprint of ST-P3 / VAD / UniAD and its hits."""

from __future__ import annotations

import math

import numpy as np

from riskprep.metrics.protocols import EGO_LENGTH, EGO_OFFSET, EGO_WIDTH
from riskprep.predictions import (
    STEPS,
)

GRID = 200  # cells per side, 0.5 m, [-50, 50)


RES = 0.5


FIRST_BIN = -49.75  # centre of the first cell (VAD's bx)


def footprint_cells() -> tuple[np.ndarray, np.ndarray]:
    """The 32 (forward, lateral) bin indices of the ST-P3/VAD/UniAD ego footprint.

    The rectangle (length 4.084 forward, centre 0.5 m ahead; width 1.85) in bin-centre index space
    ``(m - (-49.75)) / 0.5`` spans forward [96.42, 104.58] and lateral [97.65, 101.35]; the integer
    points inside (what ``skimage.draw.polygon`` returns for it) are forward 97..104, lateral
    98..101.
    """
    fwd = (
        (-EGO_LENGTH / 2 + EGO_OFFSET - FIRST_BIN) / RES,
        (EGO_LENGTH / 2 + EGO_OFFSET - FIRST_BIN) / RES,
    )
    lat = ((-EGO_WIDTH / 2 - FIRST_BIN) / RES, (EGO_WIDTH / 2 - FIRST_BIN) / RES)
    r = np.arange(math.ceil(fwd[0]), math.floor(fwd[1]) + 1)
    c = np.arange(math.ceil(lat[0]), math.floor(lat[1]) + 1)
    rr, cc = np.meshgrid(r, c, indexing="ij")
    return rr.ravel(), cc.ravel()


def fill_obstacles(raster: np.ndarray, step: np.ndarray, corners: np.ndarray, flip_y: bool) -> None:
    """Rasterize boxes into ``raster`` (6, 200, 200): box j's (4, 2) ``corners[j]`` at step
    ``step[j]``, one `cv2.fillPoly` per box (one call for several boxes would leave their overlaps
    empty under the even-odd rule)."""
    import cv2

    col = np.round((corners[..., 0] - FIRST_BIN + RES / 2) / RES)
    row = np.round(((-corners[..., 1] if flip_y else corners[..., 1]) - FIRST_BIN + RES / 2) / RES)
    cells = np.stack([col, row], -1).astype(np.int32)
    for t, polygon in zip(step.tolist(), cells, strict=True):
        cv2.fillPoly(raster[t], [polygon], 1)


def raster_hits(raster: np.ndarray, xy: np.ndarray, vad: bool) -> np.ndarray:
    """(6,) whether the footprint at each waypoint touches an occupied cell of ``raster``
    (6, 200, 200)."""
    r, c = footprint_cells()
    fr = xy[:, 1:2] / RES + r  # forward index
    rows = (GRID - fr if vad else fr).astype(np.int32)
    cols = (xy[:, 0:1] / RES + c).astype(np.int32)
    rows, cols = np.clip(rows, 0, GRID - 1), np.clip(cols, 0, GRID - 1)
    return raster[np.arange(STEPS)[:, None], rows, cols].any(axis=1)
