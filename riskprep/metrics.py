"""Open-loop planning metrics from a risk cache: the VAD / ST-P3, SparseDrive and UniAD protocols.

Predictions of any planner are scored against the cache's GT (``ego_fut`` in float64, the object
boxes ``fut_boxes``). All trajectories are in the planning frame (current LIDAR_TOP: x right,
y forward, metres), 6 waypoints at the future keyframes. A predictions file is a parquet table with
columns ``sample_token`` (string) and ``traj`` (list of 12 float64: x1, y1, ..., x6, y6; integer
values, large or fixed-size lists are accepted; other columns are ignored): each token at most
once, no nulls, NaN, inf or coordinate beyond +-1e5 m (`MAX_ABS`). It must cover exactly the
samples the protocol scores in the evaluated split (`scored_rows`: those with a complete future for
``vad`` and ``sparsedrive``, all for ``uniad``). Predictions for the split's other samples are
ignored (``n_ignored``); a token outside the split is an error, and so is a scored sample without a
prediction, unless ``allow_missing`` (``--allow-missing``) scores the covered ones only, reported
as ``n_samples`` of ``n_protocol``. Each violation is a `PredictionError` naming the column, why the
file is not parquet, or the first offending tokens and their count.

``vad`` (the protocol behind the VAD / SparseDrive / DiffusionDrive tables), ported to its integer
arithmetic: obstacles are the *current* keyframe's boxes with lidar points > 0, centre strictly
inside x in (-15, 15), y in (-30, 30), and a category among the human and vehicle classes that VAD
keeps (chosen by category **name**: VAD's indices assume the 32-class lidarseg table), moved along
their GT future (size of the current box), filled with ``cv2.fillPoly`` on a 200 x 200, 0.5 m raster
at ``col = round((x + 50) / 0.5)``, ``row = round((50 - y) / 0.5)`` (numpy's round-half-even); the
ego is VAD's 32-cell axis-aligned footprint at ``row = int(200 - (y / 0.5 + r))``,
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
averaged over *all* samples with the GT mask (missing future steps count 0 for L2 and never
collide).

Differences from the original code bases, all immaterial on nuScenes: keyframe-aligned future
boxes (VAD walks annotation ``next`` links, which skip a keyframe where an instance has a gap);
objects are those within ``actors.box_radius`` of the lidar origin (a trajectory reaching beyond
that could miss obstacles); float64 throughout (VAD runs the GT through float32).
"""

from __future__ import annotations

import math
import os
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc
import pyarrow.parquet as pq

from riskprep.errors import InputError, PredictionError
from riskprep.geometry import box_corners_xy
from riskprep.parquet import read_table
from riskprep.sources.base import CATEGORIES
from riskprep.store.reader import RiskCache
from riskprep.trajectory import central_headings

STEPS = 6
HORIZONS = {"1s": 2, "2s": 4, "3s": 6}
EGO_LENGTH, EGO_WIDTH, EGO_OFFSET = 4.084, 1.85, 0.5
GRID = 200  # cells per side, 0.5 m, [-50, 50)
RES = 0.5
FIRST_BIN = -49.75  # centre of the first cell (VAD's bx)

VAD_CLASSES = frozenset(
    {
        "human.pedestrian.adult",
        "human.pedestrian.child",
        "human.pedestrian.construction_worker",
        "human.pedestrian.police_officer",
        "vehicle.bicycle",
        "vehicle.bus.bendy",
        "vehicle.bus.rigid",
        "vehicle.car",
        "vehicle.construction",
        "vehicle.motorcycle",
        "vehicle.trailer",
        "vehicle.truck",
    }
)
"""VAD's human {2..8} and vehicle {14..23} indices of the lidarseg table, minus what mmdet3d's
NameMapping drops before (ambulance, police car, personal mobility, stroller, wheelchair)."""

UNIAD_CLASSES = frozenset(
    {
        "vehicle.car",
        "vehicle.truck",
        "vehicle.construction",
        "vehicle.bus.bendy",
        "vehicle.bus.rigid",
        "vehicle.trailer",
        "vehicle.motorcycle",
        "vehicle.bicycle",
    }
)
"""UniAD's occupancy vehicle classes (car, truck, construction_vehicle, bus, trailer,
motorcycle, bicycle)."""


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

    def subset(self, rows: np.ndarray) -> EvalSet:
        """The samples at positions ``rows``."""
        return EvalSet(*(getattr(self, f)[rows] for f in self.__dataclass_fields__))


