"""Occupancy forecasts scored against a cache's ``occ``, and the two reference forecasts every world
model should beat. Torch-free: any forecaster's output can be scored.

Reference forecasts, from the cache arrays of a sample alone:

- **persistence**: the current occupancy ``occ[0]`` repeated at every future step (nothing moves);
- **constant velocity**: the current actors (``actors`` at the last history frame, the A nearest
  dynamic actors of `riskprep.schema`) moved along their velocity ``(vx, vy)`` with their heading
  held, their boxes filled on the risk grid by the same kernel as ``occ`` (`fill_boxes`, exact
  cell-centre rule), so that an actor that keeps its velocity is forecast exactly; the occupancy of
  ``occ[0]`` that those actors' current boxes do not explain (dynamic actors beyond the A nearest,
  whose state the cache does not keep) is held in place, as persistence holds it. Our choice: the
  cache stores only A actor states (16 in the mini spec), and dropping the others would make the
  reference worse than persistence for a reason that is not the constant-velocity assumption.

`forecast_scores` compares forecasts with the GT on one grid, per horizon: a cell is occupied in
the GT when its occupancy is at least 0.5 (on the risk grid ``occ`` is 0 / 1; pooled onto a coarser
grid it is the share of the cell that is occupied); IoU at 0.5 thresholds the forecast at 0.5;
AUPRC is the average precision of the forecast's values over every cell of the samples that have
that future step (sklearn's ``average_precision_score``).
"""

from __future__ import annotations

from typing import Any

import numpy as np
from sklearn.metrics import average_precision_score

from riskprep.raster.boxes import fill_boxes
from riskprep.raster.grid import RasterGrid
from riskprep.schema import ACTOR_FEATURES

_F = {name: i for i, name in enumerate(ACTOR_FEATURES)}


def _boxes(now: np.ndarray, xy: np.ndarray, yaw: np.ndarray, grid: RasterGrid) -> np.ndarray:
    """(H, W) bool: the cells whose centre lies in some box of ``now`` placed at ``xy``."""
    work = np.zeros((grid.height, grid.width))
    fill_boxes(
        work,
        np.ascontiguousarray(xy[:, 0]),
        np.ascontiguousarray(xy[:, 1]),
        np.ascontiguousarray(now[:, _F["length"]]),
        np.ascontiguousarray(now[:, _F["width"]]),
        yaw,
        np.ones(len(now)),
        grid.x_min,
        grid.y_max,
        grid.res,
    )
    return work > 0


def constant_velocity_occupancy(
    occ0: np.ndarray,
    actors: np.ndarray,
    actors_mask: np.ndarray,
    times: np.ndarray,
    grid: RasterGrid,
) -> np.ndarray:
    """The constant-velocity forecast of one sample (module docstring).

    Args:
        occ0: (H, W) ``occ[0]``, the current occupancy.
        actors: (A, T_h, F) ``actors`` (features `ACTOR_FEATURES`, planning frame).
        actors_mask: (A, T_h) ``actors_mask``; the actors annotated at the last history frame
            (the current keyframe) are moved.
        times: (n,) seconds after the current keyframe.
        grid: the risk grid.

    Returns:
        (n, H, W) uint8 occupancy: the moved boxes, and the cells of ``occ0`` outside the actors'
        current boxes.
    """
    now = actors[np.asarray(actors_mask)[:, -1] > 0, -1].astype(np.float64)
    velocity = np.nan_to_num(now[:, [_F["vx"], _F["vy"]]], nan=0.0, posinf=0.0, neginf=0.0)
    yaw = np.arctan2(now[:, _F["sin"]], now[:, _F["cos"]])
    xy = now[:, [_F["x"], _F["y"]]]
    rest = (np.asarray(occ0) > 0) & ~_boxes(now, xy, yaw, grid)
    out = np.zeros((len(times), grid.height, grid.width), dtype=np.uint8)
    for i, t in enumerate(np.asarray(times, dtype=np.float64)):
        out[i] = rest | _boxes(now, xy + velocity * t, yaw, grid)
    return out


def _iou(score: np.ndarray, positive: np.ndarray) -> float | None:
    predicted = score >= 0.5
    union = int((predicted | positive).sum())
    return float((predicted & positive).sum() / union) if union else None


def forecast_scores(
    forecasts: dict[str, np.ndarray],
    gt: np.ndarray,
    valid: np.ndarray,
    horizons: dict[str, int],
) -> dict[str, Any]:
    """IoU at 0.5 and AUPRC of each forecast against the GT, per horizon (module docstring).

    Args:
        forecasts: name -> (N, n, H, W) values in [0, 1] at the ``n`` horizons, on one grid.
        gt: (N, n, H, W) GT occupancy on that grid (the share of each cell occupied).
        valid: (N, n) bool, the sample has that future step.
        horizons: label -> index into the ``n`` axis (e.g. ``{"1s": 0, "2s": 1, "3s": 2}``).

    Returns:
        name -> label -> ``{"iou", "auprc"}`` (None without a positive cell), plus
        ``"samples"`` -> label -> the count of samples scored and ``"positive_cells"`` ->
        label -> the count of occupied GT cells.
    """
    out: dict[str, Any] = {name: {} for name in forecasts}
    out["samples"], out["positive_cells"] = {}, {}
    for label, i in horizons.items():
        keep = np.asarray(valid)[:, i]
        positive = gt[keep, i] >= 0.5
        out["samples"][label] = int(keep.sum())
        out["positive_cells"][label] = int(positive.sum())
        for name, values in forecasts.items():
            score = values[keep, i].astype(np.float64)
            out[name][label] = {
                "iou": _iou(score, positive),
                "auprc": float(average_precision_score(positive.ravel(), score.ravel()))
                if positive.any()
                else None,
            }
    return out
