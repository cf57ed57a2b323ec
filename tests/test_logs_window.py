"""A build worker opens only the scenes of its work unit (`riskprep.sources.base.LogsWindow`), so
that its memory does not grow with the logs: the row-range reader against a slice of the whole
table, a window's samples against the same samples of the whole logs (every stored byte), the row
groups a window decodes, and logs of one row group per table (older extractions) built whole."""

from __future__ import annotations

import json
import shutil

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest
from conftest import SPECS, build_request, shard_digests

from riskprep.build import build_cache
from riskprep.codebook import fit_codebook
from riskprep.parquet import read_rows
from riskprep.sample import SamplePipeline
from riskprep.sources import base, open_logs
from riskprep.sources.nuscenes import NuScenesSource
from riskprep.spec import load_spec


@pytest.mark.parametrize("group", [64, 1000, 7])
def test_read_rows_is_the_slice_of_the_whole_table(tmp_path, group):
    path = tmp_path / "t.parquet"
    table = pa.table({"a": np.arange(1000), "s": [f"row{i}" for i in range(1000)]})
    pq.write_table(table, path, row_group_size=group)
    rng = np.random.default_rng(0)
    ranges = [(0, 0), (0, 1000), (999, 1000), (1000, 1000), (63, 65), (64, 128)]
    ranges += [tuple(sorted(int(x) for x in rng.integers(0, 1001, 2))) for _ in range(200)]
    for start, stop in ranges:
        assert read_rows(path, start, stop).equals(table.slice(start, stop - start)), (start, stop)
    with pytest.raises(IndexError, match="rows 10:1001 outside 0:1000"):
        read_rows(path, 10, 1001)


@pytest.fixture(scope="module")
def small_groups(synth_dataroot, tmp_path_factory):
    """The default synthetic town's logs written in row groups of 64 rows."""
    out = tmp_path_factory.mktemp("small_groups") / "logs"
    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(base, "ROW_GROUP_ROWS", 64)
        NuScenesSource(synth_dataroot[0], "v1.0-trainval").extract(out, progress=False)
        assert open_logs(out).windowed
    return out


def _stored_equal(a, b) -> None:
    (arrays_a, meta_a), (arrays_b, meta_b) = a, b
    assert meta_a == meta_b
    assert arrays_a.keys() == arrays_b.keys()
    for name in arrays_a:
        assert arrays_a[name].dtype == arrays_b[name].dtype, name
        assert arrays_a[name].tobytes() == arrays_b[name].tobytes(), name


def _unit_rows(logs) -> list[np.ndarray]:
    """Rows of work units: the first, one inside, the last, and one whose samples lie in scenes
    far apart (as in a unit that holds the last train samples and the first val ones, when the
    splits interleave)."""
    n = len(logs.sample_tokens)
    in_scene = [np.flatnonzero(logs.sample_scene == k) for k in (1, 5)]
    apart = np.concatenate([in_scene[0][-8:], in_scene[1][:8]])
    return [np.arange(0, 16), np.arange(30, 46), np.arange(n - 16, n), apart]


def test_a_window_holds_whole_scenes_and_stores_the_same_bytes(small_groups, monkeypatch):
    logs = open_logs(small_groups)
    spec = load_spec(SPECS / "mini.toml")
    codebook = fit_codebook(logs, spec)
    whole = SamplePipeline(logs, spec, codebook)
    decoded: list[tuple[int, list[int]]] = []
    read_groups = pq.ParquetFile.read_row_groups

    def record(self, groups, *args, **kw):
        decoded.append((self.metadata.num_rows, list(groups)))
        return read_groups(self, groups, *args, **kw)

    monkeypatch.setattr(pq.ParquetFile, "read_row_groups", record)
    runs_seen = set()
    for rows in _unit_rows(logs):
        window = logs.window(rows)
        runs_seen.add(len(window.scenes))
        scenes = np.unique(logs.sample_scene[rows])
        held = np.concatenate([np.arange(a, b) for a, b in window.samples])
        # exactly the whole scenes of the unit's samples, in table order
        assert np.array_equal(held, np.flatnonzero(np.isin(logs.sample_scene, scenes)))
        assert np.array_equal(np.concatenate([np.arange(a, b) for a, b in window.scenes]), scenes)
        boxes = np.concatenate([np.arange(a, b) for a, b in window.boxes])
        assert np.array_equal(
            boxes, np.concatenate([np.arange(logs.box_start[r], logs.box_end[r]) for r in held])
        )
        decoded.clear()
        part = open_logs(small_groups, window)
        for name, picked in (("samples", held), ("boxes", boxes)):
            want = getattr(logs, name).take(picked)
            got = getattr(part, name)
            assert json.dumps(got.to_pydict()) == json.dumps(want.to_pydict()), name  # NaN too
        # only the row groups (64 rows each) that hold the window's boxes were decoded
        box_groups = sorted(g for n, gs in decoded if n == len(logs.box_xyz) for g in gs)
        assert box_groups == sorted({int(b) // 64 for b in boxes})
        local = window.local(held)
        assert np.array_equal(local, np.arange(len(held)))
        windowed = SamplePipeline(part, spec, codebook)
        checked = np.unique(
            np.r_[rows, [a for a, _ in window.samples], [b - 1 for _, b in window.samples]]
        )
        for row in checked:  # the unit's samples and each run's first and last one
            _stored_equal(whole.stored(int(row)), windowed.stored(int(window.local([row])[0])))
    assert runs_seen == {1, 2}  # the boundary unit's scenes are two runs


def test_logs_of_one_row_group_per_table_are_opened_whole_with_a_note(
    toy_logs_dir, toy_cache, tmp_path, monkeypatch, capsys
):
    copy = tmp_path / "logs"
    shutil.copytree(toy_logs_dir, copy)
    monkeypatch.setattr(base, "ROW_GROUP_ROWS", 16)  # the toy tables' one group is now too large
    assert not open_logs(copy).windowed
    built = build_cache(build_request(SPECS / "mini.toml", copy, tmp_path / "out", workers=1))
    assert "every worker opens the whole logs" in capsys.readouterr().err
    assert shard_digests(built.cache) == shard_digests(toy_cache)
