"""The reference forecasts and the forecast scores (`riskprep.forecast`) on hand-made scenes: a box
moving at constant speed is forecast exactly by constant velocity and not by persistence."""

from __future__ import annotations

import math

import numpy as np
import pytest
from sklearn.metrics import average_precision_score

from riskprep.forecast import constant_velocity_occupancy, forecast_scores
from riskprep.raster.boxes import fill_boxes
from riskprep.raster.grid import RasterGrid
from riskprep.schema import ACTOR_FEATURES

GRID = RasterGrid(x_min=-10.0, y_max=20.0, res=1.0, height=30, width=20)
CAR = (4.5, 1.9)
TIMES = np.array([1.0, 2.0, 3.0])


def _box(x: float, y: float, yaw: float) -> np.ndarray:
    out = np.zeros((GRID.height, GRID.width))
    fill_boxes(
        out,
        np.array([x]),
        np.array([y]),
        np.array([CAR[0]]),
        np.array([CAR[1]]),
        np.array([yaw]),
        np.ones(1),
        GRID.x_min,
        GRID.y_max,
        GRID.res,
    )
    return out > 0


def _actors(rows: list[tuple[float, float, float, float, float]]) -> tuple[np.ndarray, np.ndarray]:
    """(A, T_h = 2, F) actors: (x, y, yaw, vx, vy) now, annotated at the current frame; one more
    actor that is not."""
    f = {n: i for i, n in enumerate(ACTOR_FEATURES)}
    actors = np.zeros((len(rows) + 1, 2, len(ACTOR_FEATURES)), np.float32)
    mask = np.zeros((len(rows) + 1, 2), np.uint8)
    for a, (x, y, yaw, vx, vy) in enumerate(rows):
        actors[a, -1, [f["x"], f["y"], f["cos"], f["sin"], f["vx"], f["vy"]]] = (
            x,
            y,
            math.cos(yaw),
            math.sin(yaw),
            vx,
            vy,
        )
        actors[a, -1, [f["length"], f["width"], f["is_vehicle"]]] = (*CAR, 1.0)
        mask[a, -1] = 1
    actors[-1, -1, [f["x"], f["y"], f["length"], f["width"], f["vx"]]] = (5.0, 5.0, 4.0, 2.0, 9.0)
    return actors, mask


def _iou(a: np.ndarray, b: np.ndarray) -> float:
    return (a & b).sum() / (a | b).sum()


def test_constant_velocity_forecasts_a_box_at_constant_speed_exactly():
    # a car heading +y at 2 m/s from (0, 0); a pedestrian-sized blob at (-8, 15) no actor explains
    actors, mask = _actors([(0.0, 0.0, math.pi / 2, 0.0, 2.0)])
    blob = np.zeros((GRID.height, GRID.width), bool)
    blob[4:6, 1:3] = True
    occ = np.stack([_box(0.0, 2.0 * t, math.pi / 2) | blob for t in (0.0, *TIMES)])
    cv = constant_velocity_occupancy(occ[0], actors, mask, TIMES, GRID)
    assert cv.dtype == np.uint8 and cv.shape == (3, GRID.height, GRID.width)
    for i in range(3):
        np.testing.assert_array_equal(cv[i] > 0, occ[i + 1])  # exact: IoU 1
        assert _iou(occ[0], occ[i + 1]) < 1.0  # persistence is not
    # the car's current cells are vacated: only the blob and the moved car remain
    assert not (cv[2] & _box(0.0, 0.0, math.pi / 2) & ~_box(0.0, 6.0, math.pi / 2)).any()
    # a standing actor is forecast where it stands: constant velocity = persistence
    still, still_mask = _actors([(3.0, 8.0, 0.3, 0.0, 0.0)])
    now = _box(3.0, 8.0, 0.3)
    np.testing.assert_array_equal(
        constant_velocity_occupancy(now, still, still_mask, TIMES, GRID), np.stack([now] * 3)
    )


def test_forecast_scores_by_hand():
    gt = np.zeros((2, 1, 2, 2))
    gt[0, 0] = [[1.0, 0.5], [0.4, 0.0]]  # occupied: the cells >= 0.5
    gt[1, 0] = [[1.0, 1.0], [1.0, 1.0]]  # sample 1 has no such future step: left out
    valid = np.array([[True], [False]])
    good = np.zeros_like(gt)
    good[0, 0] = [[0.9, 0.6], [0.2, 0.1]]
    half = np.zeros_like(gt)
    half[0, 0] = [[0.9, 0.1], [0.7, 0.0]]
    out = forecast_scores({"good": good, "half": half}, gt, valid, {"1s": 0})
    assert out["samples"] == {"1s": 1} and out["positive_cells"] == {"1s": 2}
    assert out["good"]["1s"] == {"iou": 1.0, "auprc": 1.0}
    # half: predicts cells 0 and 2 at 0.5, the GT holds 0 and 1: IoU 1 / 3
    assert out["half"]["1s"]["iou"] == pytest.approx(1 / 3)
    assert out["half"]["1s"]["auprc"] == pytest.approx(
        average_precision_score([1, 1, 0, 0], [0.9, 0.1, 0.7, 0.0])
    )
    # without an occupied GT cell: IoU 0 (two cells predicted), no AUPRC
    empty = forecast_scores({"good": good}, np.zeros_like(gt), valid, {"1s": 0})
    assert empty["good"]["1s"] == {"iou": 0.0, "auprc": None}
