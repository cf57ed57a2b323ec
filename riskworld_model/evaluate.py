"""Open-loop evaluation of a RiskWorld checkpoint on a cache split (paper sec. IV).

``evaluate_checkpoint(EvalRequest(cache, ckpt))`` runs the network over the split in cache order
(no shuffling) and scores the selected candidates with `riskprep.metrics.score`, then builds:

* ``main``: the Table I row (L2 in m and CR in % at 1 / 2 / 3 s and their mean under the chosen
  protocol, parameters, FPS of the batch-1 forward by `riskworld_model.bench.measure_fps`, the
  device named);
* ``references``: the cache's candidate set scored by its oracle (the lowest GT 3 s error,
  ``cand_err[:, :, 2]``) and by the BCS choice (``bcs_choice`` of the main pass);

and with ``ablations``:

* ``risk_features``: Table II, variant full with RiskExpert features normal / zero / shuffle
  (``shuffle``: every sample gets RiskExpert's features of another sample of the split, from
  another scene, by `cross_scene_donors`; ``zero``: R = 0; everything else stays the sample's own,
  see `riskworld_model.model`);
* ``variants``: Table III, csr / no_transport / full with normal features (csr scores the anchors
  of the full pass: the csr variant changes nothing but the selection);
* ``temporal_order``: 3 s incoming-cell AUPRC with chronological vs shuffled history (the
  current frame fixed, earlier frames permuted per sample by a seeded derangement), and the
  paired-bootstrap 95 % CI of the difference (None where no incoming cell is positive;
  `riskworld_model.diagnostics.temporal_order`);
* ``scalability``: batch-1 forward and shared world-prediction milliseconds for K = 1, 6, 12, 24
  (`riskworld_model.bench.measure_scalability`);
* ``pri``: per pass (``full``, ``no_transport``) why PRI did or did not replace the anchor, the
  distributions of its contrast factor, gain and correction, and whether p^F ranks the GT
  collision labels better than p^C (`riskworld_model.diagnostics.pri_diagnostics`);
* ``forecast``: the occupancy forecast O_t at 1 / 2 / 3 s (full and No-Transport) against
  ``occ[t]``, next to persistence and constant-velocity references from the same cache
  (`riskworld_model.forecast`);
* ``baselines``: the reference planners of ``riskprep baselines`` (`BASELINE_ROWS`) scored on the
  same split and protocol, so that the report shows at once whether the model beats going
  straight.

With ``write_preds`` every scored selection is also written as a predictions parquet
(`riskprep.predictions.write_predictions`), named by `pass_name` (``full.parquet``, ``csr.parquet``,
``no_transport.parquet``, ``full_zero.parquet``, ``full_shuffle.parquet``) and by reference
(``bcs.parquet``, ``oracle.parquet``), so that ``riskprep eval-plan`` or any other implementation
of a metric can rescore each row.

Every number except the timings is deterministic for a checkpoint, cache and request. Visual
checkpoints read their visual input from the request's ``visual`` source (camera images
from a dataroot or the cache, or a precomputed store).
"""

from __future__ import annotations

import json
import sys
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch

from riskprep.baselines import baseline_context, baseline_paths
from riskprep.errors import CheckpointError, InputError
from riskprep.metrics import EvalSet, load_eval_set, score
from riskprep.store.reader import RiskCache
from riskworld_model.bench import device_name, measure_fps, measure_scalability
from riskworld_model.checkpoint import load_model
from riskworld_model.data import RiskCacheDataset
from riskworld_model.diagnostics import pri_diagnostics, temporal_order
from riskworld_model.forecast import ForecastReferences, forecast_references, forecast_table
from riskworld_model.inference import Inference
from riskworld_model.model import RISK_FEATURES, parameter_counts
from riskworld_model.passes import (
    PRI_PASSES,
    VARIANT_ORDER,
    Passes,
    feature_row,
    figure_samples,
    model_forecasts,
    reference_rows,
    vad_flags,
    write_prediction_files,
)
from riskworld_model.provenance import cache_warnings, report_identity
from riskworld_model.report import format_markdown, write_figures
from riskworld_model.request import EvalRequest
from riskworld_model.stages import DIAGNOSTIC_FIELDS, EVAL_FIELDS

__all__ = ["BASELINE_ROWS", "EvalRequest", "Evaluation", "evaluate", "evaluate_checkpoint"]

FORECAST_FIELDS = ("occ", "actors", "actors_mask", "ego_fut_mask")
"""The arrays the forecast references read (`riskworld_model.forecast`)."""
BASELINE_ROWS = ("go_straight", "constant_velocity", "ctrv", "ego_mlp", "oracle_candidate")
"""The reference planners of ``riskprep baselines`` scored beside the model (``ego_mlp`` fitted on
the train split)."""


