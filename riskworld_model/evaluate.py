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

import dataclasses
import json
import sys
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch

from riskprep.baselines import baseline_context, baseline_paths
from riskprep.choices import check_choices
from riskprep.errors import CheckpointError, InputError
from riskprep.metrics import EvalSet, Protocol, load_eval_set, sample_scores, score
from riskprep.predictions import write_predictions
from riskprep.store.reader import RiskCache
from riskprep.versions import CONTENT_VERSION, EXTRACTOR_VERSION
from riskworld_model.bench import device_name, measure_fps, measure_scalability
from riskworld_model.checkpoint import cache_identity, load_model
from riskworld_model.data import RiskCacheDataset
from riskworld_model.diagnostics import pri_diagnostics, temporal_order
from riskworld_model.forecast import ForecastReferences, forecast_references, forecast_table
from riskworld_model.inference import (
    Inference,
    ShuffleError,
    cross_scene_donors,
    derangements,
    run_inference,
)
from riskworld_model.model import RISK_FEATURES, RiskFeatures, RiskWorld, Variant, parameter_counts
from riskworld_model.report import FigureSample, format_markdown, write_figures
from riskworld_model.stages import DIAGNOSTIC_FIELDS, EVAL_FIELDS
from riskworld_model.visual import VisualSource

FIGURE_SAMPLES = 3
VARIANT_ORDER = ("csr", "no_transport", "full")
"""The variants of Table III (``variants``), in row order."""
FORECAST_FIELDS = ("occ", "actors", "actors_mask", "ego_fut_mask")
"""The arrays the forecast references read (`riskworld_model.forecast`)."""
PRI_PASSES = ("full", "no_transport")
"""The passes whose PRI diagnostics the report gives."""
BASELINE_ROWS = ("go_straight", "constant_velocity", "ctrv", "ego_mlp", "oracle_candidate")
"""The reference planners of ``riskprep baselines`` scored beside the model (``ego_mlp`` fitted on
the train split)."""


@dataclass(frozen=True)
class EvalRequest:
    """One evaluation.

    Attributes:
        cache: risk cache folder holding the split.
        ckpt: checkpoint path (`riskworld_model.checkpoint`).
        split: split to evaluate.
        variant: inference variant of the main row (`VARIANTS`).
        risk_features: RiskExpert features of the main row (`RISK_FEATURES`).
        protocol: planning-metric protocol (`riskprep.metrics.PROTOCOLS`).
        ablations: also Tables II and III and the PRI diagnostics.
        experiments: with ``ablations``, also the temporal-order experiment and the candidate-count
            scalability.
        batch: inference batch size.
        device: torch device string.
        out: folder for report.json, report.md and the figures, or None.
        seed: seed of the history derangements, the cross-scene feature shuffle and the bootstrap.
        write_preds: folder for one predictions parquet per scored selection, or None.
        visual, camera_root, stored_images: the visual input (`riskworld_model.visual.
            VisualSource`): ``none`` for a risk-only checkpoint, ``camera`` for a camera
            checkpoint (images from ``camera_root`` or the cache), ``precomputed:PATH`` for a
            precomputed one, or for a camera checkpoint fed exported features instead (its
            camera encoder is then not used).
    """

    cache: str
    ckpt: str
    split: str = "val"
    variant: Variant = "full"
    risk_features: RiskFeatures = "normal"
    protocol: Protocol = "vad"
    ablations: bool = True
    experiments: bool = True
    batch: int = 8
    device: str = "cpu"
    out: str | None = None
    seed: int = 0
    write_preds: str | None = None
    visual: str = "none"
    camera_root: str | None = None
    stored_images: bool = False

    def __post_init__(self) -> None:
        check_choices(self)
        if self.batch < 1:
            raise InputError(f"batch must be >= 1, got {self.batch}")
        VisualSource.parse(self.visual, self.camera_root, self.stored_images)  # fails early

    @property
    def visual_source(self) -> VisualSource:
        return VisualSource.parse(self.visual, self.camera_root, self.stored_images)


# ---------------------------------------------------------------------------------- evaluation


def pass_name(variant: str, risk_features: str = "normal") -> str:
    """The name of a pass's row and predictions file: the variant, then any non-normal features."""
    return variant if risk_features == "normal" else f"{variant}_{risk_features}"


class _Passes:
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


def _feature_row(passes: _Passes, risk_features: str) -> dict[str, Any]:
    """Table II's row of ``risk_features``, or the reason why the split cannot be shuffled."""
    try:
        return passes.row("full", risk_features)
    except ShuffleError as exc:
        return {"variant": "full", "risk_features": risk_features, "unavailable": str(exc)}


def _command(req: EvalRequest) -> str:
    parts = [
        "riskworld eval",
        f"--cache {req.cache}",
        f"--ckpt {req.ckpt}",
        f"--split {req.split}",
        f"--variant {req.variant}",
        f"--risk-features {req.risk_features}",
        f"--protocol {req.protocol}",
        f"--batch {req.batch}",
        f"--device {req.device}",
        f"--seed {req.seed}",
    ]
    if not req.ablations:
        parts.append("--no-ablations")
    elif not req.experiments:
        parts.append("--no-experiments")
    if req.out:
        parts.append(f"--out {req.out}")
    if req.write_preds:
        parts.append(f"--write-preds {req.write_preds}")
    return " ".join(parts)


