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

Camera images: with ``camera_root=DATAROOT`` (the nuScenes dataroot the cache was built from),
or ``stored_images=True`` for a cache that stores its images, each sample also holds the six
camera images (`riskprep.cameras.CAMERAS` order), decoded from the JPEGs and resized and cropped
to ``camera_size`` (`riskworld_model.cameras`):
``images`` uint8 (6, 3, H, W), ``cam_intrinsic`` float32 (6, 3, 3) for the resized image and
``cam_to_plan`` float32 (6, 4, 4), camera frame -> planning frame at the camera's own timestamp.
Images stay uint8 on the device too (the encoder normalizes them).
"""

from __future__ import annotations

import os
from dataclasses import dataclass

import numpy as np
import torch
from torch.utils.data import Dataset, IterableDataset, get_worker_info

from riskprep.errors import InputError
from riskprep.schema import QUANTIZED, dequantize
from riskprep.store.reader import RiskCache
from riskworld_model.cameras import CameraLoader
from riskworld_model.visual import PrecomputedBEV

CAMERA_SIZE = (704, 256)
"""Default (width, height) of loaded camera images: BEVDet's 0.44 x nuScenes' 1600 x 900, the
bottom 256 rows."""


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
    ``row``.

    Args:
        path: cache folder (local path or fsspec URL).
        fields: arrays to read (default all); fewer fields read faster.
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
        path: str | os.PathLike,
        fields: tuple[str, ...] | None = None,
        split: str | None = None,
        scenes: list[str] | None = None,
        full_future: bool | None = None,
        camera_root: str | os.PathLike | None = None,
        camera_size: tuple[int, int] = CAMERA_SIZE,
        stored_images: bool = False,
        visual_store: str | os.PathLike | None = None,
    ) -> None:
        self.cache = RiskCache(path, fields)
        self.rows = _rows(self.cache, split, scenes, full_future)
        self.cameras = _camera_loader(self.cache, camera_root, camera_size, stored_images)
        self.visual = None if visual_store is None else PrecomputedBEV(visual_store)

    def __len__(self) -> int:
        return len(self.rows)

    def __getitem__(self, i: int) -> dict[str, np.ndarray]:
        row = int(self.rows[i])
        extras = _extras(self.cache, self.cameras, self.visual, row)
        return {**self.cache[row], **extras, "row": np.int64(row)}

    def __getitems__(self, indices: list[int]) -> Batch:
        """A whole batch at once (the DataLoader calls this when it exists): every chunk is decoded
        straight into the batch tensors, which live in shared memory inside DataLoader workers so
        that handing the batch to the main process copies nothing."""
        rows = self.rows[np.asarray(indices, dtype=np.int64)]
        shared = get_worker_info() is not None
        data = {}
        for name, a in self.cache.arrays.items():
            t = torch.empty((len(rows), *a.shape), dtype=_TORCH[a.dtype])
            data[name] = t.share_memory_() if shared else t
        self.cache.read_into(rows, {name: t.numpy() for name, t in data.items()})
        if self.cameras is not None:
            c, (w, h) = len(self.cameras.records.channels), self.cameras.size
            shapes = {
                "images": ((c, 3, h, w), torch.uint8),
                "cam_intrinsic": ((c, 3, 3), torch.float32),
                "cam_to_plan": ((c, 4, 4), torch.float32),
            }
            for name, (shape, dtype) in shapes.items():
                t = torch.empty((len(rows), *shape), dtype=dtype)
                data[name] = t.share_memory_() if shared else t
            self.cameras.load_into(rows, *(data[n].numpy() for n in shapes))
        if self.visual is not None:
            tokens = self.cache.columns["token"][rows]
            data["visual"] = self.visual.load([str(t) for t in tokens])
        data["row"] = torch.from_numpy(rows.copy())
        return Batch(data, {n: a.scale for n, a in self.cache.arrays.items()})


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
    world size and worker count. Call `set_epoch` before each epoch.

    Args:
        path, fields, split, scenes, full_future: as `RiskCacheDataset`.
        camera_root, camera_size, stored_images, visual_store: as `RiskCacheDataset`.
        shuffle: shuffle shards and samples; False streams rows in ascending order per consumer.
        buffer_size: samples held for the shuffle.
        seed: base seed.
    """

    def __init__(
        self,
        path: str | os.PathLike,
        fields: tuple[str, ...] | None = None,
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
        self.cache = RiskCache(path, fields)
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
        buffer: list[dict[str, np.ndarray]] = []
        for shard in order[me::total]:
            data = self.cache.read_shard(int(shard))
            for k, row in enumerate(self.cache.shard_rows(int(shard))):
                if row not in selected:
                    continue
                extras = _extras(self.cache, self.cameras, self.visual, row)
                sample = {n: v[k] for n, v in data.items()}
                buffer.append({**sample, **extras, "row": np.int64(row)})
                if self.shuffle and len(buffer) >= self.buffer_size:
                    yield buffer.pop(int(rng.integers(len(buffer))))
                elif not self.shuffle:
                    yield buffer.pop()
        while buffer:
            yield buffer.pop(int(rng.integers(len(buffer))) if self.shuffle else 0)


@dataclass
class Batch:
    """A collated batch: name -> tensor with a leading batch axis, in storage dtypes until `to`.

    Attributes:
        data: the tensors; ``row`` holds the cache rows.
        scales: name -> dequantization factor of quantized fields (None for others).
    """

    data: dict[str, torch.Tensor]
    scales: dict[str, float | None]

    def __getitem__(self, name: str) -> torch.Tensor:
        return self.data[name]

    def __contains__(self, name: str) -> bool:
        return name in self.data

    def __len__(self) -> int:
        return int(self.data["row"].shape[0])

    def pin_memory(self) -> Batch:
        return Batch({k: v.pin_memory() for k, v in self.data.items()}, self.scales)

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
        return Batch(out, {k: None for k in self.scales})


_TORCH = {
    "uint8": torch.uint8,
    "int16": torch.int16,
    "float16": torch.float16,
    "float32": torch.float32,
    "float64": torch.float64,
}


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
    names = samples[0].keys()
    data = {n: torch.from_numpy(np.stack([np.asarray(s[n]) for s in samples])) for n in names}
    return Batch(data, {n: (scales or QUANTIZED).get(n) for n in names})
