"""Open-loop planning metrics from a risk cache: the VAD / ST-P3, SparseDrive and UniAD protocols,
their named combinations and the curb rate.

Predictions of any planner are scored against the cache's GT (``ego_fut`` in float64, the object
boxes ``fut_boxes``). All trajectories are in the planning frame (current LIDAR_TOP: x right, y
forward, metres), 6 waypoints at the future keyframes. A predictions file is a parquet table with
columns ``sample_token`` (string) and ``traj`` (list of 12 float64: x1, y1, ..., x6, y6; integer
values, large or fixed-size lists are accepted; other columns are ignored): each token at most once,
no nulls, NaN, inf or coordinate beyond +-1e5 m (read and checked by `riskprep.predictions`). It
must cover exactly the samples the protocol scores in the evaluated split (`scored_rows`: those with
a complete future for ``vad`` and ``sparsedrive``, all for ``uniad``). Predictions for the split's
other samples are ignored (``n_ignored``); a token outside the split is an error, and so is a scored
sample without a prediction, unless ``allow_missing`` (``--allow-missing``) scores the covered ones
only, reported as ``n_samples`` of ``n_protocol``. Each violation is a `PredictionError` naming the
column, why the file is not parquet, or the first offending tokens and their count.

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

Each protocol is a `ProtocolChoice`: one named choice per axis (aggregation, obstacles, collision,
GT-collision mask, samples); `PROTOCOL_CHOICES` registers the three above as aliases of their
exact combinations, and further combinations under descriptive names (`ProtocolChoice.name`).

The curb rate (BEV-Planner's idea), next to CR: the share of future steps at which the ego
rectangle (4.084 x 1.85 m, 0.5 m ahead along the `sparsedrive_headings` heading) leaves the road:
a point of a lattice over it (edge to edge, at most half a cell apart) lies in a cell of the
cache's current-frame map raster (planning frame) outside ``drivable_area`` (`offroad_cells`).
Points outside the raster are unknown and never count. It is aggregated like CR under each
protocol (no GT mask; ``curb_gt``, the GT's own rate, is the reference).

Differences from the original code bases, all immaterial on nuScenes: keyframe-aligned future
boxes (VAD walks annotation ``next`` links, which skip a keyframe where an instance has a gap);
objects are those within ``actors.box_radius`` of the lidar origin (a trajectory reaching beyond
that could miss obstacles); float64 throughout (VAD runs the GT through float32).
"""

from __future__ import annotations

import dataclasses
import math
import typing
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal

import numpy as np
import pyarrow as pa

from riskprep.choices import check_choices
from riskprep.errors import InputError, PredictionError
from riskprep.geometry import box_corners_xy
from riskprep.predictions import (
    STEPS,
    check_predictions,
    first_items,
    read_predictions,
)
from riskprep.sources.base import CATEGORIES
from riskprep.store.reader import RiskCache
from riskprep.trajectory import central_headings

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


Aggregation = Literal["mean_up_to_t", "value_at_t"]
"""How the per-step values of a sample become its 1 / 2 / 3 s values: the mean over the steps up to
each horizon (VAD, SparseDrive), or the value at the horizon's step 2 / 4 / 6 (UniAD)."""

Obstacles = Literal[
    "current_boxes_propagated_vad", "future_boxes_with_points", "future_vehicle_boxes"
]
"""Which boxes are obstacles at a future step: the current keyframe's boxes of VAD's classes with
lidar points > 0 and centre inside x in (-15, 15), y in (-30, 30), moved along their GT future
with the current size (VAD); every box annotated at that keyframe with lidar points > 0
(SparseDrive); the vehicle boxes (`UNIAD_CLASSES`) annotated at that keyframe, no lidar-point
filter (UniAD)."""

Collision = Literal["raster_vad", "polygon", "raster_uniad"]
"""How the ego meets an obstacle: the 32-cell footprint on VAD's 200 x 200 raster (``cv2.fillPoly``
boxes, row = round((50 - y) / 0.5)); exact polygon intersection of the 4.084 x 1.85 m rectangle
at the SparseDrive heading (shapely); the 32-cell footprint on UniAD's raster
(row = round((y + 50) / 0.5), missing future frames filled occupied)."""

