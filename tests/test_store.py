"""The risk cache: round trip, determinism, resume after SIGKILL, corruption, locking, streaming."""

from __future__ import annotations

import ast
import json
import os
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from conftest import ROOT
from conftest import build_request as _request
from conftest import shard_digests as _digests

from riskprep import RiskCache
from riskprep.build import build_cache
from riskprep.codebook import load_codebook
from riskprep.errors import CacheError
from riskprep.sample import SamplePipeline
from riskprep.spec import load_spec
from riskprep.store.layout import LOCK, MANIFEST_DIGEST, manifest_digest


def test_round_trip_equals_direct_computation(built, toy, spec4):
    cache = RiskCache(built.cache)
    assert len(cache) == 84 and built.shards == 21 and built.built == 21
    assert cache.manifest["counts"]["per_split"] == {"train": 60, "val": 24}
    # rows run split by split: the 60 train samples first
    assert (
        list(cache.columns["split"][:60]) == ["train"] * 60 and cache.columns["split"][60] == "val"
    )
    spec = load_spec(spec4)
    codebook = load_codebook(Path(built.cache) / "codebook.json")
    assert codebook.hash == cache.manifest["codebook"]["hash"]
    pipeline = SamplePipeline(toy, spec, codebook)
    for row in (0, 37, 61, 83):
        expected, meta = pipeline.stored(toy.sample_row[cache.columns["token"][row]])
        got = cache[row]
        assert set(got) == set(expected)
        for name in expected:
            np.testing.assert_array_equal(got[name], expected[name], err_msg=name)
        assert meta["command"] == cache.columns["command"][row]
    assert cache[0]["risk_hist"].dtype == np.uint8
    np.testing.assert_array_equal(
        cache.read_shard(15)["ego_fut"], np.stack([cache[r]["ego_fut"] for r in range(60, 64)])
    )
    assert set(cache.select(split="val")) == set(range(60, 84))
    # scene-straight has 14, scene-still none
    assert len(cache.select(full_future=True)) == 3 * 14 + 14
    cache.verify()


def test_zarr_reads_the_shards_like_its_own(built):
    import zarr

    group = zarr.open_group(str(Path(built.cache) / "arrays.zarr"), mode="r")
    cache = RiskCache(built.cache)
    for name in ("risk_hist", "ego_fut", "flow", "command", "fut_boxes_class"):
        np.testing.assert_array_equal(
            group[name][10:30], np.stack([cache[r][name] for r in range(10, 30)])
        )
    assert group["risk_hist"].shape[0] == len(cache) == 84


def test_read_rows_equals_per_sample_reads(built):
    cache = RiskCache(built.cache)
    rows = np.array([0, 3, 31, 32, 70, 83])  # across shards, the partial last one included
    data = cache.read_rows(rows, ("cand_coll", "ego_fut"))
    assert set(data) == {"cand_coll", "ego_fut"}
    for name, value in data.items():
        np.testing.assert_array_equal(value, np.stack([cache[int(r)][name] for r in rows]))
    fresh = RiskCache(built.cache)  # whole-shard read first: its index comes from the same bytes
    np.testing.assert_array_equal(
        fresh.read_shard(2)["flow"][1], cache[2 * cache.spec.store.shard_size + 1]["flow"]
    )
    with pytest.raises(KeyError, match="not among the opened"):
        RiskCache(built.cache, ("ego_fut",)).read_shard(0, ("flow",))


def test_a_reader_keeps_at_most_max_open_files_open_and_reads_the_same(built, monkeypatch):
    from riskprep.store import reader

    want = RiskCache(built.cache).read_rows(np.arange(84))
    monkeypatch.setattr(reader, "MAX_OPEN_FILES", 3)
    cache = RiskCache(built.cache)
    before = len(os.listdir("/proc/self/fd"))
    for row in [*range(84), *range(83, -1, -7)]:  # every shard file, then back again
        for name, value in cache[row].items():
            np.testing.assert_array_equal(value, want[name][row], err_msg=name)
        assert len(cache.reader._fds) <= 3
        assert len(os.listdir("/proc/self/fd")) <= before + 3


