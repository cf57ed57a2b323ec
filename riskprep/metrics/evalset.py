"""What a protocol scores against: the `EvalSet` of a cache split (GT paths, masks, object boxes,
optionally the map's off-road cells), the samples each protocol counts, and predictions aligned
with them (every coverage rule checked)."""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from riskprep.errors import InputError, PredictionError
from riskprep.metrics.protocols import samples_rule
from riskprep.predictions import (
    STEPS,
    first_items,
)
from riskprep.sources.base import CATEGORIES
from riskprep.store.reader import RiskCache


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
    complete future (``complete_future``: ``vad``, ``sparsedrive``, ``pdms``) or all
    (``all_gt_masked``: ``uniad``)."""
    if samples_rule(protocol) == "all_gt_masked":
        return np.arange(len(es.tokens))
    return np.flatnonzero(es.mask.all(axis=1))


def align_predictions(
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
