"""Torch datasets over risk caches (any project can import these).

::

    from riskworld_model.data import RiskCacheDataset, collate
    loader = torch.utils.data.DataLoader(RiskCacheDataset("out/mini-<hash>", split="train"),
                                         batch_size=16, num_workers=2, collate_fn=collate)
    for batch in loader:
        batch = batch.to("cuda")          # uint8 fields are dequantized on the device
        risk = batch["risk_hist"]          # (B, T_h, C, H, W) float32 in [0, 1]

Samples stay in their storage dtypes (uint8 fields, float16 flow) until `Batch.to`, so that the
bytes that cross process and device boundaries are the small ones.

What is read: by default (``fields=None``) `DEFAULT_FIELDS`, the network inputs
(`riskworld_model.stages.INPUTS`) and every array a training stage's loss or the evaluator reads,
among the arrays the cache stores; that leaves out the evaluation-protocol GT no loss reads
(``ego_fut``, ``fut_boxes``, ``fut_boxes_mask``, ``fut_boxes_class``, what `riskprep.metrics` reads
through `riskprep.store.reader.RiskCache`). ``fields=ALL`` (``"all"``) reads every stored array;
a tuple reads exactly those arrays (one the cache lacks raises `CacheError` naming it).

Speed: a DataLoader batch is decoded straight into its tensors (`RiskCacheDataset.__getitems__`).
Inside DataLoader workers those tensors are views of one shared-memory block per batch, taken from a
small per-worker pool and reused once the main process has dropped every tensor of the batch
(`Batch`), since allocating, first touching and unmapping fresh shared memory costs more than
decoding the sample.

Camera images: with ``camera_root=DATAROOT`` (the nuScenes dataroot the cache was built from),
or ``stored_images=True`` for a cache that stores its images, each sample also holds the six
camera images (`riskprep.cameras.CAMERAS` order), decoded from the JPEGs and resized and cropped
to ``camera_size`` (`riskworld_model.cameras`):
``images`` uint8 (6, 3, H, W), ``cam_intrinsic`` float32 (6, 3, 3) for the resized image and
``cam_to_plan`` float32 (6, 4, 4), camera frame -> planning frame at the camera's own timestamp.
Images stay uint8 on the device too (the encoder normalizes them).
"""

from __future__ import annotations

import math
import os
from dataclasses import dataclass, field
from functools import cache

import numpy as np
import torch
from torch.utils.data import Dataset, IterableDataset, get_worker_info

from riskprep.errors import InputError
from riskprep.schema import QUANTIZED, dequantize
from riskprep.store.reader import RiskCache
from riskworld_model.cameras import CameraLoader
from riskworld_model.stages import DEFAULT_FIELDS
from riskworld_model.visual import PrecomputedBEV

__all__ = [
    "ALL",
    "CAMERA_SIZE",
    "DEFAULT_FIELDS",
    "Batch",
    "RiskCacheDataset",
    "StreamingRiskDataset",
    "collate",
    "open_cache",
]

ALL = "all"
"""``fields=ALL`` reads every array the cache stores."""

CAMERA_SIZE = (704, 256)
"""Default (width, height) of loaded camera images: BEVDet's 0.44 x nuScenes' 1600 x 900, the
bottom 256 rows."""


def open_cache(
    path: str | os.PathLike | RiskCache, fields: tuple[str, ...] | str | None = None
) -> RiskCache:
    """The cache at ``path`` opened to read ``fields``: None, `DEFAULT_FIELDS` among the arrays the
    cache stores (in storage order); `ALL`, every stored array; a tuple, exactly those arrays. An
    open `RiskCache` is not opened again: its `RiskCache.view` of ``fields`` is returned.

    Raises:
        CacheError: an array of an explicit tuple is not stored (naming it).
        InputError: ``fields`` is another string.
    """
    if isinstance(fields, str) and fields != ALL:
        raise InputError(
            f"fields={fields!r}: give a tuple of array names, None (DEFAULT_FIELDS) or {ALL!r}"
        )
    cache = path.view() if isinstance(path, RiskCache) else RiskCache(path)
    if fields is None:
        cache.restrict(tuple(n for n in cache.arrays if n in DEFAULT_FIELDS))
    elif fields != ALL:
        cache.restrict(tuple(fields))
    return cache


def _camera_loader(
    cache: RiskCache,
    camera_root: str | os.PathLike | None,
    camera_size: tuple[int, int],
    stored_images: bool,
) -> CameraLoader | None:
    if camera_root is None and not stored_images:
        return None
    stored = cache.stored_images if stored_images else None
    return CameraLoader(cache.cameras, camera_root, camera_size, stored)


