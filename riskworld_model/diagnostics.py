"""Diagnostics of an evaluation's inference passes: temporal-order AUPRC with its paired bootstrap,
and why PRI did or did not replace the anchor.

Both read `riskworld_model.evaluate.Inference` passes: `temporal_order` a chronological and a
shuffled-history pass, `pri_diagnostics` the main pass.

Incoming cells (temporal order): the GT ``occ`` of the risk grid is max-pooled to the world grid by
``feature_stride`` (`riskworld_model.losses.to_world`); over the samples with a complete future,
a cell is *incoming* if unoccupied at t = 0, and positive if occupied at t = T; it is scored by
the predicted ``occ[:, T]``. AUPRC is sklearn's ``average_precision_score`` over all incoming
cells of all those samples; the bootstrap resamples samples with replacement (the same draw for
both orders, `BOOTSTRAP_DRAWS` draws, 2.5 / 97.5 percentiles) and computes the weighted AP with
`RankedCells` (equal to sklearn's with sample weights, but sorted once).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import numpy as np
from sklearn.metrics import average_precision_score

if TYPE_CHECKING:  # for the annotations only: evaluate imports this module
    from riskworld_model.evaluate import Inference

BOOTSTRAP_DRAWS = 1000


# ----------------------------------------------------------------------------- incoming AUPRC


@dataclass(frozen=True)
class RankedCells:
    """Binary cells sorted once by descending score, for (sample-weighted) average precision.

    Attributes:
        positive: (n,) bool, in descending score order.
        sample: (n,) int64 sample index of each cell, same order.
        last: (g,) index of the last cell of each group of tied scores.
    """

    positive: np.ndarray
    sample: np.ndarray
    last: np.ndarray

    @classmethod
    def rank(cls, labels: np.ndarray, scores: np.ndarray, sample: np.ndarray) -> RankedCells:
        """From (n,) labels, scores and sample indices."""
        s = np.asarray(scores, dtype=np.float64)
        order = np.argsort(-s, kind="stable")
        s = s[order]
        last = (
            np.r_[np.flatnonzero(np.diff(s) != 0), len(s) - 1] if len(s) else np.zeros(0, np.int64)
        )
        return cls(
            np.asarray(labels, dtype=bool)[order], np.asarray(sample, dtype=np.int64)[order], last
        )

    def average_precision(self, weights: np.ndarray | None = None) -> float:
        """AP = sum_i (R_i - R_{i-1}) P_i over the score thresholds, as sklearn's
        ``average_precision_score``, with every cell weighted by ``weights[sample]`` (default 1);
        NaN without a positive of non-zero weight. Integer weights keep every sum exact."""
        w = (
            np.ones(len(self.sample))
            if weights is None
            else np.asarray(weights, dtype=np.float64)[self.sample]
        )
        tp = np.cumsum(np.where(self.positive, w, 0.0))[self.last]
        predicted = np.cumsum(w)[self.last]
        if len(tp) == 0 or tp[-1] <= 0:
            return float("nan")
        precision = np.divide(tp, predicted, out=np.zeros_like(tp), where=predicted > 0)
        return float(np.sum(np.diff(tp / tp[-1], prepend=0.0) * precision))


def incoming_cells(
    result: Inference, keep: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Labels (n,) bool, scores (n,) float32 and sample indices (n,) of the incoming cells of
    ``keep`` (positions into ``result``): unoccupied at t = 0, positive if occupied at t = T."""
    first, last, pred = result.gt_first[keep], result.gt_last[keep], result.pred_last[keep]
    incoming = ~first
    sample = np.broadcast_to(np.arange(len(keep))[:, None, None], first.shape)
    return last[incoming], pred[incoming], sample[incoming]


def paired_bootstrap(
    a: RankedCells, b: RankedCells, n_samples: int, draws: int, seed: int
) -> np.ndarray:
    """(draws,) AP(a) - AP(b), each draw resampling the ``n_samples`` samples with replacement
    (the same resample for both)."""
    rng = np.random.default_rng(seed)
    out = np.empty(draws)
    for i in range(draws):
        counts = np.bincount(rng.integers(0, n_samples, n_samples), minlength=n_samples)
        out[i] = a.average_precision(counts) - b.average_precision(counts)
    return out


def _auprc(labels: np.ndarray, scores: np.ndarray) -> float | None:
    """sklearn's average precision; None without a positive cell."""
    return float(average_precision_score(labels, scores)) if labels.any() else None


def temporal_order(
    chronological: Inference,
    shuffled: Inference,
    keep: np.ndarray,
    seed: int,
    draws: int = BOOTSTRAP_DRAWS,
) -> dict[str, Any]:
    """The temporal-order experiment on samples ``keep`` (see the module docstring)."""
    labels, chrono_scores, sample = incoming_cells(chronological, keep)
    _, shuffled_scores, _ = incoming_cells(shuffled, keep)
    diffs = paired_bootstrap(
        RankedCells.rank(labels, chrono_scores, sample),
        RankedCells.rank(labels, shuffled_scores, sample),
        len(keep),
        draws,
        seed,
    )
    a, b = _auprc(labels, chrono_scores), _auprc(labels, shuffled_scores)
    finite = diffs[np.isfinite(diffs)]
    ci = [float(v) for v in np.percentile(finite, [2.5, 97.5])] if len(finite) else None
    return {
        "chronological": a,
        "shuffled": b,
        "difference": None if a is None else a - b,
        "ci95": ci,
        "n_samples": int(len(keep)),
        "n_cells": int(len(labels)),
        "n_positive": int(labels.sum()),
        "draws": draws,
        "seed": seed,
        "shuffle": "per-sample seeded derangement of history frames 0..T_h-2, current frame fixed",
    }


# ---------------------------------------------------------------------------- PRI diagnostics


def _share(flags: np.ndarray) -> float | None:
    return float(flags.mean()) if flags.size else None


def pri_diagnostics(r: Inference, margin: float) -> dict[str, Any]:
    """Why PRI did or did not replace the CSR anchor in a pass (shares are of all samples unless
    named).

    ``triggered``: the trigger rule fired; ``replaced``: it fired and some alternative was eligible
    (the selection then differs from the anchor); ``anchor_corrected``: b > 0 at some anchor step;
    ``anchor_increase_mean`` / ``_max``: max_j (r^F - r^C) of the anchor over the samples, to set
    against the margin eta; ``anchor_collides``: the anchor's GT collision label is set at some
    step, and ``triggered_when_colliding`` the trigger share among those samples; ``rho`` the mean
    rho^F and rho^C of the anchor over its labelled steps that collide and those that do not (PRI
    can only raise the risk where the forecast occupancy exceeds the persistence one).
    """
    hit = r.anchor_collides.any(1)
    increase = r.anchor_increase.max(1)
    free = r.anchor_labelled & ~r.anchor_collides
    rho = {
        name: {
            "steps": int(m.sum()),
            "future": _share(r.anchor_rho_future[m]),
            "persistence": _share(r.anchor_rho_persistence[m]),
        }
        for name, m in (("colliding", r.anchor_collides), ("free", free))
    }
    return {
        "n_samples": len(r.rows),
        "margin": margin,
        "triggered": _share(r.triggered),
        "alternative": _share(r.alternative),
        "replaced": _share(r.triggered & r.alternative),
        "anchor_corrected": _share(r.anchor_corrected),
        "anchor_increase_mean": float(increase.mean()),
        "anchor_increase_max": float(increase.max()),
        "anchor_collides": _share(hit),
        "triggered_when_colliding": _share(r.triggered[hit]),
        "rho": rho,
    }