def load_eval_set(cache: RiskCache, split: str | None = "val") -> EvalSet:
    """Every sample of ``split`` (all splits if None) with its GT."""
    fields = ("ego_fut", "ego_fut_mask", "fut_boxes", "fut_boxes_mask", "fut_boxes_class")
    rows = cache.select(split=split)
    if len(rows) == 0:
        raise InputError(f"{cache.url}: no samples in split {split!r}")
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


SHOWN = 5
"""How many offending tokens an error message lists."""
MAX_ABS = 1e5
"""The largest coordinate (m) a waypoint may have; beyond, the rasters' integer cells and L2
would overflow."""


def _listing(items: Sequence[str]) -> str:
    """``a, b, c, d, e and 7 more``: the first `SHOWN` of ``items``."""
    more = f" and {len(items) - SHOWN} more" if len(items) > SHOWN else ""
    return ", ".join(items[:SHOWN]) + more


def _read_table(path: str | Path) -> pa.Table:
    """The parquet table at ``path``; never interprets anything but parquet."""
    path = Path(path)
    if not path.exists():
        raise FileNotFoundError(2, os.strerror(2), str(path))
    if not path.is_file():
        raise PredictionError(f"{path}: not a file (a predictions file is one parquet file)")
    if path.stat().st_size == 0:
        raise PredictionError(f"{path}: empty file (0 bytes), not a parquet file")
    try:
        table = read_table(path)
        table.validate(full=True)  # e.g. invalid UTF-8 in a string column
    except (pa.ArrowException, OSError) as exc:
        raise PredictionError(f"{path}: not a readable parquet file ({exc})") from None
    return table


def _is_numeric_list(t: pa.DataType) -> bool:
    lists = (
        pa.types.is_list(t)
        or pa.types.is_large_list(t)
        or pa.types.is_fixed_size_list(t)
        or pa.types.is_list_view(t)
        or pa.types.is_large_list_view(t)
    )
    return lists and (pa.types.is_integer(t.value_type) or pa.types.is_floating(t.value_type))


def _is_string(t: pa.DataType) -> bool:
    if pa.types.is_dictionary(t):
        t = t.value_type
    return pa.types.is_string(t) or pa.types.is_large_string(t) or pa.types.is_string_view(t)


def _table_predictions(table: pa.Table, source: str) -> dict[str, np.ndarray]:
    """``sample_token -> (6, 2)`` from a predictions table, or a `PredictionError` naming the
    offending tokens (the first `SHOWN`) of the first violated rule."""
    missing = [c for c in ("sample_token", "traj") if c not in table.column_names]
    if missing:
        raise PredictionError(
            f"{source}: missing column(s) {', '.join(missing)} "
            f"(has {', '.join(table.column_names) or 'no columns'})"
        )
    twice = [c for c in ("sample_token", "traj") if table.column_names.count(c) > 1]
    if twice:
        raise PredictionError(f"{source}: column(s) {', '.join(twice)} appear more than once")
    tok_type, traj_type = table.schema.field("sample_token").type, table.schema.field("traj").type
    if not _is_string(tok_type):
        raise PredictionError(f"{source}: column sample_token is {tok_type}, not string")
    if not _is_numeric_list(traj_type):
        raise PredictionError(
            f"{source}: column traj is {traj_type}, not a flat list of 12 numbers "
            "(x1, y1, ..., x6, y6)"
        )
    if table.num_rows == 0:
        raise PredictionError(f"{source}: no rows")
    tok = table.column("sample_token").cast(pa.string()).combine_chunks()
    if tok.null_count:
        rows = np.flatnonzero(tok.is_null().to_numpy(zero_copy_only=False))
        raise PredictionError(
            f"{source}: {len(rows)} null sample_token(s), rows {_listing([str(r) for r in rows])}"
        )
    tokens = np.asarray(tok.to_pylist(), dtype=object)
    uniq, first, counts = np.unique(tokens, return_index=True, return_counts=True)
    dup = np.argsort(first[counts > 1])
    if len(dup):
        items = [
            f"{t} ({c} rows)"
            for t, c in zip(uniq[counts > 1][dup], counts[counts > 1][dup], strict=True)
        ]
        raise PredictionError(
            f"{source}: {len(items)} duplicated sample_token(s): {_listing(items)}"
        )
    traj = table.column("traj").cast(pa.list_(pa.float64()), safe=False).combine_chunks()
    lengths = pc.list_value_length(traj).fill_null(-1).to_numpy(zero_copy_only=False)
    values = traj.flatten()
    parents = pc.list_parent_indices(traj).to_numpy(zero_copy_only=False)
    flat = values.to_numpy(zero_copy_only=False)
    checks = (  # (what, offending rows, detail of a row) in the order reported
        ("traj is null", traj.is_null().to_numpy(zero_copy_only=False), None),
        (f"traj is not {2 * STEPS} numbers", lengths != 2 * STEPS, lambda r: f"{lengths[r]}"),
        (
            "traj holds null values",
            np.isin(
                np.arange(len(tokens)), parents[values.is_null().to_numpy(zero_copy_only=False)]
            ),
            None,
        ),
        (
            "traj holds NaN or inf",
            np.isin(np.arange(len(tokens)), parents[~np.isfinite(flat)]),
            None,
        ),
        (
            f"traj holds a value beyond +-{MAX_ABS:g} m",
            np.isin(np.arange(len(tokens)), parents[np.abs(flat) > MAX_ABS]),
            None,
        ),
    )
    for what, bad, detail in checks:
        rows = np.flatnonzero(bad)
        if len(rows):
            items = [f"{tokens[r]} ({detail(r)})" if detail else tokens[r] for r in rows]
            raise PredictionError(
                f"{source}: {len(rows)} sample(s) where {what}: {_listing(items)}"
            )
    return dict(zip(tokens.tolist(), flat.reshape(len(tokens), STEPS, 2), strict=True))


