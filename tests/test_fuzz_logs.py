"""Corrupted canonical logs: `open_logs` raises a `LogsError` naming the file and the first bad
token."""

from __future__ import annotations

import math
import shutil
import tempfile
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from riskprep.parquet import read_table
from riskprep.sources import LogsError, open_logs
from riskprep.sources.base import GROUPS, TABLES

Tables = dict[str, pa.Table]


@pytest.fixture(scope="module")
def toy_tables(toy_logs_dir) -> Tables:
    return {name: read_table(toy_logs_dir / f"{name}.parquet") for name in TABLES}


def _write(tables: Tables, logs_dir: Path, out: Path) -> Path:
    """Write ``tables`` with the logs.json of ``logs_dir`` into the folder ``out``."""
    shutil.copy(logs_dir / "logs.json", out / "logs.json")
    for name, table in tables.items():
        pq.write_table(table, out / f"{name}.parquet")
    return out


def _open(tables: Tables, logs_dir: Path):
    """Open ``tables`` written into a fresh folder."""
    with tempfile.TemporaryDirectory() as tmp:
        return open_logs(_write(tables, logs_dir, Path(tmp)))


def _set(t: pa.Table, column: str, row: int, value) -> pa.Table:
    """``t`` with ``t[column][row] = value``."""
    values = t.column(column).to_pylist()
    values[row] = value
    i = t.schema.get_field_index(column)
    return t.set_column(i, t.schema.field(i), pa.array(values, t.schema.field(i).type))


def _get(t: pa.Table, column: str, row: int):
    return t.column(column)[row].as_py()


def _filled(tables, rows: int) -> list[str]:
    """The tables with at least ``rows`` rows (the toy logs have no cameras)."""
    return [name for name in TABLES if len(tables[name]) >= rows]


def _row(draw, t: pa.Table, ok=lambda row: True) -> int:
    return draw(st.sampled_from([r for r in range(len(t)) if ok(r)]))


# Each corruption edits one table row (or column) and returns (table, what the message must name).


def duplicated_token(tables, draw):
    name = draw(st.sampled_from(_filled(tables, 2)))
    t = tables[name]
    j = _row(draw, t, lambda r: r > 0)
    token = _get(t, "token", draw(st.integers(0, j - 1)))
    tables[name] = _set(t, "token", j, token)
    return name, token


def dangling_reference(tables, draw):
    name, column = draw(st.sampled_from([("samples", "scene_token"), ("boxes", "sample_token")]))
    j = _row(draw, tables[name])
    tables[name] = _set(tables[name], column, j, draw(st.sampled_from(["", "no-such-token"])))
    return name, _get(tables[name], "token", j)


def unknown_label(tables, draw):
    column = draw(st.sampled_from(["group", "category"]))
    j = _row(draw, tables["boxes"])
    other = [g for g in GROUPS if g != _get(tables["boxes"], "group", j)]
    value = draw(
        st.sampled_from(
            ["alien", "vehicle.ufo", "", "Vehicle.car"] + (other if column == "group" else [])
        )
    )
    tables["boxes"] = _set(tables["boxes"], column, j, value)
    return "boxes", _get(tables["boxes"], "token", j)


VECTORS = [
    ("samples", c)
    for c in ("ego_translation", "ego_rotation", "lidar_translation", "lidar_rotation")
] + [("boxes", c) for c in ("translation", "size", "rotation")]


def non_finite(tables, draw):
    name, column = draw(st.sampled_from(VECTORS))
    j = _row(draw, tables[name])
    v = _get(tables[name], column, j)
    v[draw(st.integers(0, len(v) - 1))] = draw(st.sampled_from([math.nan, math.inf, -math.inf]))
    tables[name] = _set(tables[name], column, j, v)
    return name, _get(tables[name], "token", j)


def bad_quaternion(tables, draw):
    name, column = draw(st.sampled_from([v for v in VECTORS if v[1].endswith("rotation")]))
    j = _row(draw, tables[name])
    scale = draw(st.sampled_from([0.0, 0.5, 0.999, 1.001, 2.0, -3.0]))
    tables[name] = _set(tables[name], column, j, [scale * x for x in _get(tables[name], column, j)])
    return name, _get(tables[name], "token", j)


def bad_size(tables, draw):
    j = _row(draw, tables["boxes"])
    size = _get(tables["boxes"], "size", j)
    size[draw(st.integers(0, 2))] = draw(st.sampled_from([0.0, -0.1, -4.0]))
    tables["boxes"] = _set(tables["boxes"], "size", j, size)
    return "boxes", _get(tables["boxes"], "token", j)


def infinite_velocity(tables, draw):
    j = _row(draw, tables["boxes"])
    tables["boxes"] = _set(
        tables["boxes"], "velocity", j, [draw(st.sampled_from([math.inf, -math.inf])), 0.0, 0.0]
    )
    return "boxes", _get(tables["boxes"], "token", j)


def unordered_timestamp(tables, draw):
    s = tables["samples"]
    j = _row(draw, s, lambda r: _get(s, "index", r) > 0)
    earlier = _get(s, "timestamp", j - 1) - draw(st.sampled_from([0, 1, 500_000]))
    tables["samples"] = _set(s, "timestamp", j, earlier)
    return "samples", _get(s, "token", j)


def wrong_index(tables, draw):
    s = tables["samples"]
    j = _row(draw, s)
    index = _get(s, "index", j)
    tables["samples"] = _set(
        s, "index", j, draw(st.sampled_from([index - 1, index + 1, -1, 10_000]))
    )
    return "samples", _get(s, "token", j)