def test_zarr_reads_a_partial_last_shard(spec4, toy_logs_dir, tmp_path):
    import zarr

    spec8 = tmp_path / "tiny8.toml"
    spec8.write_text(
        spec4.read_text().replace("shard_size = 4", "shard_size = 8").replace('"tiny4"', '"tiny8"')
    )
    summary = build_cache(_request(spec8, toy_logs_dir, tmp_path, workers=1))
    assert summary.shards == 11  # 10 x 8 + 4
    group = zarr.open_group(str(Path(summary.cache) / "arrays.zarr"), mode="r")
    cache = RiskCache(summary.cache)
    for name in ("occ", "candidates", "ego_fut_mask"):
        np.testing.assert_array_equal(
            group[name][76:84], np.stack([cache[r][name] for r in range(76, 84)])
        )


def test_rebuild_is_byte_identical_and_resume_skips_everything(
    built, spec4, toy_logs_dir, tmp_path
):
    again = build_cache(_request(spec4, toy_logs_dir, tmp_path, workers=1))
    assert _digests(again.cache) == _digests(built.cache)
    for name in ("index.parquet", "codebook.json"):
        assert (Path(again.cache) / name).read_bytes() == (Path(built.cache) / name).read_bytes()
    a, b = (json.loads((Path(c) / "manifest.json").read_text()) for c in (again.cache, built.cache))
    assert a == b
    resumed = build_cache(_request(spec4, toy_logs_dir, tmp_path, workers=1))
    assert (
        resumed.built == 0
        and resumed.skipped == 21
        and _digests(resumed.cache) == _digests(built.cache)
    )


@pytest.mark.slow
def test_dask_backend_writes_the_same_bytes(built, spec4, toy_logs_dir, tmp_path):
    summary = build_cache(_request(spec4, toy_logs_dir, tmp_path, workers=2, backend="dask"))
    assert summary.built == 21 and _digests(summary.cache) == _digests(built.cache)


def test_fsspec_url_root(built, spec4, toy_logs_dir, tmp_path):
    summary = build_cache(_request(spec4, toy_logs_dir, f"file://{tmp_path}", workers=1))
    assert summary.cache.startswith("file://")
    cache = RiskCache(summary.cache)
    np.testing.assert_array_equal(cache[10]["risk_hist"], RiskCache(built.cache)[10]["risk_hist"])
    assert _digests(str(tmp_path / Path(built.cache).name)) == _digests(built.cache)


BUILD_SCRIPT = """
import sys
from pathlib import Path
from riskprep.build import BuildRequest, build_cache
build_cache(BuildRequest(spec_path=Path(sys.argv[1]), dataroot=None, version="toy", out=sys.argv[2],
                         logs=Path(sys.argv[3]), workers=1, progress=False))
"""


@pytest.mark.slow
def test_sigkill_mid_build_then_resume_matches_a_clean_build(built, spec4, toy_logs_dir, tmp_path):
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    proc = subprocess.Popen(
        [sys.executable, "-c", BUILD_SCRIPT, str(spec4), str(tmp_path), str(toy_logs_dir)],
        env=env,
        start_new_session=True,
        stdout=subprocess.DEVNULL,
        stderr=subprocess.PIPE,
    )
    units = tmp_path / Path(built.cache).name / "units"
    deadline = time.time() + 120
    while time.time() < deadline and (not units.exists() or len(list(units.glob("*.json"))) < 4):
        time.sleep(0.05)
    os.killpg(proc.pid, signal.SIGKILL)
    proc.wait()
    done = len(list(units.glob("*.json")))
    assert 4 <= done < 21, f"killed after {done} units"
    assert (units.parent / LOCK).exists()  # the killed builder left its lock behind
    with pytest.raises(CacheError, match="no manifest.json"):
        RiskCache(units.parent)
    resumed = build_cache(_request(spec4, toy_logs_dir, tmp_path, workers=2))
    # a unit may die while recording
    assert resumed.skipped >= done - 1 and resumed.built == 21 - resumed.skipped
    assert _digests(resumed.cache) == _digests(built.cache)
    RiskCache(resumed.cache).verify()