def cache_warnings(cache: RiskCache, ckpt: dict[str, Any]) -> list[str]:
    """Why the numbers may not mean what they seem: a cache other than the one the checkpoint
    trained on, or one this riskprep would build differently (another content version)."""
    out = []
    trained, now = ckpt.get("cache", {}), cache_identity(cache)
    if trained != now:
        diff = ", ".join(
            f"{k} {trained.get(k)} -> {v}" for k, v in now.items() if trained.get(k) != v
        )
        out.append(f"{cache.url} is not the cache the checkpoint trained on ({diff})")
    if cache.stale:
        out.append(
            f"{cache.url} was built by content version {cache.content_version}, extractor version "
            f"{cache.extractor_version}; this riskprep builds {CONTENT_VERSION}, "
            f"{EXTRACTOR_VERSION}"
        )
    return out


def _identity(req: EvalRequest, cache: RiskCache, ckpt: dict[str, Any], n: int) -> dict[str, Any]:
    return {
        "command": _command(req),
        "seed": req.seed,
        "cache": {
            "path": cache.url,
            "name": cache.manifest["name"],
            "hash12": cache.manifest["hash12"],
            "codebook_hash": cache.manifest["codebook"]["hash"],
            "content_version": cache.content_version,
            "split": req.split,
            "n_split_samples": n,
            "privileged_inputs": cache.manifest.get("privileged_inputs"),
        },
        "checkpoint": {
            "path": req.ckpt,
            "stage": ckpt.get("stage"),
            "step": ckpt.get("step"),
            "done": dict(ckpt.get("done", {})),
            "trained_on": dict(ckpt.get("cache", {})),
        },
    }


def _reference_rows(es: EvalSet, main: Inference, protocol: str) -> dict[str, dict[str, Any]]:
    return {
        name: {"selection": name, **score(es, main.paths(choice), protocol)}
        for name, choice in (("oracle", main.oracle), ("bcs", main.bcs_choice))
    }


def _figure_samples(passes: _Passes, es: EvalSet) -> list[FigureSample]:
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


def baseline_rows(cache: str, es: EvalSet, req: EvalRequest) -> dict[str, dict[str, Any]]:
    """`BASELINE_ROWS` scored like the model's rows (``ego_mlp`` fitted on the train split, seed
    ``req.seed``); a planner that cannot run (no train split) is a row saying why."""
    try:
        ctx = baseline_context(cache, req.split, "train", req.seed)
    except InputError as exc:  # no train split: the learned baseline cannot run
        ctx, missing = baseline_context(cache, req.split, None, req.seed), str(exc)
    if not np.array_equal(ctx.cache.columns["token"][ctx.rows], es.tokens):
        raise RuntimeError(f"{cache}: baselines and evaluation set disagree on the sample order")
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
    dataset = RiskCacheDataset(
        req.cache,
        EVAL_FIELDS + DIAGNOSTIC_FIELDS,
        split=req.split,
        **source.dataset_kwargs(model.config),
    )
    passes = _Passes(model, dataset, es, req, cache.columns["scene"][dataset.rows])
    main = passes.run(req.variant, req.risk_features)
    if not np.array_equal(cache.columns["token"][main.rows], es.tokens):
        raise RuntimeError(f"{req.cache}: dataset and evaluation set disagree on the sample order")
    report: dict[str, Any] = {**_identity(req, cache, ckpt, len(dataset)), "warnings": warnings}
    report["protocol"] = req.protocol
    dev = torch.device(req.device)
    report["main"] = {
        **passes.row(req.variant, req.risk_features),
        "params": parameter_counts(model)["total"],
        **measure_fps(model, dataset, req.device, req.variant, req.risk_features),
        "device": dev.type,
        "device_name": device_name(dev),
    }
    report["references"] = _reference_rows(es, main, req.protocol)
    report["baselines"] = baseline_rows(req.cache, es, req)
    kept, vad, references = {}, {}, None
    if req.ablations:
        report["risk_features"] = [_feature_row(passes, rf) for rf in RISK_FEATURES]
        report["variants"] = [passes.row(v) for v in VARIANT_ORDER]
        kept = {name: passes.run(name) for name in PRI_PASSES}
        vad = {name: vad_flags(es, r) for name, r in kept.items()}
        report["pri"] = {
            name: pri_diagnostics(r, model.config.risk_margin, vad[name])
            for name, r in kept.items()
        }
        references = forecast_references(
            RiskCacheDataset(req.cache, FORECAST_FIELDS, split=req.split), model.config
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
            _figure_samples(passes, es), model.config.world_grid, cache.spec, out
        )
        report["figures"] = [p.name for p in figures]
        out.mkdir(parents=True, exist_ok=True)
        (out / "report.json").write_text(json.dumps(report, indent=2) + "\n")
        (out / "report.md").write_text(format_markdown(report))
    return Evaluation(report, kept, vad, references)
