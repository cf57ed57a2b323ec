"""Diagnostics of an evaluation's inference passes: temporal-order AUPRC with its paired bootstrap,
and why PRI did or did not replace the anchor, and whether the future evidence it reads carries
information.

Both read `riskworld_model.inference.Inference` passes: `temporal_order` a chronological and a
shuffled-history pass, `pri_diagnostics` one pass (the main one, No-Transport, or a model with
random evidence).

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
from typing import Any

import numpy as np
from sklearn.metrics import average_precision_score, roc_auc_score

from riskworld_model.inference import INCOMING, NONE, PERSISTENT, Inference
from riskworld_model.intervention import CONSTRAINTS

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


QUANTILES = {"p10": 10, "p50": 50, "p90": 90}
KINDS = {"incoming": INCOMING, "persistent": PERSISTENT, "unresolved": NONE}
"""The kinds of a colliding anchor, by its first colliding step (`riskworld_model.inference`):
``unresolved`` where the GT label says it collides but no stored object box meets the footprint
(an object beyond the cache's ``fut_boxes``)."""


def distribution(values: np.ndarray) -> dict[str, float | None]:
    """Quantiles, mean, maximum and the share > 0 of a flat array (None entries when empty)."""
    v = np.asarray(values, dtype=np.float64).ravel()
    if not v.size:
        return {k: None for k in (*QUANTILES, "mean", "max", "positive")}
    q = np.percentile(v, list(QUANTILES.values()))
    return {
        **{k: float(x) for k, x in zip(QUANTILES, q, strict=True)},
        "mean": float(v.mean()),
        "max": float(v.max()),
        "positive": float((v > 0).mean()),
    }


def ranking(labels: np.ndarray, scores: dict[str, np.ndarray]) -> dict[str, Any]:
    """AUROC and AUPRC (sklearn) of each score on binary labels (None without both classes)."""
    both = 0 < labels.sum() < labels.size
    out: dict[str, Any] = {"steps": int(labels.size), "colliding": int(labels.sum())}
    for name, s in scores.items():
        out[name] = {
            "auroc": float(roc_auc_score(labels, s)) if both else None,
            "auprc": float(average_precision_score(labels, s)) if both else None,
        }
    return out


def _funnel(r: Inference, keep: np.ndarray, safer: np.ndarray) -> dict[str, int]:
    """Counts over the samples ``keep`` (bool (N,)) of how far PRI got with their anchor."""
    corrected = (r.at("correction", r.anchor) > 0).any(1)
    eligible = r.eligible.any(1)
    replaced = r.selected != r.anchor
    return {
        "n": int(keep.sum()),
        "corrected": int((keep & corrected).sum()),
        "triggered": int((keep & r.triggered).sum()),
        "eligible": int((keep & r.triggered & eligible).sum()),
        "replaced": int((keep & replaced).sum()),
        "replaced_safer": int((keep & replaced & safer).sum()),
    }


def pri_diagnostics(
    r: Inference,
    margin: float,
    vad: dict[str, np.ndarray] | None = None,
) -> dict[str, Any]:
    """Why PRI did or did not replace the CSR anchor in a pass, and whether p^F ranks collisions
    better than p^C (shares are of all samples unless named).

    ``triggered``: the trigger rule fired; ``replaced``: it fired and some alternative was eligible
    (the selection then differs from the anchor); ``anchor_corrected``: b > 0 at some anchor step;
    ``anchor_increase_mean`` / ``_max``: max_j (r^F - r^C) of the anchor over the samples, to set
    against the margin eta; ``anchor_collides``: the anchor's GT collision label is set at some
    step, and ``triggered_when_colliding`` the trigger share among those samples; ``rho`` the mean
    rho^F and rho^C of the anchor over its labelled steps that collide and those that do not (PRI
    can only raise the risk where the forecast occupancy exceeds the persistence one).

    ``distributions``: the contrast factor tanh(|dE| / sqrt d), the gain gamma and the correction b
    over every labelled candidate step; ``ranking``: AUROC and AUPRC of p^F and p^C on those steps'
    GT collision labels (if p^F does not rank colliding steps better than p^C, PRI cannot help);
    ``delta_rho``: the distribution of d rho = rho^F - rho^C over the labelled candidate steps that
    collide and those that do not; ``replaced_anchors``: of the anchors PRI replaced, how many
    collide (GT labels, and under the ``vad`` protocol where ``vad`` gives per-sample flags
    ``scored``, ``anchor``, ``selected``) and how many of their replacements do;
    ``colliding_anchors``: the anchors that collide (GT labels) split by the kind of their first
    colliding step (`KINDS`), each with how many PRI corrected, triggered on, found an eligible
    alternative for, replaced, and replaced by a safer one (fewer colliding labelled steps);
    ``constraints``: of the triggered samples, how many have some alternative meeting each row of
    eq:replacement_constraints (`CONSTRAINTS`), both risk rows, both error rows, and all four (the
    eligible ones).
    """
    anchor_labelled, anchor_collides = r.at("labelled", r.anchor), r.at("collides", r.anchor)
    hit = anchor_collides.any(1)
    increase = (r.at("risk_future", r.anchor) - r.at("risk_csr", r.anchor)).max(1)
    free = anchor_labelled & ~anchor_collides
    rho_f, rho_c = r.at("rho_future", r.anchor), r.at("rho_persistence", r.anchor)
    rho = {
        name: {
            "steps": int(m.sum()),
            "future": _share(rho_f[m]),
            "persistence": _share(rho_c[m]),
        }
        for name, m in (("colliding", anchor_collides), ("free", free))
    }
    corrected = (r.at("correction", r.anchor) > 0).any(1)
    replaced = r.selected != r.anchor
    anchor_steps = anchor_collides.sum(1)
    selected_steps = r.at("collides", r.selected).sum(1)
    first = np.where(hit, anchor_collides.argmax(1), 0)
    kind = np.where(hit, r.anchor_kind[np.arange(len(first)), first], -1)
    safer = selected_steps < anchor_steps
    colliding = {name: _funnel(r, hit & (kind == k), safer) for name, k in KINDS.items()}
    colliding["all"] = _funnel(r, hit, safer)
    replaced_anchors: dict[str, Any] = {
        "n": int(replaced.sum()),
        "anchor_collides": int((replaced & hit).sum()),
        "replacement_collides": int((replaced & (selected_steps > 0)).sum()),
    }
    if vad is not None:
        scored = vad["scored"] & replaced
        replaced_anchors["vad"] = {
            "scored": int(scored.sum()),
            "anchor_collides": int((scored & vad["anchor"]).sum()),
            "replacement_collides": int((scored & vad["selected"]).sum()),
        }
    m = r.labelled
    others = np.ones(r.eligible.shape, bool)
    others[np.arange(len(r.anchor)), r.anchor] = False
    met = r.constraints & others[..., None]  # (N, K, 4), never at the anchor
    constraints = {
        "n_triggered": int(r.triggered.sum()),
        **{
            name: int((r.triggered & met[..., i].any(1)).sum())
            for i, name in enumerate(CONSTRAINTS)
        },
        "risk_rows": int((r.triggered & (met[..., 0] & met[..., 1]).any(1)).sum()),
        "error_rows": int((r.triggered & (met[..., 2] & met[..., 3]).any(1)).sum()),
        "all": int((r.triggered & met.all(-1).any(1)).sum()),
    }
    return {
        "n_samples": len(r.rows),
        "margin": margin,
        "triggered": _share(r.triggered),
        "alternative": _share(r.eligible.any(1)),
        "replaced": _share(replaced),
        "anchor_corrected": _share(corrected),
        "anchor_increase_mean": float(increase.mean()),
        "anchor_increase_max": float(increase.max()),
        "anchor_collides": _share(hit),
        "triggered_when_colliding": _share(r.triggered[hit]),
        "rho": rho,
        "distributions": {
            "contrast": distribution(r.contrast[m]),
            "gain": distribution(r.gain[m]),
            "correction": distribution(r.correction[m]),
        },
        "ranking": ranking(r.collides[m], {"p_csr": r.p_csr[m], "p_future": r.p_future[m]}),
        "delta_rho": {
            name: distribution((r.rho_future - r.rho_persistence)[m & flags])
            for name, flags in (("colliding", r.collides), ("free", ~r.collides))
        },
        "replaced_anchors": replaced_anchors,
        "colliding_anchors": colliding,
        "constraints": constraints,
    }