def baseline_rows(cache: RiskCache, es: EvalSet, req: EvalRequest) -> dict[str, dict[str, Any]]:
    """`BASELINE_ROWS` scored like the model's rows (``ego_mlp`` fitted on the train split, seed
    ``req.seed``); a planner that cannot run (no train split) is a row saying why."""
    try:
        ctx = baseline_context(cache, req.split, "train", req.seed)
    except InputError as exc:  # no train split: the learned baseline cannot run
        ctx, missing = baseline_context(cache, req.split, None, req.seed), str(exc)
    if not np.array_equal(ctx.cache.columns["token"][ctx.rows], es.tokens):
        raise RuntimeError(
            f"{cache.url}: baselines and evaluation set disagree on the sample order"
        )
    rows = {}
    for name in BASELINE_ROWS:
        if name == "ego_mlp" and len(ctx.train_rows) == 0:
            rows[name] = {"selection": name, "unavailable": missing}
            continue
        rows[name] = {"selection": name, **score(es, baseline_paths(ctx, name), req.protocol)}
    return rows


@dataclass(frozen=True)
class Evaluation:
    """An evaluation and what its diagnostics were computed from (for pooling over runs).

    Attributes:
        report: the report (`evaluate_checkpoint`).
        passes: `PRI_PASSES` name -> its `Inference` (empty without ``ablations``).
        vad: `PRI_PASSES` name -> its `vad_flags`.
        references: the forecast references of the split (None without ``ablations``).
    """

    report: dict[str, Any]
    passes: dict[str, Inference]
    vad: dict[str, dict[str, np.ndarray]]
    references: ForecastReferences | None


def evaluate_checkpoint(req: EvalRequest) -> dict[str, Any]:
    """The evaluation report of a checkpoint on a cache split (keys in the module docstring, plus
    ``command``, ``seed``, ``cache``, ``checkpoint`` and, with ``out``, ``figures``)."""
    return evaluate(req).report


def evaluate(req: EvalRequest) -> Evaluation:
    """`evaluate_checkpoint`, keeping the passes and references its diagnostics read."""
    source = req.visual_source
    model, ckpt = load_model(req.ckpt, req.device, source.mode)
    cache = RiskCache(req.cache)
    mismatch = model.config.mismatch(cache.spec)
    if mismatch is not None:
        raise CheckpointError(f"{req.ckpt}: the model does not read {req.cache} ({mismatch})")
    warnings = cache_warnings(cache, ckpt)
    for line in warnings:
        print(f"riskworld eval: warning: {line}", file=sys.stderr)
    es = load_eval_set(cache, req.split)
    dataset = RiskCacheDataset(  # a view of the one open cache: nothing is opened twice
        cache,
        EVAL_FIELDS + DIAGNOSTIC_FIELDS,
        split=req.split,
        **source.dataset_kwargs(model.config),
    )
    passes = Passes(model, dataset, es, req, cache.columns["scene"][dataset.rows])
    main = passes.run(req.variant, req.risk_features)
    if not np.array_equal(cache.columns["token"][main.rows], es.tokens):
        raise RuntimeError(f"{req.cache}: dataset and evaluation set disagree on the sample order")
    report: dict[str, Any] = {
        **report_identity(req, cache, ckpt, len(dataset)),
        "warnings": warnings,
    }
    report["protocol"] = req.protocol
    dev = torch.device(req.device)
    report["main"] = {
        **passes.row(req.variant, req.risk_features),
        "params": parameter_counts(model)["total"],
        **measure_fps(model, dataset, req.device, req.variant, req.risk_features),
        "device": dev.type,
        "device_name": device_name(dev),
    }
    report["references"] = reference_rows(es, main, req.protocol)
    report["baselines"] = baseline_rows(cache, es, req)
    kept, vad, references = {}, {}, None
    if req.ablations:
        report["risk_features"] = [feature_row(passes, rf) for rf in RISK_FEATURES]
        report["variants"] = [passes.row(v) for v in VARIANT_ORDER]
        kept = {name: passes.run(name) for name in PRI_PASSES}
        vad = {name: vad_flags(es, r) for name, r in kept.items()}
        report["pri"] = {
            name: pri_diagnostics(r, model.config.risk_margin, vad[name])
            for name, r in kept.items()
        }
        references = forecast_references(
            RiskCacheDataset(cache, FORECAST_FIELDS, split=req.split), model.config
        )
        report["forecast"] = forecast_table(references, model_forecasts(kept), kept["full"].occ0)
    if req.ablations and req.experiments:
        report["temporal_order"] = temporal_order(
            passes.run("full"),
            passes.run("full", shuffled_history=True),
            np.flatnonzero(es.mask.all(1)),
            req.seed,
        )
        first = dataset.__getitems__([0]).to(dev).data
        report["scalability"] = {
            **measure_scalability(model, first, req.device),
            "device": dev.type,
            "device_name": device_name(dev),
        }
    if req.write_preds:
        files = write_prediction_files(passes.selections(), es.tokens, Path(req.write_preds))
        report["predictions"] = {"folder": req.write_preds, "files": [p.name for p in files]}
    if req.out:
        out = Path(req.out)
        figures = write_figures(
            figure_samples(passes, es), model.config.world_grid, cache.spec, out
        )
        report["figures"] = [p.name for p in figures]
        out.mkdir(parents=True, exist_ok=True)
        (out / "report.json").write_text(json.dumps(report, indent=2) + "\n")
        (out / "report.md").write_text(format_markdown(report))
    return Evaluation(report, kept, vad, references)
