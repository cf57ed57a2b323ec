"""Open-loop planning metrics from a risk cache: the VAD / ST-P3, SparseDrive and UniAD protocols.

Predictions of any planner are scored against the cache's GT (``ego_fut`` in float64, the object
boxes ``fut_boxes``). All trajectories are in the planning frame (current LIDAR_TOP: x right,
y forward, metres), 6 waypoints at the future keyframes. A predictions file is a parquet table with
columns ``sample_token`` (string) and ``traj`` (list of 12 float64: x1, y1, ..., x6, y6).

``vad`` (the protocol behind the VAD / SparseDrive / DiffusionDrive tables), ported to its integer
arithmetic: obstacles are the *current* keyframe's boxes with lidar points > 0, centre strictly
inside x in (-15, 15), y in (-30, 30), and a category among the human and vehicle classes that
VAD keeps (chosen by category **name**: VAD's indices assume the 32-class lidarseg table), moved
along their GT future (size of the current box), filled with ``cv2.fillPoly`` on a 200 x 200, 0.5 m
raster at ``col = round((x + 50) / 0.5)``, ``row = round((50 - y) / 0.5)`` (numpy's round-half-even);
the ego is VAD's 32-cell axis-aligned footprint at ``row = int(200 - (y / 0.5 + r))``,
``col = int(x / 0.5 + c)``, clipped to the grid; a step counts if the prediction hits and the GT
does not (``obj_box_col``); per sample the mean over steps up to 1 / 2 / 3 s, then the mean over
samples with a complete future. L2 is the mean over steps up to each horizon.

``sparsedrive``: obstacles are every box annotated at each future keyframe with lidar points > 0
(no class or range filter); exact polygon intersection (shapely) with the ego rectangle
4.084 x 1.85 m centred 0.5 m ahead along the heading estimated from the trajectory (central
differences with the origin prepended, backward at the last step, pi/2 throughout if the
trajectory moves less than 0.5 m); the same masking and aggregation as ``vad``.

``uniad``: obstacles are the vehicle boxes (car, truck, construction, bus, trailer, motorcycle,
bicycle) annotated at each future keyframe, no lidar-point filter, rasterized on UniAD's grid
(``col = round((x + 50) / 0.5)``, ``row = round((y + 50) / 0.5)``); the ego footprint at
``row = int(y / 0.5 + r)``, ``col = int(x / 0.5 + c)``; the value *at* 1 / 2 / 3 s (steps 2, 4, 6),
averaged over *all* samples with the GT mask (missing future steps count 0 for L2 and never collide).

Differences from the original code bases, all immaterial on nuScenes: keyframe-aligned future
boxes (VAD walks annotation ``next`` links, which skip a keyframe where an instance has a gap);
objects are those within ``actors.box_radius`` of the lidar origin (a trajectory reaching beyond
that could miss obstacles); float64 throughout (VAD runs the GT through float32).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from riskprep.geometry import box_corners_xy
from riskprep.sources.base import CATEGORIES
from riskprep.store import RiskCache
from riskprep.trajectory import central_headings

STEPS = 6
HORIZONS = {"1s": 2, "2s": 4, "3s": 6}
EGO_LENGTH, EGO_WIDTH, EGO_OFFSET = 4.084, 1.85, 0.5
GRID = 200  # cells per side, 0.5 m, [-50, 50)
RES = 0.5
FIRST_BIN = -49.75  # centre of the first cell (VAD's bx)

VAD_CLASSES = frozenset({
    "human.pedestrian.adult", "human.pedestrian.child", "human.pedestrian.construction_worker",
    "human.pedestrian.police_officer", "vehicle.bicycle", "vehicle.bus.bendy", "vehicle.bus.rigid", "vehicle.car",
    "vehicle.construction", "vehicle.motorcycle", "vehicle.trailer", "vehicle.truck",
})
"""VAD's human {2..8} and vehicle {14..23} indices of the lidarseg table, minus what mmdet3d's
NameMapping drops before (ambulance, police car, personal mobility, stroller, wheelchair)."""

UNIAD_CLASSES = frozenset({
    "vehicle.car", "vehicle.truck", "vehicle.construction", "vehicle.bus.bendy", "vehicle.bus.rigid",
    "vehicle.trailer", "vehicle.motorcycle", "vehicle.bicycle",
})
"""UniAD's occupancy vehicle classes (car, truck, construction_vehicle, bus, trailer, motorcycle, bicycle)."""


class PredictionError(ValueError):
    """Predictions do not match the cache (missing or unknown tokens, wrong shape, non-finite values)."""


