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
from riskprep.metrics.protocols import HORIZONS, PROTOCOLS, protocol_choice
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
            keep, pred, ignored = align_predictions(
                es, predictions, protocol, allow_missing, where, source
            )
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