def read_predictions(path: str | Path) -> dict[str, np.ndarray]:
    """``sample_token -> (6, 2)`` float64 from a predictions parquet file (see the module
    docstring).

    Raises:
        PredictionError: not a parquet file, a missing or mistyped column, or a row that breaks a
            rule (null, duplicated token, not 12 finite numbers), naming the first offending tokens.
        FileNotFoundError: ``path`` does not exist.
    """
    return _table_predictions(_read_table(path), str(path))


def _dict_predictions(predictions: dict[str, Any]) -> dict[str, np.ndarray]:
    """A ``token -> (6, 2) or (12,)`` dict checked by the rules of a predictions file."""
    bad_keys = [repr(k) for k in predictions if not isinstance(k, str)]
    if bad_keys:
        raise PredictionError(
            f"predictions: {len(bad_keys)} key(s) not a string sample token: {_listing(bad_keys)}"
        )
    rows, bad = [], []
    for token, traj in predictions.items():
        try:
            arr = np.asarray(traj, dtype=np.float64)
        except (TypeError, ValueError):
            arr = None
        if arr is None or arr.shape not in ((STEPS, 2), (2 * STEPS,)):
            bad.append(f"{token} ({'not numbers' if arr is None else arr.shape})")
        else:
            rows.append(arr.reshape(-1))
    if bad:
        raise PredictionError(
            f"predictions: {len(bad)} sample(s) where traj is not ({STEPS}, 2) numbers: "
            f"{_listing(bad)}"
        )
    table = pa.table(
        {
            "sample_token": pa.array(list(predictions), pa.string()),
            "traj": pa.array(rows, pa.list_(pa.float64())),
        }
    )
    return _table_predictions(table, "predictions")


def write_predictions(path: str | Path, predictions: dict[str, np.ndarray]) -> Path:
    """Write ``sample_token -> (6, 2)`` trajectories as a predictions parquet file."""
    tokens = sorted(predictions)
    table = pa.table(
        {
            "sample_token": pa.array(tokens, pa.string()),
            "traj": pa.array(
                [np.asarray(predictions[t], np.float64).reshape(-1).tolist() for t in tokens],
                pa.list_(pa.float64()),
            ),
        }
    )
    pq.write_table(table, path)
    return Path(path)


def scored_rows(es: EvalSet, protocol: str) -> np.ndarray:
    """(n,) int64 positions of the samples of ``es`` that ``protocol`` scores: those with a
    complete future (``vad``, ``sparsedrive``) or all (``uniad``)."""
    if protocol not in PROTOCOLS:
        raise InputError(f"protocol must be one of {', '.join(PROTOCOLS)}, got {protocol!r}")
    return np.arange(len(es.tokens)) if protocol == "uniad" else np.flatnonzero(es.mask.all(axis=1))


