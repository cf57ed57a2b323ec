"""Predictions files of any planner: the parquet format `riskprep.metrics` scores, read with
every rule checked, and written.

A predictions file is a parquet table with columns ``sample_token`` (string) and ``traj`` (list of
12 float64: x1, y1, ..., x6, y6 in the planning frame; integer values, large or fixed-size lists
are accepted; other columns are ignored): each token at most once, no nulls, NaN, inf or
coordinate beyond +-1e5 m (`MAX_ABS`). Each violation is a `PredictionError` naming the column,
why the file is not parquet, or the first offending tokens and their count.
"""

from __future__ import annotations

import os
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc
import pyarrow.parquet as pq

from riskprep.errors import PredictionError
from riskprep.parquet import read_table

STEPS = 6
"""Waypoints per trajectory: the next 6 keyframes (3 s at 2 Hz)."""

SHOWN = 5
"""How many offending tokens an error message lists."""
MAX_ABS = 1e5
"""The largest coordinate (m) a waypoint may have; beyond, the rasters' integer cells and L2
would overflow."""


def first_items(items: Sequence[str]) -> str:
    """``a, b, c, d, e and 7 more``: the first `SHOWN` of ``items``."""
    more = f" and {len(items) - SHOWN} more" if len(items) > SHOWN else ""
    return ", ".join(items[:SHOWN]) + more


def _read_table(path: str | Path) -> pa.Table:
    """The parquet table at ``path``; never interprets anything but parquet."""
    path = Path(path)
    if not path.exists():
        raise FileNotFoundError(2, os.strerror(2), str(path))
    if not path.is_file():
        raise PredictionError(f"{path}: not a file (a predictions file is one parquet file)")
    if path.stat().st_size == 0:
        raise PredictionError(f"{path}: empty file (0 bytes), not a parquet file")
    try:
        table = read_table(path)
        table.validate(full=True)  # e.g. invalid UTF-8 in a string column
    except (pa.ArrowException, OSError) as exc:
        raise PredictionError(f"{path}: not a readable parquet file ({exc})") from None
    return table


def _is_numeric_list(t: pa.DataType) -> bool:
    lists = (
        pa.types.is_list(t)
        or pa.types.is_large_list(t)
        or pa.types.is_fixed_size_list(t)
        or pa.types.is_list_view(t)
        or pa.types.is_large_list_view(t)
    )
    return lists and (pa.types.is_integer(t.value_type) or pa.types.is_floating(t.value_type))


def _is_string(t: pa.DataType) -> bool:
    if pa.types.is_dictionary(t):
        t = t.value_type
    return pa.types.is_string(t) or pa.types.is_large_string(t) or pa.types.is_string_view(t)