@dataclass(frozen=True)
class EvalSet:
    """GT of the samples to score, from a cache.

    Attributes:
        tokens: (N,) sample tokens.
        gt: (N, 6, 2) float64 GT lidar-origin path; mask: (N, 6) where the future keyframe exists.
        boxes: (N, B, 7, 6) object boxes at t = 0..6 (x, y, yaw, length, width, lidar points).
        box_mask: (N, B, 7); names: (N, B) object category names ('' for empty slots).
    """

    tokens: np.ndarray
    gt: np.ndarray
    mask: np.ndarray
    boxes: np.ndarray
    box_mask: np.ndarray
    names: np.ndarray


def load_eval_set(cache: RiskCache, split: str | None = "val") -> EvalSet:
    """Every sample of ``split`` (all splits if None) with its GT."""
    fields = ("ego_fut", "ego_fut_mask", "fut_boxes", "fut_boxes_mask", "fut_boxes_class")
    rows = cache.select(split=split)
    if len(rows) == 0:
        raise ValueError(f"{cache.url}: no samples in split {split!r}")
    data = cache.read_rows(rows, fields)
    cat = data["fut_boxes_class"]
    names = np.asarray(CATEGORIES + ("",), dtype=object)[cat]  # code -1 (empty slot) -> ""
    return EvalSet(
        tokens=cache.columns["token"][rows],
        gt=data["ego_fut"][..., :2].astype(np.float64),
        mask=data["ego_fut_mask"].astype(bool),
        boxes=data["fut_boxes"].astype(np.float64),
        box_mask=data["fut_boxes_mask"].astype(bool),
        names=names,
    )


def read_predictions(path: str | Path) -> dict[str, np.ndarray]:
    """``sample_token -> (6, 2) float64`` from a predictions parquet file (see the module docstring)."""
    table = pq.read_table(path)
    missing = {"sample_token", "traj"} - set(table.column_names)
    if missing:
        raise PredictionError(f"{path}: missing column(s) {', '.join(sorted(missing))}")
    out = {}
    for token, traj in zip(table.column("sample_token").to_pylist(), table.column("traj").to_pylist()):
        arr = np.asarray(traj, dtype=np.float64)
        if arr.shape != (2 * STEPS,) or not np.isfinite(arr).all():
            raise PredictionError(f"{path}: sample {token}: traj must be 12 finite numbers, got {arr.shape}")
        out[token] = arr.reshape(STEPS, 2)
    return out


def write_predictions(path: str | Path, predictions: dict[str, np.ndarray]) -> Path:
    """Write ``sample_token -> (6, 2)`` trajectories as a predictions parquet file."""
    tokens = sorted(predictions)
    table = pa.table({"sample_token": pa.array(tokens, pa.string()),
                      "traj": pa.array([np.asarray(predictions[t], np.float64).reshape(-1).tolist() for t in tokens],
                                       pa.list_(pa.float64()))})
    pq.write_table(table, path)
    return Path(path)


def _align(es: EvalSet, predictions: dict[str, np.ndarray]) -> np.ndarray:
    have = set(predictions)
    missing = [t for t in es.tokens if t not in have]
    if missing:
        raise PredictionError(f"no prediction for {len(missing)} of {len(es.tokens)} samples, e.g. {missing[0]}")
    unknown = have - set(es.tokens)
    if unknown:
        raise PredictionError(f"{len(unknown)} predictions for samples not in the evaluation set, "
                              f"e.g. {sorted(unknown)[0]}")
    return np.stack([np.asarray(predictions[t], dtype=np.float64) for t in es.tokens])


# --------------------------------------------------------------------------------- raster helpers


def footprint_cells() -> tuple[np.ndarray, np.ndarray]:
    """The 32 (forward, lateral) bin indices of the ST-P3/VAD/UniAD ego footprint.

    The rectangle (length 4.084 forward, centre 0.5 m ahead; width 1.85) in bin-centre index space
    ``(m - (-49.75)) / 0.5`` spans forward [96.42, 104.58] and lateral [97.65, 101.35]; the integer
    points inside (what ``skimage.draw.polygon`` returns for it) are forward 97..104, lateral 98..101.
    """
    fwd = ((-EGO_LENGTH / 2 + EGO_OFFSET - FIRST_BIN) / RES, (EGO_LENGTH / 2 + EGO_OFFSET - FIRST_BIN) / RES)
    lat = ((-EGO_WIDTH / 2 - FIRST_BIN) / RES, (EGO_WIDTH / 2 - FIRST_BIN) / RES)
    r = np.arange(math.ceil(fwd[0]), math.floor(fwd[1]) + 1)
    c = np.arange(math.ceil(lat[0]), math.floor(lat[1]) + 1)
    rr, cc = np.meshgrid(r, c, indexing="ij")
    return rr.ravel(), cc.ravel()


