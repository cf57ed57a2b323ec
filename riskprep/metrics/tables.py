"""Many planners and protocols in one evaluation (`evaluate_many`, ``riskprep eval-plan``): the
results, the per-sample table, and their text, markdown and JSON forms."""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa

from riskprep.metrics.aggregate import aggregate, score, step_scores
from riskprep.metrics.evalset import EvalSet, align_predictions, load_eval_set, scored_rows
from riskprep.metrics.pdms import (
    SUBSCORES,
    load_pdms_set,
    pdms_summary,
    pdms_table,
    reference_progress,
)
from riskprep.metrics.protocols import (
    HORIZONS,
    PDMS,
    PLAN_PROTOCOLS,
    check_protocol,
    protocol_choice,
)
from riskprep.predictions import (
    STEPS,
    check_predictions,
    read_predictions,
)
from riskprep.store.reader import RiskCache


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


PDMS_COLUMNS = (*SUBSCORES, "pdms")
"""The PDM score's per-sample columns (`riskprep.metrics.pdms.pdms_table`)."""
PER_SAMPLE_COLUMNS = (
    ("token", "scene", "protocol", "planner")
    + tuple(f"l2_{h}" for h in HORIZONS)
    + tuple(f"col_{t}" for t in range(1, STEPS + 1))
    + tuple(f"curb_{t}" for t in range(1, STEPS + 1))
    + PDMS_COLUMNS
)
"""Columns of the per-sample table of `evaluate_many` (``eval-plan --per-sample``): per-horizon L2
under the protocol's aggregation, counted collision and curb flags per step (curb null without
map layers), and on the ``pdms`` rows the PDM score and its sub-scores (the others null there,
and these null on the L2 / CR rows)."""


def _per_sample_table(
    es: EvalSet, pred: np.ndarray, protocol: str, planner: str
) -> dict[str, list[Any]]:
    c = protocol_choice(protocol)
    s = step_scores(es, pred, protocol)
    n = len(s.keep)
    l2 = aggregate(s.l2, c)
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
    return cols | {name: [None] * n for name in PDMS_COLUMNS}


def _per_sample_pdms(
    es: EvalSet, keep: np.ndarray, table: np.ndarray, planner: str
) -> dict[str, list[Any]]:
    n = len(keep)
    scenes = es.scenes[keep] if es.scenes is not None else np.full(n, None, dtype=object)
    cols: dict[str, list[Any]] = {
        "token": es.tokens[keep].tolist(),
        "scene": list(scenes),
        "protocol": [PDMS] * n,
        "planner": [planner] * n,
    }
    cols |= {name: [None] * n for name in PER_SAMPLE_COLUMNS if name not in cols}
    return cols | {name: table[:, k].tolist() for k, name in enumerate(PDMS_COLUMNS)}