Samples = Literal["complete_future", "all_gt_masked"]
"""Which samples count: those with a complete 6-keyframe future (VAD, SparseDrive), or all, with
the GT mask: a missing future step has L2 0 and never collides nor leaves the road (UniAD)."""


@dataclass(frozen=True)
class ProtocolChoice:
    """A planning-metric protocol as the combination of its named choices (one per axis).

    Attributes:
        aggregation: `Aggregation`.
        obstacles: `Obstacles`.
        collision: `Collision`.
        gt_collision_mask: a step counts only if the GT does not collide (``obj_box_col``, every
            published protocol); False counts every step where the prediction collides.
        samples: `Samples`.
    """

    aggregation: Aggregation
    obstacles: Obstacles
    collision: Collision
    gt_collision_mask: bool
    samples: Samples

    def __post_init__(self) -> None:
        check_choices(self)
        if not isinstance(self.gt_collision_mask, bool):
            raise InputError(
                f"ProtocolChoice.gt_collision_mask must be a bool, got {self.gt_collision_mask!r}"
            )

    @property
    def name(self) -> str:
        """The descriptive name: ``<collision>_<obstacles>_<aggregation>_<mask>_<samples>`` from
        `NAME_PARTS` (e.g. ``vadraster_current_mean_masked_complete`` for VAD's choices)."""
        return "_".join(
            NAME_PARTS[v]
            for v in (
                self.collision,
                self.obstacles,
                self.aggregation,
                "masked" if self.gt_collision_mask else "unmasked",
                self.samples,
            )
        )

    def describe(self) -> str:
        """One line naming every choice."""
        return (
            f"{self.collision} collision, {self.obstacles} obstacles, {self.aggregation}, "
            f"{'GT-collision mask' if self.gt_collision_mask else 'no GT-collision mask'}, "
            f"{self.samples} samples"
        )


NAME_PARTS = {
    "raster_vad": "vadraster",
    "polygon": "polygon",
    "raster_uniad": "uniadraster",
    "current_boxes_propagated_vad": "current",
    "future_boxes_with_points": "lidar",
    "future_vehicle_boxes": "vehicles",
    "mean_up_to_t": "mean",
    "value_at_t": "at",
    "masked": "masked",
    "unmasked": "unmasked",
    "complete_future": "complete",
    "all_gt_masked": "all",
}
"""The word of each choice in a descriptive protocol name (`ProtocolChoice.name`)."""

_VAD = ProtocolChoice(
    "mean_up_to_t", "current_boxes_propagated_vad", "raster_vad", True, "complete_future"
)
_SPARSEDRIVE = ProtocolChoice(
    "mean_up_to_t", "future_boxes_with_points", "polygon", True, "complete_future"
)
_UNIAD = ProtocolChoice("value_at_t", "future_vehicle_boxes", "raster_uniad", True, "all_gt_masked")
_EXTRAS = (
    # aggregation: VAD at the horizon; UniAD averaged up to it
    dataclasses.replace(_VAD, aggregation="value_at_t"),
    dataclasses.replace(_UNIAD, aggregation="mean_up_to_t"),
    # obstacles: VAD's raster on SparseDrive's boxes (= collision: SparseDrive on VAD's raster)
    dataclasses.replace(_VAD, obstacles="future_boxes_with_points"),
    # collision: VAD's obstacles as polygons
    dataclasses.replace(_VAD, collision="polygon"),
    # GT-collision mask off
    dataclasses.replace(_VAD, gt_collision_mask=False),
    dataclasses.replace(_SPARSEDRIVE, gt_collision_mask=False),
    # samples: UniAD on the complete futures only; SparseDrive on every sample, GT-masked
    dataclasses.replace(_UNIAD, samples="complete_future"),
    dataclasses.replace(_SPARSEDRIVE, samples="all_gt_masked"),
)

ALIASES = ("vad", "sparsedrive", "uniad")
"""The published protocols, names of their exact combinations in `PROTOCOL_CHOICES`."""

PROTOCOL_CHOICES: dict[str, ProtocolChoice] = {
    "vad": _VAD,
    "sparsedrive": _SPARSEDRIVE,
    "uniad": _UNIAD,
    **{c.name: c for c in _EXTRAS},
}
"""Every registered protocol: the published aliases, then combinations under their descriptive
names (at least one per axis that differs from an alias in that choice only)."""