def _table_predictions(table: pa.Table, source: str) -> dict[str, np.ndarray]:
    """``sample_token -> (6, 2)`` from a predictions table, or a `PredictionError` naming the
    offending tokens (the first `SHOWN`) of the first violated rule."""
    missing = [c for c in ("sample_token", "traj") if c not in table.column_names]
    if missing:
        raise PredictionError(
            f"{source}: missing column(s) {', '.join(missing)} "
            f"(has {', '.join(table.column_names) or 'no columns'})"
        )
    twice = [c for c in ("sample_token", "traj") if table.column_names.count(c) > 1]
    if twice:
        raise PredictionError(f"{source}: column(s) {', '.join(twice)} appear more than once")
    tok_type, traj_type = table.schema.field("sample_token").type, table.schema.field("traj").type
    if not _is_string(tok_type):
        raise PredictionError(f"{source}: column sample_token is {tok_type}, not string")
    if not _is_numeric_list(traj_type):
        raise PredictionError(
            f"{source}: column traj is {traj_type}, not a flat list of 12 numbers "
            "(x1, y1, ..., x6, y6)"
        )
    if table.num_rows == 0:
        raise PredictionError(f"{source}: no rows")
    tok = table.column("sample_token").cast(pa.string()).combine_chunks()
    if tok.null_count:
        rows = np.flatnonzero(tok.is_null().to_numpy(zero_copy_only=False))
        raise PredictionError(
            f"{source}: {len(rows)} null sample_token(s), "
            f"rows {first_items([str(r) for r in rows])}"
        )
    tokens = np.asarray(tok.to_pylist(), dtype=object)
    uniq, first, counts = np.unique(tokens, return_index=True, return_counts=True)
    dup = np.argsort(first[counts > 1])
    if len(dup):
        items = [
            f"{t} ({c} rows)"
            for t, c in zip(uniq[counts > 1][dup], counts[counts > 1][dup], strict=True)
        ]
        raise PredictionError(
            f"{source}: {len(items)} duplicated sample_token(s): {first_items(items)}"
        )
    traj = table.column("traj").cast(pa.list_(pa.float64()), safe=False).combine_chunks()
    lengths = pc.list_value_length(traj).fill_null(-1).to_numpy(zero_copy_only=False)
    values = traj.flatten()
    parents = pc.list_parent_indices(traj).to_numpy(zero_copy_only=False)
    flat = values.to_numpy(zero_copy_only=False)
    checks = (  # (what, offending rows, detail of a row) in the order reported
        ("traj is null", traj.is_null().to_numpy(zero_copy_only=False), None),
        (f"traj is not {2 * STEPS} numbers", lengths != 2 * STEPS, lambda r: f"{lengths[r]}"),
        (
            "traj holds null values",
            np.isin(
                np.arange(len(tokens)), parents[values.is_null().to_numpy(zero_copy_only=False)]
            ),
            None,
        ),
        (
            "traj holds NaN or inf",
            np.isin(np.arange(len(tokens)), parents[~np.isfinite(flat)]),
            None,
        ),
        (
            f"traj holds a value beyond +-{MAX_ABS:g} m",
            np.isin(np.arange(len(tokens)), parents[np.abs(flat) > MAX_ABS]),
            None,
        ),
    )
    for what, bad, detail in checks:
        rows = np.flatnonzero(bad)
        if len(rows):
            items = [f"{tokens[r]} ({detail(r)})" if detail else tokens[r] for r in rows]
            raise PredictionError(
                f"{source}: {len(rows)} sample(s) where {what}: {first_items(items)}"
            )
    return dict(zip(tokens.tolist(), flat.reshape(len(tokens), STEPS, 2), strict=True))


def read_predictions(path: str | Path) -> dict[str, np.ndarray]:
    """``sample_token -> (6, 2)`` float64 from a predictions parquet file (see the module
    docstring).

    Raises:
        PredictionError: not a parquet file, a missing or mistyped column, or a row that breaks a
            rule (null, duplicated token, not 12 finite numbers), naming the first offending tokens.
        FileNotFoundError: ``path`` does not exist.
    """
    return _table_predictions(_read_table(path), str(path))


def check_predictions(predictions: dict[str, Any]) -> dict[str, np.ndarray]:
    """A ``token -> (6, 2) or (12,)`` dict checked by the rules of a predictions file (as
    `read_predictions` checks a file)."""
    bad_keys = [repr(k) for k in predictions if not isinstance(k, str)]
    if bad_keys:
        raise PredictionError(
            f"predictions: {len(bad_keys)} key(s) not a string sample token: "
            f"{first_items(bad_keys)}"
        )
    rows, bad = [], []
    for token, traj in predictions.items():
        try:
            arr = np.asarray(traj, dtype=np.float64)
        except (TypeError, ValueError):
            arr = None
        if arr is None or arr.shape not in ((STEPS, 2), (2 * STEPS,)):
            bad.append(f"{token} ({'not numbers' if arr is None else arr.shape})")
        else:
            rows.append(arr.reshape(-1))
    if bad:
        raise PredictionError(
            f"predictions: {len(bad)} sample(s) where traj is not ({STEPS}, 2) numbers: "
            f"{first_items(bad)}"
        )
    table = pa.table(
        {
            "sample_token": pa.array(list(predictions), pa.string()),
            "traj": pa.array(rows, pa.list_(pa.float64())),
        }
    )
    return _table_predictions(table, "predictions")


def write_predictions(path: str | Path, predictions: dict[str, np.ndarray]) -> Path:
    """Write ``sample_token -> (6, 2)`` trajectories as a predictions parquet file."""
    tokens = sorted(predictions)
    table = pa.table(
        {
            "sample_token": pa.array(tokens, pa.string()),
            "traj": pa.array(
                [np.asarray(predictions[t], np.float64).reshape(-1).tolist() for t in tokens],
                pa.list_(pa.float64()),
            ),
        }
    )
    pq.write_table(table, path)
    return Path(path)
