"""Per-step values to per-sample and per-split metrics: L2 and CR (and the curb rate) at 1 / 2 / 3 s
and their mean under a protocol's aggregation and samples (`score`, `sample_scores`,
`step_scores`)."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from riskprep.metrics.collisions import per_step
from riskprep.metrics.curb import curb_flags
from riskprep.metrics.evalset import EvalSet, scored_rows
from riskprep.metrics.protocols import HORIZONS, ProtocolChoice, protocol_choice


def with_avg(values: dict[str, float]) -> dict[str, float]:
    return {**values, "avg": float(np.mean(list(values.values())))}


def _prefix_means(x: np.ndarray) -> np.ndarray:
    """(n, 6) per-step values -> (n, 3) their means over the steps up to 1 / 2 / 3 s."""
    return np.stack([x[:, :k].mean(axis=1) for k in HORIZONS.values()], axis=1)


def aggregate(x: np.ndarray, c: ProtocolChoice) -> np.ndarray:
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
    l2, col = per_step(sub, pred[keep], protocol)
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
    l2, col = per_step(es.subset(keep), pred[keep], protocol)
    return keep, aggregate(l2, c), aggregate(col.astype(np.float64), c)


def horizon_values(x: np.ndarray, protocol: str) -> np.ndarray:
    """(n, 6) per-step values (`step_scores`) -> (n, 3) per-sample 1 / 2 / 3 s values, aggregated
    as ``protocol`` aggregates them (the `sample_scores` of those steps)."""
    return aggregate(np.asarray(x, dtype=np.float64), protocol_choice(protocol))


def _rates(x: np.ndarray, c: ProtocolChoice) -> dict[str, float]:
    """1s / 2s / 3s / avg percent of (n, 6) step flags under ``c``'s aggregation."""
    agg = aggregate(x.astype(np.float64), c)
    n = len(agg)
    return with_avg(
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
        "L2": with_avg(L2),
        "CR": with_avg(CR),
    }
    if es.offroad is not None:
        sub = es.subset(keep)
        for key, path in (("curb", pred[keep]), ("curb_gt", sub.gt)):
            flags = curb_flags(path, sub.offroad, es.grid)
            out[key] = _rates(flags & sub.mask if c.samples == "all_gt_masked" else flags, c)
    return out
