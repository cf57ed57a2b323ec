"""A protocol's collisions of one sample: its obstacles (`Obstacles` axis) met by the prediction
and the GT under its collision test (`Collision` axis: `riskprep.metrics.rasters` or
`riskprep.metrics.polygons`), and the per-step L2 and counted collisions of a split."""

from __future__ import annotations

import numpy as np

from riskprep.geometry import box_corners_xy
from riskprep.metrics.evalset import EvalSet
from riskprep.metrics.polygons import polygon_hits
from riskprep.metrics.protocols import UNIAD_CLASSES, VAD_CLASSES, ProtocolChoice, protocol_choice
from riskprep.metrics.rasters import GRID, fill_obstacles, raster_hits
from riskprep.predictions import (
    STEPS,
)


def obstacles(es: EvalSet, i: int, kind: str) -> tuple[np.ndarray, np.ndarray]:
    """The obstacles of sample ``i`` under the `Obstacles` rule ``kind``: (n,) step index 0..5 and
    (n, 4, 2) corners of each box."""
    b, m = es.boxes[i], es.box_mask[i]
    if kind == "current_boxes_propagated_vad":
        keep = (
            m[:, 0]
            & (b[:, 0, 5] > 0)
            & (np.abs(b[:, 0, 0]) < 15)
            & (np.abs(b[:, 0, 1]) < 30)
            & np.isin(es.names[i], list(VAD_CLASSES))
        )
        # the current box's size, moved to each future pose
        k, t = np.nonzero(keep[:, None] & m[:, 1:])
        at = b[k, t + 1]
        return t, box_corners_xy(at[:, :2], b[k, 0, 3], b[k, 0, 4], at[:, 2])
    if kind == "future_boxes_with_points":
        k, t = np.nonzero(m[:, 1:] & (b[:, 1:, 5] > 0))
    else:  # future_vehicle_boxes
        vehicles = np.isin(es.names[i], list(UNIAD_CLASSES))
        k, t = np.nonzero(vehicles[:, None] & m[:, 1:] & es.mask[i][None, :])
    at = b[k, t + 1]
    return t, box_corners_xy(at[:, :2], at[:, 3], at[:, 4], at[:, 2])


def collisions(es: EvalSet, i: int, c: ProtocolChoice, paths: list[np.ndarray]) -> list:
    """(6,) collision flags of each (6, 2) path of ``paths`` with sample ``i``'s obstacles under
    ``c`` (before any mask)."""
    step, corners = obstacles(es, i, c.obstacles)
    if c.collision == "polygon":
        return [polygon_hits(step, corners, xy) for xy in paths]
    vad = c.collision == "raster_vad"
    raster = np.zeros((STEPS, GRID, GRID), dtype=np.uint8)
    fill_obstacles(raster, step, corners, flip_y=vad)
    if not vad:
        raster[~es.mask[i]] = 1  # UniAD fills missing future frames with 255: the GT "collides"
    return [raster_hits(raster, xy, vad) for xy in paths]


def per_step(es: EvalSet, pred: np.ndarray, protocol: str) -> tuple[np.ndarray, np.ndarray]:
    """(N, 6) L2 and (N, 6) counted collisions of every sample of ``es``: the prediction hits (and
    the GT does not, with ``gt_collision_mask``); under ``all_gt_masked`` L2 0 and no collision at
    a missing future step."""
    c = protocol_choice(protocol)
    l2 = np.linalg.norm(pred - es.gt, axis=-1)
    col = np.zeros(l2.shape, dtype=bool)
    for i in range(len(es.tokens)):
        p, g = collisions(es, i, c, [pred[i], es.gt[i]])
        col[i] = p & ~g if c.gt_collision_mask else p
    if c.samples == "all_gt_masked":
        l2, col = np.where(es.mask, l2, 0.0), col & es.mask
    return l2, col
