"""The inference passes of an evaluation, each run once, their scored rows and what is read from
them: Table II's and III's rows, the references, the predictions files, the figures' samples, the
``vad`` flags and forecasts of the PRI diagnostics (`riskworld_model.evaluate` drives them)."""

from __future__ import annotations

import dataclasses
from pathlib import Path
from typing import Any

import numpy as np
import torch

from riskprep.metrics import EvalSet, sample_scores, score
from riskprep.predictions import write_predictions
from riskworld_model.data import RiskCacheDataset
from riskworld_model.inference import (
    Inference,
    ShuffleError,
    cross_scene_donors,
    derangements,
    run_inference,
)
from riskworld_model.model import RiskWorld
from riskworld_model.report import FigureSample
from riskworld_model.request import EvalRequest

FIGURE_SAMPLES = 3
VARIANT_ORDER = ("csr", "no_transport", "full")
"""The variants of Table III (``variants``), in row order."""
PRI_PASSES = ("full", "no_transport")
"""The passes whose PRI diagnostics the report gives."""


def pass_name(variant: str, risk_features: str = "normal") -> str:
    """The name of a pass's row and predictions file: the variant, then any non-normal features."""
    return variant if risk_features == "normal" else f"{variant}_{risk_features}"


class Passes:
    """Inference passes and their scores, each computed once per (variant, risk features, history).

    The csr variant changes only the selection (to the anchor), so its pass is the full pass with
    the anchors selected."""

    def __init__(
        self,
        model: RiskWorld,
        dataset: RiskCacheDataset,
        es: EvalSet,
        req: EvalRequest,
        scenes: np.ndarray,
    ) -> None:
        self.model, self.dataset, self.es, self.req, self.scenes = model, dataset, es, req, scenes
        self._runs: dict[tuple[str, str, bool], Inference] = {}
        self._rows: dict[tuple[str, str], dict[str, Any]] = {}

    def run(
        self, variant: str, risk_features: str = "normal", shuffled_history: bool = False
    ) -> Inference:
        key = (variant, risk_features, shuffled_history)
        if key not in self._runs:
            if variant == "csr":
                full = self.run("full", risk_features, shuffled_history)
                self._runs[key] = dataclasses.replace(full, selected=full.anchor)
                return self._runs[key]
            order = donors = None
            if shuffled_history:
                order = derangements(
                    len(self.dataset), self.model.config.history - 1, self.req.seed
                )
            if risk_features == "shuffle":
                donors = cross_scene_donors(self.scenes, self.req.seed)
            self._runs[key] = run_inference(
                self.model,
                self.dataset,
                self.req.batch,
                self.req.device,
                variant,
                risk_features,
                order,
                donors,
            )
        return self._runs[key]

    def row(self, variant: str, risk_features: str = "normal") -> dict[str, Any]:
        """The scores of a pass's selection, plus the share of samples where it differs from the
        anchor."""
        if (variant, risk_features) not in self._rows:
            r = self.run(variant, risk_features)
            self._rows[variant, risk_features] = {
                "variant": variant,
                "risk_features": risk_features,
                **score(self.es, r.paths(r.selected), self.req.protocol),
                "replaced": float(np.mean(r.selected != r.anchor)),
            }
        return self._rows[variant, risk_features]

    def selections(self) -> dict[str, np.ndarray]:
        """``pass_name`` -> (N, T, 2) selected paths of every scored pass, then ``bcs`` and
        ``oracle``."""
        paths = {
            pass_name(v, rf): self.run(v, rf).paths(self.run(v, rf).selected)
            for v, rf in self._rows
        }
        main = self.run(self.req.variant, self.req.risk_features)
        return {**paths, "bcs": main.paths(main.bcs_choice), "oracle": main.paths(main.oracle)}


def write_prediction_files(
    selections: dict[str, np.ndarray], tokens: np.ndarray, out: Path
) -> list[Path]:
    """One predictions parquet per selection, ``out/<name>.parquet`` (`riskprep.metrics`
    format)."""
    out.mkdir(parents=True, exist_ok=True)
    return [
        write_predictions(out / f"{name}.parquet", dict(zip(tokens.tolist(), paths, strict=True)))
        for name, paths in selections.items()
    ]


def feature_row(passes: Passes, risk_features: str) -> dict[str, Any]:
    """Table II's row of ``risk_features``, or the reason why the split cannot be shuffled."""
    try:
        return passes.row("full", risk_features)
    except ShuffleError as exc:
        return {"variant": "full", "risk_features": risk_features, "unavailable": str(exc)}


def reference_rows(es: EvalSet, main: Inference, protocol: str) -> dict[str, dict[str, Any]]:
    return {
        name: {"selection": name, **score(es, main.paths(choice), protocol)}
        for name, choice in (("oracle", main.oracle), ("bcs", main.bcs_choice))
    }


def figure_samples(passes: Passes, es: EvalSet) -> list[FigureSample]:
    """Up to `FIGURE_SAMPLES` samples, those with a complete future where Full and CSR differ first,
    rerun (variant full, normal features: batch-independent) to get their occupancy forecasts."""
    full = passes.run("full")
    rank = np.lexsort((np.arange(len(full.rows)), ~es.mask.all(1), full.selected == full.anchor))
    positions = sorted(rank[:FIGURE_SAMPLES].tolist())
    model, dev = passes.model, passes.req.device
    b = passes.dataset.__getitems__(positions).to(dev)
    with torch.inference_mode():
        out = model(b.data)
    return [
        FigureSample(
            token=str(es.tokens[p]),
            risk=b["risk_hist"][i, -1].cpu().numpy(),
            layers=b["map_layers"][i].cpu().numpy(),
            occupancy=b["occ"][i].cpu().numpy(),
            candidates=b["candidates"][i, :, :, :2].cpu().numpy(),
            selected=int(out["selected"][i]),
            anchor=int(out["anchor"][i]),
            gt=es.gt[p],
            gt_mask=es.mask[p],
            predicted=out["occ"][i].float().cpu().numpy(),
        )
        for i, p in enumerate(positions)
    ]


def model_forecasts(passes: dict[str, Inference]) -> dict[str, np.ndarray]:
    """The forecast-table rows of the model: ``model`` (the full pass) and ``no_transport``."""
    return {"model": passes["full"].forecast, "no_transport": passes["no_transport"].forecast}


def vad_flags(es: EvalSet, r: Inference) -> dict[str, np.ndarray]:
    """Per sample (N,) bool under the ``vad`` protocol: ``scored`` (a complete future), and
    whether the ``anchor`` / the ``selected`` path collides at some step up to 3 s."""
    out = {"scored": np.zeros(len(r.rows), bool)}
    for name, choice in (("anchor", r.anchor), ("selected", r.selected)):
        keep, _, col = sample_scores(es, r.paths(choice), "vad")
        flags = np.zeros(len(r.rows), bool)
        flags[keep] = col[:, -1] > 0
        out[name] = flags
        out["scored"][keep] = True
    return out
