"""The default loader: what `RiskCacheDataset` reads by default, and that the fast read path (runs
of chunks per read, one zstd context, pooled shared-memory batches in DataLoader workers) returns
the stored values: checked against zarr's own reading of the shard files, an independent
decoder."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch

from riskprep.errors import CacheError, InputError
from riskprep.schema import sample_arrays
from riskprep.store import reader as reader_module
from riskprep.store.reader import ZSTD, RiskCache
from riskworld_model import data as data_module
from riskworld_model.data import (
    ALL,
    DEFAULT_FIELDS,
    RiskCacheDataset,
    StreamingRiskDataset,
    collate,
)
from riskworld_model.evaluate import EVAL_FIELDS
from riskworld_model.stages import INPUTS, stage_table

GT_ONLY = {"ego_fut", "fut_boxes", "fut_boxes_mask", "fut_boxes_class"}
"""The stored arrays no loss and no evaluation pass reads (riskprep.metrics reads them itself)."""


def _zarr(cache: str) -> dict[str, np.ndarray]:
    """Every array of the cache as zarr reads it (whole, once: zarr's per-read cost is ms)."""
    import zarr

    group = zarr.open_group(str(Path(cache) / "arrays.zarr"), mode="r")
    return {name: group[name][:] for name in group.array_keys()}


def _assert_rows(got: dict, group: dict[str, np.ndarray], rows, names) -> None:
    """``got[name][i]`` equals zarr's ``group[name][rows[i]]`` for every name."""
    for name in names:
        want = group[name][np.asarray(rows, dtype=np.int64)]
        value = got[name]
        value = value.numpy() if isinstance(value, torch.Tensor) else np.asarray(value)
        np.testing.assert_array_equal(value, want, err_msg=name)


def test_default_fields_are_the_network_inputs_every_stage_and_the_evaluator(toy_cache):
    need = set(INPUTS) | set(EVAL_FIELDS)
    for pri_bce in (False, True):
        for stage in stage_table(pri_bce).values():
            need |= set(stage.reads)
            assert set(INPUTS + stage.reads) <= set(DEFAULT_FIELDS), stage.name
    assert set(DEFAULT_FIELDS) == need and len(DEFAULT_FIELDS) == len(need)
    stored = sample_arrays(RiskCache(toy_cache).spec)
    assert set(stored) - set(DEFAULT_FIELDS) == GT_ONLY


def test_the_default_dataset_reads_exactly_the_default_arrays_with_their_stored_values(built):
    group = _zarr(built.cache)
    ds = RiskCacheDataset(built.cache)
    stored = sample_arrays(RiskCache(built.cache).spec)
    assert list(ds.cache.arrays) == [n for n in stored if n in DEFAULT_FIELDS]  # storage order
    reference = RiskCache(built.cache)
    for i in (0, 13, 83):
        item = ds[i]
        assert set(item) == set(DEFAULT_FIELDS) | {"row", "token"} and int(item["row"]) == i
        assert item["token"] == reference.columns["token"][i] and isinstance(item["token"], str)
        _assert_rows(
            {k: v[None] for k, v in item.items() if k not in ("row", "token")},
            group,
            [i],
            ds.cache.arrays,
        )
        for name in ds.cache.arrays:
            np.testing.assert_array_equal(item[name], reference[i][name], err_msg=name)
    # a batch: a run within a shard, a jump back, a repeated row, rows of other shards
    rows = [5, 6, 7, 8, 2, 2, 40, 83, 0]
    batch = ds.__getitems__(rows)
    assert set(batch.data) == set(DEFAULT_FIELDS) | {"row"}
    assert batch["row"].tolist() == rows
    _assert_rows(batch.data, group, rows, ds.cache.arrays)
    # the batch names its samples, in its order, and keeps them on the device and through collate
    tokens = reference.columns["token"][rows].tolist()
    assert batch.tokens == tokens == batch.to("cpu").tokens
    assert collate([ds[i] for i in rows]).tokens == tokens


def test_fields_all_an_explicit_tuple_and_the_errors(built):
    stored = list(sample_arrays(RiskCache(built.cache).spec))
    group = _zarr(built.cache)
    every = RiskCacheDataset(built.cache, fields=ALL)
    assert list(every.cache.arrays) == stored
    batch = every.__getitems__([3, 4, 70])
    assert set(batch.data) == set(stored) | {"row"}
    _assert_rows(batch.data, group, [3, 4, 70], stored)
    streamed = StreamingRiskDataset(built.cache, fields="all", shuffle=False)
    assert list(streamed.cache.arrays) == stored
    first = next(iter(streamed))
    _assert_rows(
        {k: v[None] for k, v in first.items() if k not in ("row", "token")}, group, [0], stored
    )
    assert list(StreamingRiskDataset(built.cache).cache.arrays) == list(
        RiskCacheDataset(built.cache).cache.arrays
    )
    two = RiskCacheDataset(built.cache, fields=("ego_fut", "occ"))
    assert list(two.cache.arrays) == ["ego_fut", "occ"] and set(two[1]) == {
        "ego_fut",
        "occ",
        "row",
        "token",
    }
    with pytest.raises(CacheError, match="no array 'nope'"):
        RiskCacheDataset(built.cache, fields=("occ", "nope"))
    with pytest.raises(InputError, match="fields='occ'"):
        RiskCacheDataset(built.cache, fields="occ")


def test_the_default_is_intersected_with_the_stored_arrays(built, monkeypatch):
    monkeypatch.setattr(data_module, "DEFAULT_FIELDS", ("not_stored", "occ", "command"))
    ds = RiskCacheDataset(built.cache)
    assert list(ds.cache.arrays) == ["command", "occ"]  # storage order, the unknown one skipped
    assert set(ds[0]) == {"command", "occ", "row", "token"}


def test_read_into_equals_zarr_for_runs_repeats_and_the_partial_last_shard(toy_cache):
    cache = RiskCache(toy_cache)
    group = _zarr(toy_cache)
    n = len(cache)
    assert n % cache.spec.store.shard_size  # the last shard is partial (index slots left EMPTY)
    rows = np.array([n - 1, n - 2, n - 3, 0, 1, 2, 15, 16, 17, 17, 40, n - 1])
    out = {
        name: np.full((len(rows), *a.shape), 7, dtype=a.dtype) for name, a in cache.arrays.items()
    }
    cache.read_into(rows, out)
    _assert_rows(out, group, rows, cache.arrays)
    with pytest.raises(IndexError, match=f"row {n} out of range"):
        cache.read_into(np.array([0, n]), {"occ": np.empty((2, *cache.arrays["occ"].shape), "u1")})
    with pytest.raises(ValueError, match="C-contiguous"):
        shape = cache.arrays["occ"].shape
        cache.reader.read_into("occ", np.array([0]), np.empty((1, *shape, 2), "u1")[..., 0])


def test_the_numcodecs_fallback_decodes_the_same(toy_cache, monkeypatch):
    assert ZSTD.fast  # the ctypes path is the one in use here
    cache = RiskCache(toy_cache)
    rows = np.array([3, 4, 5, 30])
    fast = {n: np.empty((len(rows), *a.shape), a.dtype) for n, a in cache.arrays.items()}
    cache.read_into(rows, fast)
    monkeypatch.setattr(ZSTD, "_lib", None)
    assert not ZSTD.fast
    slow = {n: np.empty_like(v) for n, v in fast.items()}
    RiskCache(toy_cache).read_into(rows, slow)
    for name in fast:
        np.testing.assert_array_equal(fast[name], slow[name], err_msg=name)


def test_a_frame_of_another_size_is_an_error():
    from numcodecs import Zstd

    frame = memoryview(Zstd().encode(np.arange(10, dtype=np.uint8)))
    ZSTD.decode_into(frame, out := np.empty(10, np.uint8))
    np.testing.assert_array_equal(out, np.arange(10))
    for size in (9, 11):
        with pytest.raises(ValueError, match="zstd"):
            ZSTD.decode_into(frame, np.empty(size, np.uint8))
    with pytest.raises(ValueError, match="zstd"):
        ZSTD.decode_into(frame[:-2], np.empty(10, np.uint8))
    assert reader_module.ZSTD is ZSTD


class _PoolProbe(RiskCacheDataset):
    """Each batch also says which worker made it and how many pooled blocks that worker has made
    so far and holds."""

    def __getitems__(self, indices):
        batch = super().__getitems__(indices)
        info = torch.utils.data.get_worker_info()
        pool = [info.id, data_module._POOL_MADE[0], len(data_module._POOL)]
        batch.data["pool"] = torch.tensor(pool)  # not in the block: pickled on its own
        return batch


def test_worker_batches_hold_the_stored_values_while_blocks_are_reused(built):
    group = _zarr(built.cache)
    ds = _PoolProbe(built.cache)
    loader = torch.utils.data.DataLoader(
        ds, batch_size=5, shuffle=True, num_workers=2, collate_fn=collate, persistent_workers=True
    )
    held, made, batches = [], {}, {}
    for _ in range(3):
        for k, batch in enumerate(loader):
            worker, blocks, pool = batch["pool"].tolist()
            made[worker] = blocks
            batches[worker] = batches.get(worker, 0) + 1
            assert pool <= data_module._POOL_MAX
            if k % 4 == 0:  # kept while later batches arrive: their blocks must not be reused
                held.append((batch["row"].clone(), {n: batch[n] for n in ("occ", "risk_hist")}))
            _assert_rows(batch.data, group, batch["row"].tolist(), ds.cache.arrays)
            # the tokens cross the process boundary with the pooled block
            assert batch.tokens == ds.cache.columns["token"][batch["row"].numpy()].tolist()
            moved = batch.to("cpu")
            np.testing.assert_allclose(
                moved["risk_hist"].numpy(), batch["risk_hist"].numpy() / 255.0, rtol=1e-6
            )
    for rows, arrays in held:
        _assert_rows(arrays, group, rows.tolist(), arrays)
    # each worker made a block per batch it sent while earlier ones were held, and a few more
    assert set(made) == {0, 1}
    for worker, blocks in made.items():
        assert blocks <= len(held) + 4 < batches[worker], (worker, blocks, batches[worker])


def test_streaming_worker_batches_hold_the_stored_values(toy_cache):
    group = _zarr(toy_cache)
    ds = StreamingRiskDataset(toy_cache, fields=ALL, buffer_size=8, seed=1)
    loader = torch.utils.data.DataLoader(ds, batch_size=6, num_workers=2, collate_fn=collate)
    batches = list(loader)  # all held at once
    rows = [r for b in batches for r in b["row"].tolist()]
    assert sorted(rows) == list(range(len(RiskCache(toy_cache))))
    for b in batches:
        _assert_rows(b.data, group, b["row"].tolist(), ds.cache.arrays)
        assert b.tokens == ds.cache.columns["token"][b["row"].numpy()].tolist()


def test_a_batch_made_in_the_main_process_is_plain(built):
    batch = RiskCacheDataset(built.cache, fields=("occ",)).__getitems__([0, 1])
    assert batch.slot is None
    same = collate([RiskCacheDataset(built.cache, fields=("occ",))[i] for i in (0, 1)])
    assert same.slot is None and torch.equal(same["occ"], batch["occ"])