Protocol = Literal[
    "vad",
    "sparsedrive",
    "uniad",
    "vadraster_current_at_masked_complete",
    "uniadraster_vehicles_mean_masked_all",
    "vadraster_lidar_mean_masked_complete",
    "polygon_current_mean_masked_complete",
    "vadraster_current_mean_unmasked_complete",
    "polygon_lidar_mean_unmasked_complete",
    "uniadraster_vehicles_at_masked_complete",
    "polygon_lidar_mean_masked_all",
]
"""A planning-metric protocol (the keys of `PROTOCOLS` and `PROTOCOL_CHOICES`)."""

PROTOCOLS: dict[str, str] = {
    "vad": "VAD / ST-P3 (raster, current boxes propagated, 32-cell footprint)",
    "sparsedrive": "SparseDrive / DiffusionDrive (polygons, every future box with lidar points)",
    "uniad": "UniAD (vehicle raster per future frame, value at the horizon over all samples)",
    **{name: c.describe() for name, c in PROTOCOL_CHOICES.items() if name not in ALIASES},
}
"""Protocol name -> one line."""

if tuple(PROTOCOL_CHOICES) != typing.get_args(Protocol):  # the Literal spells the registry out
    raise AssertionError(f"Protocol {typing.get_args(Protocol)} != {tuple(PROTOCOL_CHOICES)}")


def protocol_choice(protocol: str) -> ProtocolChoice:
    """The choices of a registered protocol, or `InputError` listing the names."""
    if protocol not in PROTOCOL_CHOICES:
        raise InputError(f"protocol must be one of {', '.join(PROTOCOLS)}, got {protocol!r}")
    return PROTOCOL_CHOICES[protocol]


@dataclass(frozen=True)
class EvalSet:
    """GT of the samples to score, from a cache.

    Attributes:
        tokens: (N,) sample tokens.
        gt: (N, 6, 2) float64 GT lidar-origin path; mask: (N, 6) where the future keyframe exists.
        boxes: (N, B, 7, 6) object boxes at t = 0..6 (x, y, yaw, length, width, lidar points).
        box_mask: (N, B, 7); names: (N, B) object category names ('' for empty slots).
        offroad: (N, H, W) bool cells of the current frame's map raster where the ego may not be
            (`offroad_cells`), or None: no curb metric (`load_eval_set` ``maps=False``).
        grid: ``(x_min, y_max, res)`` of ``offroad`` (the raster convention of
            `riskprep.raster.grid`), None without it.
        scenes: (N,) scene names, or None.
    """

    tokens: np.ndarray
    gt: np.ndarray
    mask: np.ndarray
    boxes: np.ndarray
    box_mask: np.ndarray
    names: np.ndarray
    offroad: np.ndarray | None = None
    grid: tuple[float, float, float] | None = None
    scenes: np.ndarray | None = None

    def subset(self, rows: np.ndarray) -> EvalSet:
        """The samples at positions ``rows``."""
        per_sample = ("tokens", "gt", "mask", "boxes", "box_mask", "names", "offroad", "scenes")
        return dataclasses.replace(
            self,
            **{f: getattr(self, f)[rows] for f in per_sample if getattr(self, f) is not None},
        )


def offroad_cells(
    layers: np.ndarray, names: Sequence[str], road_edge: bool | None = None
) -> np.ndarray | None:
    """(N, H, W) bool: where the ego footprint may not be, from (N, M, H, W) binary map layers
    named ``names`` (a spec's ``channels.map``): outside ``drivable_area``, and on a ``road_edge``
    cell if ``road_edge`` (default: only where the spec has no ``drivable_area``); None if it has
    neither layer.

    Why the road edge does not count by default: it is the drivable area's boundary, so a
    footprint that crosses it leaves the drivable area anyway, while its rasterized line is
    ``2 * map.line_half_width`` thick with half of it on the road: on the real v1.0-mini train
    scenes (mini spec, 1 m cells) the GT itself "leaves the road" at 6-9 % of its steps with the
    edge cells and at 0-1.1 % without them."""
    names = list(names)
    has_drivable, has_edge = "drivable_area" in names, "road_edge" in names
    if road_edge is None:
        road_edge = not has_drivable
    out = layers[:, names.index("drivable_area")] == 0 if has_drivable else None
    if road_edge and has_edge:
        edge = layers[:, names.index("road_edge")] > 0
        out = edge if out is None else out | edge
    return out