def test_truncated_or_altered_shard_is_named(built, tmp_path):
    import shutil

    copy = tmp_path / "copy"
    shutil.copytree(built.cache, copy)
    victim = copy / "arrays.zarr" / "risk_hist" / "c" / "3" / "0" / "0" / "0" / "0"
    data = victim.read_bytes()
    victim.write_bytes(data[: len(data) // 2])
    cache = RiskCache(copy)
    with pytest.raises(
        CacheError, match=r"shard 3 file arrays.zarr/risk_hist/c/3/0/0/0/0 is corrupted"
    ):
        cache.verify()
    with pytest.raises(
        CacheError, match=r"risk_hist/c/3/0/0/0/0: shard 3 of 'risk_hist' is truncated"
    ):
        cache[13]
    from riskworld_model.data import RiskCacheDataset

    with pytest.raises(CacheError, match="shard 3"):
        RiskCacheDataset(copy)[13]
    # flip bytes inside a chunk of another shard: verify names it even if the bytes still decode
    other = copy / "arrays.zarr" / "occ" / "c" / "5" / "0" / "0" / "0"
    raw = bytearray(other.read_bytes())
    raw[20] ^= 0xFF
    other.write_bytes(bytes(raw))
    victim.write_bytes(data)  # repair the first one
    with pytest.raises(CacheError, match=r"shard 5 file arrays.zarr/occ/c/5/0/0/0 is corrupted"):
        RiskCache(copy).verify()


def test_manifest_from_another_schema_or_spec_is_refused(built, tmp_path):
    import shutil

    copy = tmp_path / "copy"
    shutil.copytree(built.cache, copy)
    path = copy / "manifest.json"
    m = json.loads(path.read_text())
    v = m["schema_version"]
    path.write_text(json.dumps({**m, "schema_version": v + 1}))
    with pytest.raises(CacheError, match=f"schema version {v + 1} != {v}"):
        RiskCache(copy)
    m["spec"]["motion"]["eps"] = 0.5
    path.write_text(json.dumps(m))
    with pytest.raises(CacheError, match="manifest.json: edited or corrupted"):
        RiskCache(copy)
    path.write_text(json.dumps({**m, MANIFEST_DIGEST: manifest_digest(m)}))  # an edit that re-signs
    with pytest.raises(CacheError, match="stored spec does not match its hash"):
        RiskCache(copy)


def test_a_second_builder_refuses_and_a_dead_ones_lock_is_taken_over(
    built, spec4, toy_logs_dir, tmp_path
):
    import shutil

    shutil.copytree(built.cache, tmp_path / Path(built.cache).name)
    lock = tmp_path / Path(built.cache).name / LOCK
    holder = subprocess.Popen(["sleep", "60"])
    try:
        lock.write_text(json.dumps({"host": socket.gethostname(), "pid": holder.pid}))
        with pytest.raises(
            CacheError, match=f"another build of this cache is running .*pid {holder.pid}"
        ):
            build_cache(_request(spec4, toy_logs_dir, tmp_path, workers=1))
    finally:
        holder.kill()
        holder.wait()
    # stale now: taken over
    summary = build_cache(_request(spec4, toy_logs_dir, tmp_path, workers=1))
    assert summary.skipped == 21 and not lock.exists()


def _stream_rows(cache, ranks, workers, epoch, seed=0):
    import torch

    from riskworld_model.data import StreamingRiskDataset, collate

    seen = []
    for rank in range(ranks):
        os.environ["RANK"], os.environ["WORLD_SIZE"] = str(rank), str(ranks)
        try:
            ds = StreamingRiskDataset(cache, fields=("command",), buffer_size=8, seed=seed)
            ds.set_epoch(epoch)
            loader = torch.utils.data.DataLoader(
                ds, batch_size=5, num_workers=workers, collate_fn=collate
            )
            seen.append([int(r) for b in loader for r in b["row"]])
        finally:
            del os.environ["RANK"], os.environ["WORLD_SIZE"]
    return seen


def test_streaming_sees_every_sample_exactly_once_over_workers_and_ranks(built):
    per_rank = _stream_rows(built.cache, ranks=2, workers=2, epoch=0)
    rows = [r for rank in per_rank for r in rank]
    assert sorted(rows) == list(range(84))
    assert all(len(r) > 0 for r in per_rank)
    again = _stream_rows(built.cache, ranks=2, workers=2, epoch=0)
    assert again == per_rank  # deterministic per seed and epoch
    other = _stream_rows(built.cache, ranks=2, workers=2, epoch=1)
    assert other != per_rank and sorted(r for rank in other for r in rank) == list(range(84))


def test_split_filter_and_batch_dequantization(built):
    import torch

    from riskworld_model.data import RiskCacheDataset, StreamingRiskDataset, collate

    ds = RiskCacheDataset(
        built.cache, fields=("risk_hist", "flow", "command", "ego_fut"), split="val"
    )
    assert len(ds) == 24
    batch = collate([ds[i] for i in range(4)])
    assert batch["risk_hist"].dtype == torch.uint8 and batch["flow"].dtype == torch.float16
    moved = batch.to("cpu")
    np.testing.assert_allclose(
        moved["risk_hist"].numpy(), batch["risk_hist"].numpy() / 255.0, rtol=1e-6
    )
    assert moved["flow"].dtype == torch.float32 and moved["command"].dtype == torch.int64
    assert torch.equal(moved["flow"], batch["flow"].float()) and torch.equal(
        moved["command"], batch["command"].long()
    )
    assert moved["ego_fut"].dtype == torch.float64
    # the DataLoader's batched path decodes straight into the batch
    fast = ds.__getitems__([0, 3, 5])
    slow = collate([ds[0], ds[3], ds[5]])
    assert set(fast.data) == set(slow.data) and collate(fast) is fast
    for name in slow.data:
        assert torch.equal(fast[name], slow[name]), name
    stream = StreamingRiskDataset(built.cache, fields=("command",), split="val", shuffle=False)
    assert [int(s["row"]) for s in stream] == list(range(60, 84))
    with pytest.raises(ValueError, match="no samples"):
        RiskCacheDataset(built.cache, split="test")
    with pytest.raises(CacheError, match="no array 'nope'"):
        RiskCacheDataset(built.cache, fields=("nope",))


READER_ONLY = """
import sys
from riskprep import RiskCache
import riskprep.schema
import riskprep.store.reader
assert RiskCache is riskprep.store.reader.RiskCache
writing = ("riskprep.store.writer", "riskprep.build", "riskprep.raster.quantize", "numba", "torch")
print(sorted(m for m in writing if m in sys.modules))
"""


def test_the_reading_side_imports_nothing_of_the_writing_side():
    # no import of the writer anywhere in the reading modules, also not inside a function
    for path in ("store/layout.py", "store/reader.py", "store/__init__.py", "schema.py"):
        tree = ast.parse((ROOT / "riskprep" / path).read_text())
        imported = {n.module for n in ast.walk(tree) if isinstance(n, ast.ImportFrom)} | {
            a.name for n in ast.walk(tree) if isinstance(n, ast.Import) for a in n.names
        }
        assert not imported & {"riskprep.store.writer", "riskprep.build"}, path
        # the array contract knows nothing of the writer's kernels
        assert not [m for m in imported if m and m.startswith("riskprep.raster")], path
    # and a fresh process that opens caches loads neither the writer nor the builder, nor does
    # the dataset library other projects import (torch, but no numba, no writer)
    for script in (READER_ONLY, DATASETS_ONLY):
        out = subprocess.run(
            [sys.executable, "-c", script],
            env={**os.environ, "PYTHONPATH": str(ROOT)},
            capture_output=True,
            text=True,
            check=True,
        ).stdout
        assert out.strip() == "[]", (script, out)


DATASETS_ONLY = """
import sys
import riskworld_model.data
writing = ("riskprep.store.writer", "riskprep.build", "riskprep.raster.quantize", "numba")
print(sorted(m for m in writing if m in sys.modules))
"""


def test_quantization_rounds_half_up_and_clips():
    from riskprep.raster.quantize import quantize

    x = np.array([-0.1, 0.0, 0.5 / 255, 1.49 / 255, 1.5 / 255, 0.999, 1.0, 1.2], dtype=np.float32)
    np.testing.assert_array_equal(quantize(x, "uint8", 1 / 255), [0, 0, 1, 1, 2, 255, 255, 255])
    rng = np.random.default_rng(0).random((3, 7, 9)).astype(np.float32)
    assert np.abs(quantize(rng, "uint8", 1 / 255) / 255.0 - rng).max() <= 0.5 / 255 + 1e-7
    np.testing.assert_array_equal(
        quantize(np.array([1.7, -2.2]), "float16", None), np.array([1.7, -2.2], np.float16)
    )