def _extras(
    cache: RiskCache, cameras: CameraLoader | None, visual: PrecomputedBEV | None, row: int
) -> dict[str, np.ndarray]:
    """The camera images and precomputed BEV features of one row (those asked for)."""
    out = cameras.load(row) if cameras is not None else {}
    if visual is not None:
        out["visual"] = visual[str(cache.columns["token"][row])]
    return out


def _token(cache: RiskCache, row: int) -> str:
    return str(cache.columns["token"][row])


def _rows(
    cache: RiskCache, split: str | None, scenes: list[str] | None, full_future: bool | None
) -> np.ndarray:
    rows = cache.select(split=split, scenes=scenes, full_future=full_future)
    if len(rows) == 0:
        raise InputError(
            f"{cache.url}: no samples with split={split} scenes={scenes} full_future={full_future}"
        )
    return rows


class RiskCacheDataset(Dataset):
    """Map-style dataset of one cache: item i is a dict of numpy arrays (storage dtypes) plus
    ``row`` (the cache row) and ``token`` (the sample token, a str: what a predictions file is
    keyed by; `collate` gathers them into `Batch.tokens`).

    Args:
        path: cache folder (local path or fsspec URL), or an open `RiskCache` (a view of it is
            read: nothing is opened again).
        fields: arrays to read (`open_cache`): None (the default) reads `DEFAULT_FIELDS`, what the
            network and every training stage and the evaluator read, among the stored arrays;
            `ALL` reads every stored array; a tuple reads exactly those. Fewer fields read faster.
        split, scenes, full_future: filters on the cache index (`RiskCache.select`).
        camera_root: the dataroot holding the images of the cache's camera records; None (the
            default) reads no image. A cache without camera records raises `CacheError` here.
        camera_size: (width, height) of the loaded images.
        stored_images: read the images from the JPEG bytes the cache stores
            (``cameras.store_images``) instead of a dataroot (camera_root must then be None).
        visual_store: a precomputed BEV feature store (`riskworld_model.visual`): each sample
            also holds its ``visual`` (C_v, H_v, W_v) float32, by sample token.
    """

    def __init__(
        self,
        path: str | os.PathLike | RiskCache,
        fields: tuple[str, ...] | str | None = None,
        split: str | None = None,
        scenes: list[str] | None = None,
        full_future: bool | None = None,
        camera_root: str | os.PathLike | None = None,
        camera_size: tuple[int, int] = CAMERA_SIZE,
        stored_images: bool = False,
        visual_store: str | os.PathLike | None = None,
    ) -> None:
        self.cache = open_cache(path, fields)
        self.rows = _rows(self.cache, split, scenes, full_future)
        self.cameras = _camera_loader(self.cache, camera_root, camera_size, stored_images)
        self.visual = None if visual_store is None else PrecomputedBEV(visual_store)

    def __len__(self) -> int:
        return len(self.rows)

    def __getitem__(self, i: int) -> dict[str, np.ndarray]:
        row = int(self.rows[i])
        extras = _extras(self.cache, self.cameras, self.visual, row)
        return {**self.cache[row], **extras, "row": np.int64(row), "token": _token(self.cache, row)}

    def __getitems__(self, indices: list[int]) -> Batch:
        """A whole batch at once (the DataLoader calls this when it exists): every chunk is decoded
        straight into the batch tensors, which inside DataLoader workers are views of one pooled
        shared-memory block (`Batch`), so that handing the batch to the main process copies
        nothing."""
        rows = self.rows[np.asarray(indices, dtype=np.int64)]
        n = len(rows)
        specs = {
            name: ((n, *a.shape), _torch_dtype(a.dtype)) for name, a in self.cache.arrays.items()
        }
        if self.cameras is not None:
            c, (w, h) = len(self.cameras.records.channels), self.cameras.size
            specs["images"] = ((n, c, 3, h, w), torch.uint8)
            specs["cam_intrinsic"] = ((n, c, 3, 3), torch.float32)
            specs["cam_to_plan"] = ((n, c, 4, 4), torch.float32)
        visual = None
        if self.visual is not None:
            tokens = self.cache.columns["token"][rows]
            visual = [np.asarray(self.visual[str(t)]) for t in tokens]
            specs["visual"] = ((n, *visual[0].shape), _torch_dtype(visual[0].dtype))
        specs["row"] = ((n,), torch.int64)
        data, slot = _batch_tensors(specs)
        try:
            self.cache.read_into(rows, {name: data[name].numpy() for name in self.cache.arrays})
            if self.cameras is not None:
                self.cameras.load_into(
                    rows, *(data[k].numpy() for k in ("images", "cam_intrinsic", "cam_to_plan"))
                )
            if visual is not None:
                np.stack(visual, out=data["visual"].numpy())
            data["row"].numpy()[:] = rows
        except BaseException:
            _release(slot)
            raise
        tokens = [str(t) for t in self.cache.columns["token"][rows]]
        return Batch(data, {n: a.scale for n, a in self.cache.arrays.items()}, slot, tokens)