MAP_CHUNK = 512
"""Samples whose map layers `load_eval_set` reads at a time (bounds the memory of a val split)."""


def load_eval_set(cache: RiskCache, split: str | None = "val", maps: bool = False) -> EvalSet:
    """Every sample of ``split`` (all splits if None) with its GT; with ``maps``, also the
    off-road cells of its current-frame map layers (`offroad_cells`), for the curb metric."""
    fields = ("ego_fut", "ego_fut_mask", "fut_boxes", "fut_boxes_mask", "fut_boxes_class")
    rows = cache.select(split=split)
    if len(rows) == 0:
        raise InputError(f"{cache.url}: no samples in split {split!r}")
    data = cache.read_rows(rows, fields)
    cat = data["fut_boxes_class"]
    names = np.asarray(CATEGORIES + ("",), dtype=object)[cat]  # code -1 (empty slot) -> ""
    offroad, grid = None, None
    layers = list(cache.spec.channels.map)
    if maps and {"drivable_area", "road_edge"} & set(layers) and "map_layers" in cache.arrays:
        chunks = [
            offroad_cells(cache.read_rows(part, ("map_layers",))["map_layers"], layers)
            for part in np.array_split(rows, -(-len(rows) // MAP_CHUNK))
        ]
        offroad = np.concatenate(chunks)
        g = cache.spec.grid
        grid = (float(g.x_min), float(g.y_max), float(g.resolution))
    return EvalSet(
        tokens=cache.columns["token"][rows],
        gt=data["ego_fut"][..., :2].astype(np.float64),
        mask=data["ego_fut_mask"].astype(bool),
        boxes=data["fut_boxes"].astype(np.float64),
        box_mask=data["fut_boxes_mask"].astype(bool),
        names=names,
        offroad=offroad,
        grid=grid,
        scenes=cache.columns["scene"][rows],
    )


def scored_rows(es: EvalSet, protocol: str) -> np.ndarray:
    """(n,) int64 positions of the samples of ``es`` that ``protocol`` scores: those with a
    complete future (``complete_future``: ``vad``, ``sparsedrive``) or all (``all_gt_masked``:
    ``uniad``)."""
    if protocol_choice(protocol).samples == "all_gt_masked":
        return np.arange(len(es.tokens))
    return np.flatnonzero(es.mask.all(axis=1))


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
            f"{first_items(unknown)}"
        )
    rows = scored_rows(es, protocol)
    covered = np.array([es.tokens[r] in predictions for r in rows], dtype=bool)
    what = f"the {len(rows)} samples of {where} that protocol {protocol} scores"
    if not allow_missing and not covered.all():
        missing = es.tokens[rows[~covered]].tolist()
        raise PredictionError(
            f"{source}: no prediction for {len(missing)} of {what}: {first_items(missing)} "
            "(--allow-missing / allow_missing=True scores the covered ones only)"
        )
    if len(rows) and not covered.any():
        raise PredictionError(
            f"{source}: no prediction for any of {what}, "
            f"e.g. {first_items(es.tokens[rows].tolist())}"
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


def _obstacles(es: EvalSet, i: int, kind: str) -> tuple[np.ndarray, np.ndarray]:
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


def sparsedrive_headings(xy: np.ndarray) -> np.ndarray:
    """SparseDrive's heading estimate of a (6, 2) trajectory (see the module docstring)."""
    if np.linalg.norm(xy[-1] - xy[0]) < 0.5:
        return np.full(len(xy), math.pi / 2)
    return central_headings(xy)


def _polygon_hits(step: np.ndarray, corners: np.ndarray, xy: np.ndarray) -> np.ndarray:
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
        ego = shapely.Polygon(_corners(*centre, yaw[t], EGO_LENGTH, EGO_WIDTH))
        hits[t] = bool(shapely.intersects(ego, shapely.polygons(corners[sel])).any())
    return hits


def _collisions(es: EvalSet, i: int, c: ProtocolChoice, paths: list[np.ndarray]) -> list:
    """(6,) collision flags of each (6, 2) path of ``paths`` with sample ``i``'s obstacles under
    ``c`` (before any mask)."""
    step, corners = _obstacles(es, i, c.obstacles)
    if c.collision == "polygon":
        return [_polygon_hits(step, corners, xy) for xy in paths]
    vad = c.collision == "raster_vad"
    raster = np.zeros((STEPS, GRID, GRID), dtype=np.uint8)
    _fill_boxes(raster, step, corners, flip_y=vad)
    if not vad:
        raster[~es.mask[i]] = 1  # UniAD fills missing future frames with 255: the GT "collides"
    return [_raster_hits(raster, xy, vad) for xy in paths]


def _per_step(es: EvalSet, pred: np.ndarray, protocol: str) -> tuple[np.ndarray, np.ndarray]:
    """(N, 6) L2 and (N, 6) counted collisions of every sample of ``es``: the prediction hits (and
    the GT does not, with ``gt_collision_mask``); under ``all_gt_masked`` L2 0 and no collision at
    a missing future step."""
    c = protocol_choice(protocol)
    l2 = np.linalg.norm(pred - es.gt, axis=-1)
    col = np.zeros(l2.shape, dtype=bool)
    for i in range(len(es.tokens)):
        p, g = _collisions(es, i, c, [pred[i], es.gt[i]])
        col[i] = p & ~g if c.gt_collision_mask else p
    if c.samples == "all_gt_masked":
        l2, col = np.where(es.mask, l2, 0.0), col & es.mask
    return l2, col


# ------------------------------------------------------------------------------------------ curb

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


# -------------------------------------------------------------------------------------- scoring


def _summary(values: dict[str, float]) -> dict[str, float]:
    return {**values, "avg": float(np.mean(list(values.values())))}


def _prefix_means(x: np.ndarray) -> np.ndarray:
    """(n, 6) per-step values -> (n, 3) their means over the steps up to 1 / 2 / 3 s."""
    return np.stack([x[:, :k].mean(axis=1) for k in HORIZONS.values()], axis=1)


def _aggregate(x: np.ndarray, c: ProtocolChoice) -> np.ndarray:
    """(n, 6) per-step values -> (n, 3) per-sample 1 / 2 / 3 s values under ``c.aggregation``."""
    if c.aggregation == "value_at_t":
        return x[:, [k - 1 for k in HORIZONS.values()]]
    return _prefix_means(x)


@dataclass(frozen=True)
class StepScores:
    """Per-step results of the samples a protocol counts (`step_scores`).

    Attributes:
        keep: (n,) int64 positions in the `EvalSet`.
        l2: (n, 6) float64 L2 (m) per step (0 at a masked step under ``all_gt_masked``).
        col: (n, 6) bool counted collisions per step.
        curb: (n, 6) bool curb flags of the prediction (`curb_flags`), None without map layers.
        curb_gt: (n, 6) bool curb flags of the GT, None without map layers.
    """

    keep: np.ndarray
    l2: np.ndarray
    col: np.ndarray
    curb: np.ndarray | None
    curb_gt: np.ndarray | None


def step_scores(es: EvalSet, pred: np.ndarray, protocol: str) -> StepScores:
    """Per-step L2, collisions and curb flags of ``pred`` (N, 6, 2) for the samples ``protocol``
    counts; under ``all_gt_masked`` a missing future step never leaves the road either."""
    c = protocol_choice(protocol)
    keep = scored_rows(es, protocol)
    sub = es.subset(keep)
    l2, col = _per_step(sub, pred[keep], protocol)
    curb = curb_gt = None
    if es.offroad is not None:
        curb, curb_gt = (curb_flags(p, sub.offroad, es.grid) for p in (pred[keep], sub.gt))
        if c.samples == "all_gt_masked":
            curb, curb_gt = curb & sub.mask, curb_gt & sub.mask
    return StepScores(keep, l2, col, curb, curb_gt)


def sample_scores(
    es: EvalSet, pred: np.ndarray, protocol: str
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Per-sample metrics of ``pred`` (N, 6, 2) under ``protocol``, whose means over the samples are
    `score` (paired comparisons and bootstraps over samples start from these).

    Returns:
        ``keep`` (n,) int64 the positions of the samples the protocol counts, and (n, 3) float64
        ``l2`` (m) and ``collision`` (share of colliding steps in [0, 1], not %) at 1 / 2 / 3 s:
        means over the steps up to each horizon (``mean_up_to_t``: ``vad``, ``sparsedrive``) or
        the values at it (``value_at_t``: ``uniad``).
    """
    c = protocol_choice(protocol)
    keep = scored_rows(es, protocol)
    l2, col = _per_step(es.subset(keep), pred[keep], protocol)
    return keep, _aggregate(l2, c), _aggregate(col.astype(np.float64), c)


def horizon_values(x: np.ndarray, protocol: str) -> np.ndarray:
    """(n, 6) per-step values (`step_scores`) -> (n, 3) per-sample 1 / 2 / 3 s values, aggregated
    as ``protocol`` aggregates them (the `sample_scores` of those steps)."""
    return _aggregate(np.asarray(x, dtype=np.float64), protocol_choice(protocol))


def _rates(x: np.ndarray, c: ProtocolChoice) -> dict[str, float]:
    """1s / 2s / 3s / avg percent of (n, 6) step flags under ``c``'s aggregation."""
    agg = _aggregate(x.astype(np.float64), c)
    n = len(agg)
    return _summary(
        {h: float(100.0 * agg[:, i].mean()) if n else float("nan") for i, h in enumerate(HORIZONS)}
    )


def _denominator(c: ProtocolChoice) -> str:
    samples = (
        "all samples (GT-masked)"
        if c.samples == "all_gt_masked"
        else "samples with a complete 6-keyframe future"
    )
    agg = (
        "values at steps 2/4/6"
        if c.aggregation == "value_at_t"
        else "means over steps up to each horizon"
    )
    return f"{samples}, {agg}"


def score(es: EvalSet, pred: np.ndarray, protocol: str) -> dict[str, Any]:
    """Metrics of ``pred`` (N, 6, 2) under ``protocol``; CR in percent. See the module docstring.

    With the map layers in ``es`` (`load_eval_set` ``maps=True``) also ``curb`` and ``curb_gt``:
    the curb rate (`curb_flags`, %) of the prediction and of the GT, aggregated as CR."""
    c = protocol_choice(protocol)
    keep, l2, col = sample_scores(es, pred, protocol)
    n = len(keep)
    L2 = {h: float(l2[:, i].mean()) if n else float("nan") for i, h in enumerate(HORIZONS)}
    CR = {h: float(100.0 * col[:, i].mean()) if n else float("nan") for i, h in enumerate(HORIZONS)}
    out = {
        "protocol": protocol,
        "n_samples": n,
        "denominator": _denominator(c),
        "L2": _summary(L2),
        "CR": _summary(CR),
    }
    if es.offroad is not None:
        sub = es.subset(keep)
        for key, path in (("curb", pred[keep]), ("curb_gt", sub.gt)):
            flags = curb_flags(path, sub.offroad, es.grid)
            out[key] = _rates(flags & sub.mask if c.samples == "all_gt_masked" else flags, c)
    return out


def _load_predictions(predictions: dict[str, Any] | str | Path) -> dict[str, np.ndarray]:
    if isinstance(predictions, dict):
        return check_predictions(predictions)
    return read_predictions(predictions)


def planner_names(sources: Sequence[dict[str, Any] | str | Path]) -> list[str]:
    """The planner name of each predictions source: the file stem, the path where two stems are
    equal, ``predictions`` for a dict (``predictions_<k>`` for the k-th of several)."""
    stems = [None if isinstance(s, dict) else Path(s).stem for s in sources]
    dicts = sum(s is None for s in stems)
    names = []
    for k, (src, stem) in enumerate(zip(sources, stems, strict=True)):
        if stem is None:
            names.append("predictions" if dicts == 1 else f"predictions_{k}")
        else:
            names.append(stem if stems.count(stem) == 1 else str(src))
    return names


PER_SAMPLE_COLUMNS = (
    ("token", "scene", "protocol", "planner")
    + tuple(f"l2_{h}" for h in HORIZONS)
    + tuple(f"col_{t}" for t in range(1, STEPS + 1))
    + tuple(f"curb_{t}" for t in range(1, STEPS + 1))
)
"""Columns of the per-sample table of `evaluate_many` (``eval-plan --per-sample``): per-horizon L2
under the protocol's aggregation, counted collision and curb flags per step (curb null without
map layers)."""


def _per_sample_table(
    es: EvalSet, pred: np.ndarray, protocol: str, planner: str
) -> dict[str, list[Any]]:
    c = protocol_choice(protocol)
    s = step_scores(es, pred, protocol)
    n = len(s.keep)
    l2 = _aggregate(s.l2, c)
    scenes = es.scenes[s.keep] if es.scenes is not None else np.full(n, None, dtype=object)
    cols: dict[str, list[Any]] = {
        "token": es.tokens[s.keep].tolist(),
        "scene": list(scenes),
        "protocol": [protocol] * n,
        "planner": [planner] * n,
    }
    for i, h in enumerate(HORIZONS):
        cols[f"l2_{h}"] = l2[:, i].tolist()
    for t in range(STEPS):
        cols[f"col_{t + 1}"] = s.col[:, t].tolist()
        cols[f"curb_{t + 1}"] = [None] * n if s.curb is None else s.curb[:, t].tolist()
    return cols


def per_sample_table(parts: Sequence[dict[str, list[Any]]]) -> pa.Table:
    """One arrow table (`PER_SAMPLE_COLUMNS`) of `evaluate_many`'s per-sample parts."""
    types = {"token": pa.string(), "scene": pa.string(), "protocol": pa.string()}
    types["planner"] = pa.string()
    fields = [
        pa.field(
            name,
            types.get(name, pa.float64() if name.startswith("l2_") else pa.bool_()),
        )
        for name in PER_SAMPLE_COLUMNS
    ]
    schema = pa.schema(fields)
    columns = {name: [v for p in parts for v in p[name]] for name in PER_SAMPLE_COLUMNS}
    return pa.table({f.name: pa.array(columns[f.name], f.type) for f in fields}, schema=schema)


@dataclass(frozen=True)
class Evaluation:
    """What `evaluate_many` returns.

    Attributes:
        results: one dict per (planner, protocol), planners in the given order, protocols inside:
            `score`'s dict plus ``planner``, ``n_protocol`` and ``n_ignored``
            (`evaluate_predictions`).
        per_sample: the per-sample table (`PER_SAMPLE_COLUMNS`), None unless asked for.
        privileged_inputs: the cache manifest's ``privileged_inputs`` (None if it has none).
    """

    results: list[dict[str, Any]]
    per_sample: pa.Table | None
    privileged_inputs: list[dict[str, str]] | None


def evaluate_many(
    cache_path: str,
    sources: Sequence[dict[str, Any] | str | Path],
    protocols: Sequence[str],
    split: str | None = "val",
    allow_missing: bool = False,
    per_sample: bool = False,
    maps: bool = True,
) -> Evaluation:
    """Score several predictions files (or dicts) under several protocols against one cache split,
    the GT loaded once. Every source is read and checked before any is scored; a violation raises
    `PredictionError` naming the file. ``maps``: read the map layers for the curb metric."""
    for protocol in protocols:
        protocol_choice(protocol)
    names = planner_names(sources)
    loaded = [_load_predictions(s) for s in sources]
    cache = RiskCache(cache_path)
    es = load_eval_set(cache, split, maps=maps)
    where = "the cache" if split is None else f"split {split!r}"
    results, parts = [], []
    for src, name, predictions in zip(sources, names, loaded, strict=True):
        source = "predictions" if isinstance(src, dict) else str(src)
        for protocol in protocols:
            keep, pred, ignored = _align(es, predictions, protocol, allow_missing, where, source)
            sub = es.subset(keep)
            result = score(sub, pred, protocol)
            results.append(
                {
                    "planner": name,
                    **result,
                    "n_protocol": len(scored_rows(es, protocol)),
                    "n_ignored": ignored,
                }
            )
            if per_sample:
                parts.append(_per_sample_table(sub, pred, protocol, name))
    return Evaluation(
        results,
        per_sample_table(parts) if per_sample else None,
        cache.manifest.get("privileged_inputs"),
    )


def evaluate_predictions(
    cache_path: str,
    predictions: dict[str, np.ndarray] | str | Path,
    protocol: str,
    split: str | None = "val",
    allow_missing: bool = False,
) -> dict[str, Any]:
    """Score a predictions dict or parquet file against a cache's ``split`` (None: all) under
    ``protocol``.

    Returns `score`'s dict (with ``curb`` and ``curb_gt`` where the cache has the map layers) plus
    ``n_protocol`` (samples the protocol scores in the split; equal to ``n_samples`` unless
    ``allow_missing``) and ``n_ignored`` (predictions for samples of the split that the protocol
    does not score). See the module docstring for the rules; a violation raises `PredictionError`.
    """
    protocol_choice(protocol)
    result = evaluate_many(cache_path, [predictions], [protocol], split, allow_missing).results[0]
    del result["planner"]
    return result


H4 = ("1s", "2s", "3s", "avg")


def format_result(r: dict[str, Any]) -> str:
    """A Table-I style text block (a ``curb`` line at the end where the result has one)."""
    n, total = r["n_samples"], r.get("n_protocol", r["n_samples"])
    notes = (
        [f"{total - n} without a prediction not scored (--allow-missing)"] if n < total else []
    ) + (
        [f"{r['n_ignored']} predictions for samples the protocol does not score ignored"]
        if r.get("n_ignored")
        else []
    )
    text = (
        f"protocol {r['protocol']}: {PROTOCOLS[r['protocol']]}\n"
        f"n = {n} of {total} ({r['denominator']})" + "".join(f"; {x}" for x in notes) + "\n"
        "L2 (m)  " + "  ".join(f"{k} {r['L2'][k]:.3f}" for k in H4) + "\n"
        "CR (%)  " + "  ".join(f"{k} {r['CR'][k]:.3f}" for k in H4)
    )
    if r.get("curb") is not None:
        text += (
            "\ncurb (%)  "
            + "  ".join(f"{k} {r['curb'][k]:.3f}" for k in H4)
            + f"  (GT avg {r['curb_gt']['avg']:.3f})"
        )
    return text


MARKDOWN_HEADER = (
    ["planner", "protocol"]
    + [f"L2 {h}" for h in H4]
    + [f"CR {h}" for h in H4]
    + ["curb avg", "curb GT avg", "n"]
)
"""Columns of `format_markdown` (L2 in m, CR and curb in %)."""


def _cell(value: float | None) -> str:
    return "-" if value is None or not math.isfinite(value) else f"{value:.3f}"


def format_privileged(privileged: list[dict[str, str]] | None) -> str:
    """One line naming the privileged inputs a cache lists in its manifest."""
    if privileged is None:
        return "Privileged inputs: not listed (the cache's manifest predates privileged_inputs)."
    items = "; ".join(f"`{p['array']}` ({p['kind']}: {p['why']})" for p in privileged)
    return f"Privileged inputs (cache manifest): {items or 'none'}."


def format_markdown(ev: Evaluation) -> str:
    """One markdown row per (planner, protocol) (`MARKDOWN_HEADER`), then the privileged-inputs
    line (`format_privileged`)."""
    lines = ["| " + " | ".join(MARKDOWN_HEADER) + " |", "|" + "---|" * len(MARKDOWN_HEADER)]
    for r in ev.results:
        curb, gt = r.get("curb"), r.get("curb_gt")
        cells = (
            [r["planner"], r["protocol"]]
            + [_cell(r["L2"][h]) for h in H4]
            + [_cell(r["CR"][h]) for h in H4]
            + [_cell(curb and curb["avg"]), _cell(gt and gt["avg"]), str(r["n_samples"])]
        )
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n\n" + format_privileged(ev.privileged_inputs)


JSON_KEYS = ("planner", "protocol", "n_samples", "n_protocol", "n_ignored", "L2", "CR")
"""Keys of each row of ``eval-plan --json`` with several planners or protocols, then ``curb`` and
``curb_gt`` (null without map layers)."""


def json_rows(ev: Evaluation) -> list[dict[str, Any]]:
    """The rows of ``eval-plan --json`` with several planners or protocols."""
    return [
        {**{k: r[k] for k in JSON_KEYS}, "curb": r.get("curb"), "curb_gt": r.get("curb_gt")}
        for r in ev.results
    ]