def _align(
    es: EvalSet,
    predictions: dict[str, np.ndarray],
    protocol: str,
    allow_missing: bool = False,
    where: str = "the evaluated split",
    source: str = "predictions",
) -> tuple[np.ndarray, np.ndarray, int]:
    """The positions in ``es`` to score, their (n, 6, 2) predictions, and how many predictions of
    ``es`` samples the protocol does not score (ignored).

    Raises:
        PredictionError: a token outside ``es``; a scored sample without a prediction (unless
            ``allow_missing``, then only when none has one).
    """
    known = set(es.tokens.tolist())
    unknown = sorted(t for t in predictions if t not in known)
    if unknown:
        raise PredictionError(
            f"{source}: {len(unknown)} prediction(s) for samples not in {where}: "
            f"{_listing(unknown)}"
        )
    rows = scored_rows(es, protocol)
    covered = np.array([es.tokens[r] in predictions for r in rows], dtype=bool)
    what = f"the {len(rows)} samples of {where} that protocol {protocol} scores"
    if not allow_missing and not covered.all():
        missing = es.tokens[rows[~covered]].tolist()
        raise PredictionError(
            f"{source}: no prediction for {len(missing)} of {what}: {_listing(missing)} "
            "(--allow-missing / allow_missing=True scores the covered ones only)"
        )
    if len(rows) and not covered.any():
        raise PredictionError(
            f"{source}: no prediction for any of {what}, e.g. {_listing(es.tokens[rows].tolist())}"
        )
    keep = rows[covered]
    pred = (
        np.stack([predictions[t] for t in es.tokens[keep]])
        if len(keep)
        else np.zeros((0, STEPS, 2))
    )
    return keep, pred, len(predictions) - len(keep)


# --------------------------------------------------------------------------------- raster helpers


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


def _corners(x: float, y: float, yaw: float, length: float, width: float) -> np.ndarray:
    """(4, 2) corners of one box (`riskprep.geometry.box_corners_xy`)."""
    return box_corners_xy(
        np.array([[x, y]]), np.array([length]), np.array([width]), np.array([yaw])
    )[0]


def _fill_boxes(raster: np.ndarray, step: np.ndarray, corners: np.ndarray, flip_y: bool) -> None:
    """Rasterize boxes into ``raster`` (6, 200, 200): box j's (4, 2) ``corners[j]`` at step
    ``step[j]``, one `cv2.fillPoly` per box (one call for several boxes would leave their overlaps
    empty under the even-odd rule)."""
    import cv2

    col = np.round((corners[..., 0] - FIRST_BIN + RES / 2) / RES)
    row = np.round(((-corners[..., 1] if flip_y else corners[..., 1]) - FIRST_BIN + RES / 2) / RES)
    cells = np.stack([col, row], -1).astype(np.int32)
    for t, polygon in zip(step.tolist(), cells, strict=True):
        cv2.fillPoly(raster[t], [polygon], 1)


def _raster_hits(raster: np.ndarray, xy: np.ndarray, vad: bool) -> np.ndarray:
    """(6,) whether the footprint at each waypoint touches an occupied cell of ``raster``
    (6, 200, 200)."""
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
    corners = box_corners_xy(at[:, :2], b[k, 0, 3], b[k, 0, 4], at[:, 2])
    _fill_boxes(raster, t, corners, flip_y=True)
    return raster


def _uniad_obstacles(es: EvalSet, i: int) -> np.ndarray:
    raster = np.zeros((STEPS, GRID, GRID), dtype=np.uint8)
    b, m = es.boxes[i], es.box_mask[i]
    vehicles = np.isin(es.names[i], list(UNIAD_CLASSES))
    k, t = np.nonzero(vehicles[:, None] & m[:, 1:] & es.mask[i][None, :])
    at = b[k, t + 1]
    _fill_boxes(raster, t, box_corners_xy(at[:, :2], at[:, 3], at[:, 4], at[:, 2]), flip_y=False)
    # UniAD fills missing future frames with 255: the GT always "collides"
    raster[~es.mask[i]] = 1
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
            p, g = (
                _raster_hits(raster, pred[i], protocol == "vad"),
                _raster_hits(raster, es.gt[i], protocol == "vad"),
            )
        col[i] = p & ~g
    return l2, col


def _summary(values: dict[str, float]) -> dict[str, float]:
    return {**values, "avg": float(np.mean(list(values.values())))}


def _prefix_means(x: np.ndarray) -> np.ndarray:
    """(n, 6) per-step values -> (n, 3) their means over the steps up to 1 / 2 / 3 s."""
    return np.stack([x[:, :k].mean(axis=1) for k in HORIZONS.values()], axis=1)