def foreign_link(tables, draw):
    s = tables["samples"]
    column = draw(st.sampled_from(["prev", "next"]))
    j = _row(draw, s)
    scene = _get(s, "scene_token", j)
    other = _row(draw, s, lambda r: _get(s, "scene_token", r) != scene)
    tables["samples"] = _set(s, column, j, _get(s, "token", other))
    return "samples", _get(s, "token", j)


def boxes_out_of_order(tables, draw):
    b = tables["boxes"]
    last = _get(b, "sample_token", len(b) - 1)
    j = _row(draw, b, lambda r: _get(b, "sample_token", r) != last)
    tables["boxes"] = pa.concat_tables([b.slice(0, j), b.slice(j + 1), b.slice(j, 1)])
    return "boxes", _get(b, "token", j)


def null_value(tables, draw):
    """A null scalar (a null vector cannot be read back at all:
    `test_unreadable_table_names_the_file`)."""
    name = draw(st.sampled_from(_filled(tables, 1)))
    scalars = [
        f.name
        for f in TABLES[name]
        if f.name != "token" and not pa.types.is_fixed_size_list(f.type)
    ]
    column = draw(st.sampled_from(scalars))
    j = _row(draw, tables[name])
    tables[name] = _set(tables[name], column, j, None)
    return name, _get(tables[name], "token", j)


OTHER_TYPE = {
    pa.int8(): pa.int16(),
    pa.int32(): pa.int64(),
    pa.int64(): pa.float64(),
    pa.string(): pa.large_string(),
}


def wrong_column(tables, draw):
    name = draw(st.sampled_from(_filled(tables, 2)))
    t = tables[name]
    column = draw(st.sampled_from(t.column_names))
    how = draw(st.sampled_from(["drop", "retype", "extra"]))
    i = t.schema.get_field_index(column)
    if how == "drop":
        tables[name] = t.remove_column(i)
    elif how == "retype":
        typ = t.schema.field(i).type
        tables[name] = t.set_column(
            i, column, t.column(i).cast(OTHER_TYPE.get(typ, pa.list_(pa.float64())))
        )
    else:
        column = column + "_copy"
        tables[name] = t.append_column(column, t.column(i))
    return name, f"'{column}'"


CORRUPTIONS = [
    duplicated_token,
    dangling_reference,
    unknown_label,
    non_finite,
    bad_quaternion,
    bad_size,
    infinite_velocity,
    unordered_timestamp,
    wrong_index,
    foreign_link,
    boxes_out_of_order,
    null_value,
    wrong_column,
]


@pytest.mark.parametrize("corrupt", CORRUPTIONS, ids=lambda f: f.__name__)
@settings(max_examples=20, deadline=None, derandomize=True)
@given(data=st.data())
def test_corruption_is_a_named_logs_error(toy_tables, toy_logs_dir, corrupt, data):
    tables = dict(toy_tables)
    name, named = corrupt(tables, data.draw)
    with tempfile.TemporaryDirectory() as tmp, pytest.raises(LogsError) as err:
        open_logs(_write(tables, toy_logs_dir, Path(tmp)))
    msg = str(err.value)
    assert msg.startswith(f"{Path(tmp) / name}.parquet: ") and named in msg, msg
    if not named.startswith("'"):  # a row corruption: exactly that row is counted
        assert "(1 row(s), token(s) " in msg, msg


@settings(max_examples=20, deadline=None, derandomize=True)
@given(data=st.data())
def test_legal_values_open(toy_tables, toy_logs_dir, data):
    """NaN (unknown) velocities and quaternions within rounding of unit length are not
    corruption."""
    b = toy_tables["boxes"]
    j = _row(data.draw, b)
    rotation = [
        x * (1 + data.draw(st.sampled_from([-1e-9, 0.0, 1e-9]))) for x in _get(b, "rotation", j)
    ]
    tables = {
        **toy_tables,
        "boxes": _set(_set(b, "velocity", j, [math.nan] * 3), "rotation", j, rotation),
    }
    logs = _open(tables, toy_logs_dir)
    assert np.isnan(logs.box_vel[j]).all() and len(logs.box_vel) == len(b)


def test_untouched_round_trip_opens_with_the_same_views(toy, toy_tables, toy_logs_dir):
    logs = _open(dict(toy_tables), toy_logs_dir)
    for attr in (
        "sample_scene",
        "sample_index",
        "prev_row",
        "next_row",
        "box_start",
        "box_end",
        "box_group",
        "box_category",
        "box_axis",
    ):
        np.testing.assert_array_equal(getattr(logs, attr), getattr(toy, attr), err_msg=attr)


def test_message_lists_five_tokens_and_the_count(toy_tables, toy_logs_dir):
    b = toy_tables["boxes"]
    for j in range(7):
        b = _set(b, "group", j, "alien")
    with pytest.raises(LogsError) as err:
        _open({**toy_tables, "boxes": b}, toy_logs_dir)
    msg, tokens = str(err.value), b.column("token").to_pylist()
    assert f"(7 row(s), token(s) {', '.join(tokens[:5])}, ...)" in msg, msg


@pytest.mark.parametrize("damage", ["truncated", "null_vector"])
def test_unreadable_table_names_the_file(toy_tables, toy_logs_dir, tmp_path, damage):
    """pyarrow cannot read a null fixed-size list back, nor a truncated file: the error names the
    file."""
    tables = dict(toy_tables)
    if damage == "null_vector":
        tables["samples"] = _set(tables["samples"], "ego_translation", 3, None)
    _write(tables, toy_logs_dir, tmp_path)
    if damage == "truncated":
        path = tmp_path / "boxes.parquet"
        path.write_bytes(path.read_bytes()[:-100])
    with pytest.raises(LogsError, match=r"(samples|boxes)\.parquet: not a readable parquet table"):
        open_logs(tmp_path)