def per_sample_table(parts: Sequence[dict[str, list[Any]]]) -> pa.Table:
    """One arrow table (`PER_SAMPLE_COLUMNS`) of `evaluate_many`'s per-sample parts."""
    types = {"token": pa.string(), "scene": pa.string(), "protocol": pa.string()}
    types["planner"] = pa.string()
    fields = [
        pa.field(
            name,
            types.get(
                name,
                pa.float64() if name.startswith("l2_") or name in PDMS_COLUMNS else pa.bool_(),
            ),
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
    """Score several predictions files (or dicts) under several protocols (`PLAN_PROTOCOLS`: the
    L2 / CR protocols and ``pdms``) against one cache split, the GT loaded once (and the PDM
    score's references once). Every source is read and checked before any is scored; a violation
    raises `PredictionError` naming the file. ``maps``: read the map layers for the curb
    metric."""
    for protocol in protocols:
        check_protocol(protocol)
    names = planner_names(sources)
    loaded = [_load_predictions(s) for s in sources]
    cache = RiskCache(cache_path)
    es = load_eval_set(cache, split, maps=maps)
    where = "the cache" if split is None else f"split {split!r}"
    pdms = _PdmsReferences(cache, split) if PDMS in protocols else None
    results, parts = [], []
    for src, name, predictions in zip(sources, names, loaded, strict=True):
        source = "predictions" if isinstance(src, dict) else str(src)
        for protocol in protocols:
            keep, pred, ignored = align_predictions(
                es, predictions, protocol, allow_missing, where, source
            )
            if protocol == PDMS:
                table = pdms.table(keep, pred)
                result = {
                    "protocol": PDMS,
                    "n_samples": len(keep),
                    "denominator": "samples with a complete 6-keyframe future",
                    "PDMS": pdms_summary(table),
                }
                part = _per_sample_pdms(es, keep, table, name)
            else:
                sub = es.subset(keep)
                result = score(sub, pred, protocol)
                part = _per_sample_table(sub, pred, protocol, name) if per_sample else None
            results.append(
                {
                    "planner": name,
                    **result,
                    "n_protocol": len(scored_rows(es, protocol)),
                    "n_ignored": ignored,
                }
            )
            if per_sample:
                parts.append(part)
    return Evaluation(
        results,
        per_sample_table(parts) if per_sample else None,
        cache.manifest.get("privileged_inputs"),
    )


class _PdmsReferences:
    """The PDM score's inputs of a split and its references' progress, computed once for every
    planner of an evaluation."""

    def __init__(self, cache: RiskCache, split: str | None) -> None:
        self.ps = load_pdms_set(cache, split)
        self.full = np.flatnonzero(self.ps.full)
        self.reference = np.full(len(self.ps.tokens), np.nan)
        self.reference[self.full] = reference_progress(self.ps, self.full)

    def table(self, keep: np.ndarray, pred: np.ndarray) -> np.ndarray:
        return pdms_table(self.ps, keep, pred, self.reference[keep])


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
    check_protocol(protocol)
    result = evaluate_many(cache_path, [predictions], [protocol], split, allow_missing).results[0]
    del result["planner"]
    return result


H4 = ("1s", "2s", "3s", "avg")
PDMS_HEADER = ["PDMS", "NC", "DAC", "TTC", "C", "EP"]
"""The PDM score's columns of `format_markdown` (``pdms`` first, then `SUBSCORES`)."""


def _pdms_cells(r: dict[str, Any] | None) -> list[str]:
    keys = ("pdms", *SUBSCORES)
    return ["-"] * len(keys) if r is None else [_cell(r["PDMS"][k]) for k in keys]


def format_result(r: dict[str, Any]) -> str:
    """A Table-I style text block (a ``curb`` line at the end where the result has one; the PDM
    score and its sub-scores for ``pdms``)."""
    n, total = r["n_samples"], r.get("n_protocol", r["n_samples"])
    notes = (
        [f"{total - n} without a prediction not scored (--allow-missing)"] if n < total else []
    ) + (
        [f"{r['n_ignored']} predictions for samples the protocol does not score ignored"]
        if r.get("n_ignored")
        else []
    )
    text = (
        f"protocol {r['protocol']}: {PLAN_PROTOCOLS[r['protocol']]}\n"
        f"n = {n} of {total} ({r['denominator']})" + "".join(f"; {x}" for x in notes) + "\n"
    )
    if r["protocol"] == PDMS:
        return text + "  ".join(
            f"{h} {v}" for h, v in zip(PDMS_HEADER, _pdms_cells(r), strict=True)
        )
    text += (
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
"""Columns of `format_markdown` (L2 in m, CR and curb in %), then `PDMS_HEADER` with ``pdms``."""


def _cell(value: float | None) -> str:
    return "-" if value is None or not math.isfinite(value) else f"{value:.3f}"


def format_privileged(privileged: list[dict[str, str]] | None) -> str:
    """One line naming the privileged inputs a cache lists in its manifest."""
    if privileged is None:
        return "Privileged inputs: not listed (the cache's manifest predates privileged_inputs)."
    items = "; ".join(f"`{p['array']}` ({p['kind']}: {p['why']})" for p in privileged)
    return f"Privileged inputs (cache manifest): {items or 'none'}."


def format_markdown(ev: Evaluation) -> str:
    """One markdown row per (planner, L2 / CR protocol) (`MARKDOWN_HEADER`), with the planner's
    PDM score and sub-scores after them when ``pdms`` was scored (one row per planner with it
    alone), then the privileged-inputs line (`format_privileged`)."""
    pdms = {r["planner"]: r for r in ev.results if r["protocol"] == PDMS}
    header = MARKDOWN_HEADER + (PDMS_HEADER if pdms else [])
    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    rows = [r for r in ev.results if r["protocol"] != PDMS]
    rows += [r for r in pdms.values() if not any(x["planner"] == r["planner"] for x in rows)]
    for r in rows:
        curb, gt = r.get("curb"), r.get("curb_gt")
        metrics = (
            [_cell(r["L2"][h]) for h in H4] + [_cell(r["CR"][h]) for h in H4]
            if "L2" in r
            else ["-"] * 8
        )
        cells = (
            [r["planner"], r["protocol"]]
            + metrics
            + [_cell(curb and curb["avg"]), _cell(gt and gt["avg"]), str(r["n_samples"])]
            + (_pdms_cells(pdms.get(r["planner"])) if pdms else [])
        )
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n\n" + format_privileged(ev.privileged_inputs)


JSON_KEYS = ("planner", "protocol", "n_samples", "n_protocol", "n_ignored", "L2", "CR")
"""Keys of each row of ``eval-plan --json`` with several planners or protocols, then ``curb`` and
``curb_gt`` (null without map layers); a ``pdms`` row has ``PDMS`` (the score and its sub-scores)
instead of L2, CR and the curb rate."""


def json_rows(ev: Evaluation) -> list[dict[str, Any]]:
    """The rows of ``eval-plan --json`` with several planners or protocols."""
    return [
        {k: r[k] for k in JSON_KEYS[:5]} | {"PDMS": r["PDMS"]}
        if r["protocol"] == PDMS
        else {**{k: r[k] for k in JSON_KEYS}, "curb": r.get("curb"), "curb_gt": r.get("curb_gt")}
        for r in ev.results
    ]