def _corners(x: float, y: float, yaw: float, length: float, width: float) -> np.ndarray:
    """(4, 2) corners of one box (`riskprep.geometry.box_corners_xy`)."""
    return box_corners_xy(np.array([[x, y]]), np.array([length]), np.array([width]), np.array([yaw]))[0]


def _fill(raster: np.ndarray, corners: np.ndarray, flip_y: bool) -> None:
    import cv2

    col = np.round((corners[:, 0] - FIRST_BIN + RES / 2) / RES)
    row = np.round(((-corners[:, 1] if flip_y else corners[:, 1]) - FIRST_BIN + RES / 2) / RES)
    cv2.fillPoly(raster, [np.stack([col, row], -1).astype(np.int32)], 1)


def _raster_hits(raster: np.ndarray, xy: np.ndarray, vad: bool) -> np.ndarray:
    """(6,) whether the footprint at each waypoint touches an occupied cell of ``raster`` (6, 200, 200)."""
    r, c = footprint_cells()
    fr = xy[:, 1:2] / RES + r  # forward index
    rows = (GRID - fr if vad else fr).astype(np.int32)
    cols = (xy[:, 0:1] / RES + c).astype(np.int32)
    rows, cols = np.clip(rows, 0, GRID - 1), np.clip(cols, 0, GRID - 1)
    return raster[np.arange(STEPS)[:, None], rows, cols].any(axis=1)


# -------------------------------------------------------------------------------------- protocols


def _vad_obstacles(es: EvalSet, i: int) -> np.ndarray:
    raster = np.zeros((STEPS, GRID, GRID), dtype=np.uint8)
    b, m = es.boxes[i], es.box_mask[i]
    keep = (m[:, 0] & (b[:, 0, 5] > 0) & (np.abs(b[:, 0, 0]) < 15) & (np.abs(b[:, 0, 1]) < 30)
            & np.isin(es.names[i], list(VAD_CLASSES)))
    for k in np.flatnonzero(keep):
        for t in range(1, STEPS + 1):
            if m[k, t]:
                _fill(raster[t - 1], _corners(b[k, t, 0], b[k, t, 1], b[k, t, 2], b[k, 0, 3], b[k, 0, 4]), flip_y=True)
    return raster


def _uniad_obstacles(es: EvalSet, i: int) -> np.ndarray:
    raster = np.zeros((STEPS, GRID, GRID), dtype=np.uint8)
    b, m = es.boxes[i], es.box_mask[i]
    vehicles = np.isin(es.names[i], list(UNIAD_CLASSES))
    for t in range(1, STEPS + 1):
        if not es.mask[i, t - 1]:
            raster[t - 1] = 1  # UniAD fills missing future frames with 255: the GT always "collides"
            continue
        for k in np.flatnonzero(vehicles & m[:, t]):
            _fill(raster[t - 1], _corners(*b[k, t, :5]), flip_y=False)
    return raster


def sparsedrive_headings(xy: np.ndarray) -> np.ndarray:
    """SparseDrive's heading estimate of a (6, 2) trajectory (see the module docstring)."""
    if np.linalg.norm(xy[-1] - xy[0]) < 0.5:
        return np.full(len(xy), math.pi / 2)
    return central_headings(xy)


def _polygon_hits(es: EvalSet, i: int, xy: np.ndarray) -> np.ndarray:
    import shapely

    yaw = sparsedrive_headings(xy)
    b, m = es.boxes[i], es.box_mask[i]
    hits = np.zeros(STEPS, dtype=bool)
    for t in range(1, STEPS + 1):
        sel = m[:, t] & (b[:, t, 5] > 0)
        if not sel.any():
            continue
        centre = xy[t - 1] + EGO_OFFSET * np.array([math.cos(yaw[t - 1]), math.sin(yaw[t - 1])])
        ego = shapely.Polygon(_corners(*centre, yaw[t - 1], EGO_LENGTH, EGO_WIDTH))
        rows = b[sel, t]
        boxes = shapely.polygons(box_corners_xy(rows[:, :2], rows[:, 3], rows[:, 4], rows[:, 2]))
        hits[t - 1] = bool(shapely.intersects(ego, boxes).any())
    return hits