def _rank_world() -> tuple[int, int]:
    if torch.distributed.is_available() and torch.distributed.is_initialized():
        return torch.distributed.get_rank(), torch.distributed.get_world_size()
    return int(os.environ.get("RANK", 0)), int(os.environ.get("WORLD_SIZE", 1))


class StreamingRiskDataset(IterableDataset):
    """Iterable dataset reading whole shards, for sequential throughput and large caches.

    Per epoch the shards holding selected rows are put in an order shuffled by (seed, epoch) and
    dealt round-robin to the consumers (DDP rank x DataLoader worker), so that every selected
    sample is read exactly once per epoch across all of them. Each consumer streams its shards
    through an in-memory buffer of ``buffer_size`` samples from which it draws at random
    (seeded by seed, epoch and consumer), so the order is deterministic for a given seed, epoch,
    world size and worker count. Call `set_epoch` before each epoch. Each shard file is read whole,
    once; the buffer holds the samples' compressed chunks and a sample is decoded when drawn.

    Args:
        path, fields, split, scenes, full_future: as `RiskCacheDataset`.
        camera_root, camera_size, stored_images, visual_store: as `RiskCacheDataset`.
        shuffle: shuffle shards and samples; False streams rows in ascending order per consumer.
        buffer_size: samples held for the shuffle.
        seed: base seed.
    """

    def __init__(
        self,
        path: str | os.PathLike | RiskCache,
        fields: tuple[str, ...] | str | None = None,
        split: str | None = None,
        scenes: list[str] | None = None,
        full_future: bool | None = None,
        shuffle: bool = True,
        buffer_size: int = 256,
        seed: int = 0,
        camera_root: str | os.PathLike | None = None,
        camera_size: tuple[int, int] = CAMERA_SIZE,
        stored_images: bool = False,
        visual_store: str | os.PathLike | None = None,
    ) -> None:
        self.cache = open_cache(path, fields)
        self.rows = _rows(self.cache, split, scenes, full_future)
        self.cameras = _camera_loader(self.cache, camera_root, camera_size, stored_images)
        self.visual = None if visual_store is None else PrecomputedBEV(visual_store)
        self.shuffle, self.buffer_size, self.seed, self.epoch = shuffle, buffer_size, seed, 0
        s = self.cache.spec.store.shard_size
        self.shards = np.unique(self.rows // s)

    def set_epoch(self, epoch: int) -> None:
        self.epoch = epoch

    def __len__(self) -> int:
        return len(self.rows)

    def consumer(self) -> tuple[int, int]:
        """(this consumer's index, number of consumers) over DDP ranks and DataLoader workers."""
        rank, world = _rank_world()
        info = get_worker_info()
        wid, nw = (info.id, info.num_workers) if info is not None else (0, 1)
        return rank * nw + wid, world * nw

    def __iter__(self):
        me, total = self.consumer()
        order = self.shards.copy()
        if self.shuffle:
            np.random.default_rng([self.seed, self.epoch]).shuffle(order)
        rng = np.random.default_rng([self.seed, self.epoch, me])
        selected = set(self.rows.tolist())
        # the buffer holds (row, shard, position, the shard's compressed files): a sample is
        # decoded when it is drawn, so that the buffer costs its compressed bytes only
        buffer: list[tuple[int, int, int, dict]] = []
        reader = self.cache.reader
        for shard in order[me::total]:
            shard = int(shard)
            files = {name: reader.load_shard(name, shard) for name in self.cache.arrays}
            for k, row in enumerate(self.cache.shard_rows(shard)):
                if row not in selected:
                    continue
                buffer.append((row, shard, k, files))
                if self.shuffle and len(buffer) >= self.buffer_size:
                    yield self._sample(*buffer.pop(int(rng.integers(len(buffer)))))
                elif not self.shuffle:
                    yield self._sample(*buffer.pop())
        while buffer:
            yield self._sample(*buffer.pop(int(rng.integers(len(buffer))) if self.shuffle else 0))

    def _sample(self, row: int, shard: int, k: int, files: dict) -> dict[str, np.ndarray]:
        sample = {}
        for name, a in self.cache.arrays.items():
            sample[name] = np.empty(a.shape, dtype=a.dtype)
            self.cache.reader.decode_chunks(name, shard, files[name], [k], sample[name])
        extras = _extras(self.cache, self.cameras, self.visual, row)
        return {**sample, **extras, "row": np.int64(row), "token": _token(self.cache, row)}


@dataclass
class Batch:
    """A collated batch: name -> tensor with a leading batch axis, in storage dtypes until `to`.

    Made inside a DataLoader worker, the tensors are views of one block of the worker's pool of
    shared memory (``slot``): pickling the batch for the main process sends that block once (one
    file descriptor) and the views' layout, and the main process rebuilds the views on it (tensors
    backed by a `_Lease`). When the main process has dropped every tensor of the batch, the lease
    marks the block free and the worker reuses it for a later batch; a block the main process still
    holds is never reused. A batch made in the main process holds plain tensors.

    Attributes:
        data: the tensors; ``row`` holds the cache rows.
        scales: name -> dequantization factor of quantized fields (None for others).
        slot: the pooled shared-memory block (uint8) the tensors are views of, or None.
        tokens: the sample tokens of the rows, in batch order (the keys of a predictions file).
    """

    data: dict[str, torch.Tensor]
    scales: dict[str, float | None]
    slot: torch.Tensor | None = field(default=None, repr=False, compare=False)
    tokens: list[str] = field(default_factory=list)

    def __reduce__(self):
        if self.slot is None:
            return (Batch, (self.data, self.scales, None, self.tokens))
        base = self.slot.untyped_storage().data_ptr()
        entries = []
        for name, t in self.data.items():
            if t.device.type == "cpu" and t.untyped_storage().data_ptr() == base:
                entries.append((name, (t.dtype, t.storage_offset(), t.shape, t.stride())))
            else:  # not in the block (added later): pickled on its own
                entries.append((name, t))
        return (_rebuild_batch, (self.slot, entries, self.scales, os.getpid(), self.tokens))

    def __getitem__(self, name: str) -> torch.Tensor:
        return self.data[name]

    def __contains__(self, name: str) -> bool:
        return name in self.data

    def __len__(self) -> int:
        return int(self.data["row"].shape[0])

    def pin_memory(self) -> Batch:
        return Batch(
            {k: v.pin_memory() for k, v in self.data.items()}, self.scales, None, self.tokens
        )

    def to(self, device: torch.device | str, non_blocking: bool = True) -> Batch:
        """Move to ``device`` and dequantize there: scaled uint8 -> float32 * scale; other uint8
        (binary layers, masks) and float16 -> float32; ``command``, ``row`` and int16 codes ->
        int64; float32 and float64 (the GT path) and the camera ``images`` (uint8) keep their
        dtype."""
        out = {}
        for name, t in self.data.items():
            t = t.to(device, non_blocking=non_blocking)
            scale = self.scales.get(name)
            if scale is not None:
                t = dequantize(t, scale)
            elif name == "command" or t.dtype in (torch.int16, torch.int32, torch.int64):
                t = t.long()
            elif t.dtype == torch.float16 or (t.dtype == torch.uint8 and name != "images"):
                t = t.float()
            out[name] = t
        return Batch(out, {k: None for k in self.scales}, None, self.tokens)


@cache
def _torch_dtype(dtype: np.dtype | str) -> torch.dtype:
    """The torch dtype of a numpy dtype (or its name)."""
    return torch.from_numpy(np.empty(0, dtype=dtype)).dtype


_HEADER = 64
"""Bytes before the tensors in a pooled block; byte 0 is 1 while the block is leased (filled by
the worker, in flight or held by the main process), 0 when free."""

_ALIGN = 64
_POOL: list[torch.Tensor] = []
"""This process's pooled shared-memory blocks (uint8; only DataLoader workers have any)."""

_POOL_FREE = 4
"""Free blocks a worker keeps for reuse; it unmaps the others."""

_POOL_MADE = [0]
"""Blocks this process has made (a diagnostic: a worker reusing its blocks makes a few)."""

_POOL_MAX = 16
"""Blocks a worker's pool holds at most: past that it forgets the oldest leased ones (freed when
the main process drops them, never reused), so that a batch whose lease never comes back (say a
collate_fn that returns ``collate(samples).data``) costs a fresh block, as without the pool."""


def _slot(nbytes: int) -> torch.Tensor:
    """A leased shared-memory block of at least ``nbytes`` bytes after the header: the smallest
    free one of the pool that fits, else a new one."""
    free = [t for t in _POOL if int(t[0]) == 0]
    fits = [t for t in free if t.numel() >= nbytes + _HEADER]
    slot = min(fits, key=torch.Tensor.numel) if fits else None
    spare = sorted((t for t in free if t is not slot), key=torch.Tensor.numel)
    for t in spare[: max(len(spare) - _POOL_FREE, 0)]:  # the smallest spare blocks go first
        _POOL.remove(t)
    if slot is None:
        storage = torch.UntypedStorage._new_shared(nbytes + _HEADER)
        slot = torch.empty(0, dtype=torch.uint8).set_(storage)
        _POOL.append(slot)
        _POOL_MADE[0] += 1
        while len(_POOL) > _POOL_MAX:
            _POOL.pop(0)
    slot[0] = 1
    return slot


def _release(slot: torch.Tensor | None) -> None:
    if slot is not None:
        slot[0] = 0


def _batch_tensors(
    specs: dict[str, tuple[tuple[int, ...], torch.dtype]],
) -> tuple[dict[str, torch.Tensor], torch.Tensor | None]:
    """Uninitialized tensors of the given (shape, dtype): inside a DataLoader worker views of one
    leased pooled block (returned too), else plain tensors (and None)."""
    if get_worker_info() is None:
        return {n: torch.empty(shape, dtype=dtype) for n, (shape, dtype) in specs.items()}, None
    offsets, end = {}, _HEADER
    for name, (shape, dtype) in specs.items():
        offsets[name] = end
        end += -(-math.prod(shape) * dtype.itemsize // _ALIGN) * _ALIGN
    slot = _slot(end - _HEADER)
    storage = slot.untyped_storage()
    data = {  # set_ without strides: contiguous
        name: torch.empty(0, dtype=dtype).set_(storage, offsets[name] // dtype.itemsize, shape)
        for name, (shape, dtype) in specs.items()
    }
    return data, slot


class _Lease:
    """The main process's hold on a pooled block: the base (through numpy's array interface) of the
    storage every tensor of a received batch views, so it is freed, and the block marked free for
    its worker, exactly when the last of those tensors is."""

    def __init__(self, slot: torch.Tensor) -> None:
        self.slot = slot
        self.__array_interface__ = {
            "data": (slot.data_ptr(), False),
            "shape": (slot.numel(),),
            "typestr": "|u1",
            "version": 3,
        }

    def __del__(self) -> None:
        try:
            self.slot[0] = 0
        except Exception:  # interpreter shutdown
            pass


def _rebuild_batch(
    slot: torch.Tensor,
    entries: list,
    scales: dict[str, float | None],
    pid: int,
    tokens: list[str],
) -> Batch:
    """Unpickling of a pooled `Batch`: the views rebuilt on the received block, through a
    `_Lease` (in the process that made it, a copy, still pooled: no lease)."""
    own = pid == os.getpid()
    storage = (slot if own else torch.from_numpy(np.asarray(_Lease(slot)))).untyped_storage()
    data = {}
    for name, e in entries:
        if isinstance(e, torch.Tensor):
            data[name] = e
        else:
            dtype, offset, shape, stride = e
            data[name] = torch.empty(0, dtype=dtype).set_(storage, offset, shape, stride)
    return Batch(data, scales, slot if own else None, tokens)


def collate(
    samples: list[dict[str, np.ndarray]] | Batch, scales: dict[str, float | None] | None = None
) -> Batch:
    """Stack samples of `RiskCacheDataset` / `StreamingRiskDataset` into a `Batch` (a batch that
    `RiskCacheDataset.__getitems__` already assembled passes through).

    The dequantization factors come from the cache schema: risk_hist and risk_fut are uint8 with
    scale 1/255 in every cache of this schema version.
    """
    if isinstance(samples, Batch):
        return samples
    first = {n: np.asarray(v) for n, v in samples[0].items() if n != "token"}
    specs = {n: ((len(samples), *v.shape), _torch_dtype(v.dtype)) for n, v in first.items()}
    data, slot = _batch_tensors(specs)
    try:
        for n in first:
            np.stack([np.asarray(s[n]) for s in samples], out=data[n].numpy())
    except BaseException:
        _release(slot)
        raise
    tokens = [str(s["token"]) for s in samples if "token" in s]
    return Batch(data, {n: (scales or QUANTIZED).get(n) for n in first}, slot, tokens)