def sample_scores(
    es: EvalSet, pred: np.ndarray, protocol: str
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Per-sample metrics of ``pred`` (N, 6, 2) under ``protocol``, whose means over the samples are
    `score` (paired comparisons and bootstraps over samples start from these).

    Returns:
        ``keep`` (n,) int64 the positions of the samples the protocol counts, and (n, 3) float64
        ``l2`` (m) and ``collision`` (share of colliding steps in [0, 1], not %) at 1 / 2 / 3 s:
        means over the steps up to each horizon (``vad``, ``sparsedrive``) or the values at it
        (``uniad``).
    """
    keep = scored_rows(es, protocol)
    if protocol == "uniad":
        l2, col = _per_step(es, pred, protocol)
        l2 = np.where(es.mask, l2, 0.0)
        steps = [k - 1 for k in HORIZONS.values()]
        return keep, l2[:, steps], col[:, steps].astype(np.float64)
    l2, col = _per_step(es.subset(keep), pred[keep], protocol)
    return keep, _prefix_means(l2), _prefix_means(col.astype(np.float64))


def score(es: EvalSet, pred: np.ndarray, protocol: str) -> dict[str, Any]:
    """Metrics of ``pred`` (N, 6, 2) under ``protocol``; CR in percent. See the module docstring."""
    keep, l2, col = sample_scores(es, pred, protocol)
    n = len(keep)
    L2 = {h: float(l2[:, i].mean()) if n else float("nan") for i, h in enumerate(HORIZONS)}
    CR = {h: float(100.0 * col[:, i].mean()) if n else float("nan") for i, h in enumerate(HORIZONS)}
    denominator = (
        "all samples (GT-masked), values at steps 2/4/6"
        if protocol == "uniad"
        else "samples with a complete 6-keyframe future, means over steps up to each horizon"
    )
    return {
        "protocol": protocol,
        "n_samples": n,
        "denominator": denominator,
        "L2": _summary(L2),
        "CR": _summary(CR),
    }


Protocol = Literal["vad", "sparsedrive", "uniad"]
"""A planning-metric protocol (the keys of `PROTOCOLS`)."""

PROTOCOLS: dict[str, str] = {
    "vad": "VAD / ST-P3 (raster, current boxes propagated, 32-cell footprint)",
    "sparsedrive": "SparseDrive / DiffusionDrive (polygons, every future box with lidar points)",
    "uniad": "UniAD (vehicle raster per future frame, value at the horizon over all samples)",
}


def evaluate_predictions(
    cache_path: str,
    predictions: dict[str, np.ndarray] | str | Path,
    protocol: str,
    split: str | None = "val",
    allow_missing: bool = False,
) -> dict[str, Any]:
    """Score a predictions dict or parquet file against a cache's ``split`` (None: all) under
    ``protocol``.

    Returns `score`'s dict plus ``n_protocol`` (samples the protocol scores in the split; equal to
    ``n_samples`` unless ``allow_missing``) and ``n_ignored`` (predictions for samples of the split
    that the protocol does not score). See the module docstring for the rules; a violation raises
    `PredictionError`.
    """
    if protocol not in PROTOCOLS:
        raise InputError(f"protocol must be one of {', '.join(PROTOCOLS)}, got {protocol!r}")
    source = "predictions" if isinstance(predictions, dict) else str(predictions)
    predictions = (
        _dict_predictions(predictions)
        if isinstance(predictions, dict)
        else read_predictions(predictions)
    )
    es = load_eval_set(RiskCache(cache_path), split)
    where = "the cache" if split is None else f"split {split!r}"
    keep, pred, ignored = _align(es, predictions, protocol, allow_missing, where, source)
    result = score(es.subset(keep), pred, protocol)
    return {**result, "n_protocol": len(scored_rows(es, protocol)), "n_ignored": ignored}


def format_result(r: dict[str, Any]) -> str:
    """A Table-I style text block."""
    h = ["1s", "2s", "3s", "avg"]
    n, total = r["n_samples"], r.get("n_protocol", r["n_samples"])
    notes = (
        [f"{total - n} without a prediction not scored (--allow-missing)"] if n < total else []
    ) + (
        [f"{r['n_ignored']} predictions for samples the protocol does not score ignored"]
        if r.get("n_ignored")
        else []
    )
    return (
        f"protocol {r['protocol']}: {PROTOCOLS[r['protocol']]}\n"
        f"n = {n} of {total} ({r['denominator']})" + "".join(f"; {x}" for x in notes) + "\n"
        "L2 (m)  " + "  ".join(f"{k} {r['L2'][k]:.3f}" for k in h) + "\n"
        "CR (%)  " + "  ".join(f"{k} {r['CR'][k]:.3f}" for k in h)
    )