def _per_step(es: EvalSet, pred: np.ndarray, protocol: str) -> tuple[np.ndarray, np.ndarray]:
    """(N, 6) L2 and (N, 6) obj_box_col (prediction hits and GT does not) of every sample."""
    l2 = np.linalg.norm(pred - es.gt, axis=-1)
    col = np.zeros(l2.shape, dtype=bool)
    for i in range(len(es.tokens)):
        if protocol == "sparsedrive":
            p, g = _polygon_hits(es, i, pred[i]), _polygon_hits(es, i, es.gt[i])
        else:
            raster = _vad_obstacles(es, i) if protocol == "vad" else _uniad_obstacles(es, i)
            p, g = _raster_hits(raster, pred[i], protocol == "vad"), _raster_hits(raster, es.gt[i], protocol == "vad")
        col[i] = p & ~g
    return l2, col


def _summary(values: dict[str, float]) -> dict[str, float]:
    return {**values, "avg": float(np.mean(list(values.values())))}


def _prefix_means(x: np.ndarray) -> np.ndarray:
    """(n, 6) per-step values -> (n, 3) their means over the steps up to 1 / 2 / 3 s."""
    return np.stack([x[:, :k].mean(axis=1) for k in HORIZONS.values()], axis=1)


def sample_scores(es: EvalSet, pred: np.ndarray, protocol: str) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Per-sample metrics of ``pred`` (N, 6, 2) under ``protocol``, whose means over the samples are
    `score` (paired comparisons and bootstraps over samples start from these).

    Returns:
        ``keep`` (n,) int64 the positions of the samples the protocol counts, and (n, 3) float64
        ``l2`` (m) and ``collision`` (share of colliding steps in [0, 1], not %) at 1 / 2 / 3 s:
        means over the steps up to each horizon (``vad``, ``sparsedrive``) or the values at it
        (``uniad``).
    """
    if protocol not in PROTOCOLS:
        raise ValueError(f"protocol must be one of {', '.join(PROTOCOLS)}, got {protocol!r}")
    if protocol == "uniad":
        keep = np.arange(len(es.tokens))
        l2, col = _per_step(es, pred, protocol)
        l2 = np.where(es.mask, l2, 0.0)
        steps = [k - 1 for k in HORIZONS.values()]
        return keep, l2[:, steps], col[:, steps].astype(np.float64)
    keep = np.flatnonzero(es.mask.all(axis=1))
    sub = EvalSet(*(getattr(es, f)[keep] for f in EvalSet.__dataclass_fields__))
    l2, col = _per_step(sub, pred[keep], protocol)
    return keep, _prefix_means(l2), _prefix_means(col.astype(np.float64))


def score(es: EvalSet, pred: np.ndarray, protocol: str) -> dict[str, Any]:
    """Metrics of ``pred`` (N, 6, 2) under ``protocol``; CR in percent. See the module docstring."""
    keep, l2, col = sample_scores(es, pred, protocol)
    n = len(keep)
    L2 = {h: float(l2[:, i].mean()) if n else float("nan") for i, h in enumerate(HORIZONS)}
    CR = {h: float(100.0 * col[:, i].mean()) if n else float("nan") for i, h in enumerate(HORIZONS)}
    denominator = ("all samples (GT-masked), values at steps 2/4/6" if protocol == "uniad"
                   else "samples with a complete 6-keyframe future, means over steps up to each horizon")
    return {"protocol": protocol, "n_samples": n, "denominator": denominator, "L2": _summary(L2), "CR": _summary(CR)}


PROTOCOLS = {
    "vad": "VAD / ST-P3 (raster, current boxes propagated, 32-cell footprint)",
    "sparsedrive": "SparseDrive / DiffusionDrive (polygons, every future box with lidar points)",
    "uniad": "UniAD (vehicle raster per future frame, value at the horizon over all samples)",
}


def evaluate_predictions(cache_path: str, predictions: dict[str, np.ndarray] | str | Path, protocol: str,
                         split: str | None = "val") -> dict[str, Any]:
    """Score a predictions dict or parquet file against a cache's ``split`` under ``protocol``."""
    cache = RiskCache(cache_path)
    es = load_eval_set(cache, split)
    if not isinstance(predictions, dict):
        predictions = read_predictions(predictions)
    return score(es, _align(es, predictions), protocol)


def format_result(r: dict[str, Any]) -> str:
    """A Table-I style text block."""
    h = ["1s", "2s", "3s", "avg"]
    return (f"protocol {r['protocol']}: {PROTOCOLS[r['protocol']]}\n"
            f"n = {r['n_samples']} ({r['denominator']})\n"
            f"L2 (m)  " + "  ".join(f"{k} {r['L2'][k]:.3f}" for k in h) + "\n"
            "CR (%)  " + "  ".join(f"{k} {r['CR'][k]:.3f}" for k in h))
