"""Writing a risk cache (`riskprep.build`): zarr arrays, shard files, atomic writes, build lock."""

from __future__ import annotations

import hashlib
import json
import os
import posixpath
import socket
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from typing import Any

import fsspec
import numpy as np
from numcodecs import Zstd

from riskprep.errors import CacheError
from riskprep.schema import sample_arrays
from riskprep.spec import CacheSpec
from riskprep.store.layout import (
    ARRAYS,
    EMPTY,
    IMAGES_SCHEMA,
    crc32c,
    filesystem,
    image_file,
    join,
    shard_file,
    zarr_store,
)


def create_arrays(cache_url: str, spec: CacheSpec, n_samples: int) -> None:
    """Create (or re-open and check) the zarr group with one empty sharded array per name."""
    import zarr
    from zarr.codecs import Crc32cCodec, ZstdCodec

    group = zarr.open_group(store=zarr_store(join(cache_url, ARRAYS)), mode="a", zarr_format=3)
    s = spec.store.shard_size
    for name, a in sample_arrays(spec).items():
        shape = (n_samples, *a.shape)
        if name in group:
            existing = group[name]
            if existing.shape != shape or str(existing.dtype) != a.dtype:
                raise CacheError(
                    f"{cache_url}: array '{name}' exists with shape {existing.shape} "
                    f"{existing.dtype}, expected {shape} {a.dtype}; remove the cache folder"
                )
            continue
        group.create_array(
            name,
            shape=shape,
            chunks=(1, *a.shape),
            shards=(s, *a.shape),
            dtype=a.dtype,
            compressors=(ZstdCodec(level=spec.store.zstd_level), Crc32cCodec()),
            fill_value=0,
        )


def encode_shard(values: np.ndarray, shard_size: int, level: int) -> bytes:
    """One shard file in zarr v3's ``sharding_indexed`` layout for our codec chain.

    ``values`` (n <= shard_size samples) become n chunks, each its little-endian bytes compressed by
    zstd (no frame checksum) followed by the little-endian crc32c of the compressed bytes (zarr's
    ``crc32c`` codec), concatenated, followed by the index: ``(offset, nbytes)`` as little-endian
    uint64 per chunk of the shard (``EMPTY`` for chunks past the end of the array) and the crc32c of
    the index. Exactly what zarr writes for these arrays, and what zarr (and `ShardReader`) reads.
    """
    codec = Zstd(level=level, checksum=False)
    little = values.astype(values.dtype.newbyteorder("<"), copy=False)
    parts, index, offset = [], np.full((shard_size, 2), EMPTY, dtype="<u8"), 0
    for k in range(len(values)):
        blob = codec.encode(np.ascontiguousarray(little[k]))
        blob += crc32c(blob)
        parts.append(blob)
        index[k] = (offset, len(blob))
        offset += len(blob)
    raw_index = index.tobytes()
    return b"".join(parts) + raw_index + crc32c(raw_index)


def write_shard(
    cache_url: str, spec: CacheSpec, shard: int, buffers: dict[str, np.ndarray]
) -> dict[str, str]:
    """Write one whole shard of every array (one file each); returns relative path -> sha256 of
    the bytes written. The arrays' zarr metadata must exist (`create_arrays`)."""
    return {
        rel: _put(cache_url, shard, rel, data)
        for rel, data in shard_files(spec, shard, buffers).items()
    }


def _put(cache_url: str, shard: int, rel: str, data: bytes) -> str:
    """Write one file of a shard (``rel`` under the cache folder); returns its sha256."""
    fs, root = filesystem(cache_url)
    with writing(f"{cache_url}: shard {shard} file {rel}"):
        fs.makedirs(posixpath.dirname(join(root, rel)), exist_ok=True)
        with fs.open(join(root, rel), "wb") as f:
            f.write(data)
    return hashlib.sha256(data).hexdigest()


def write_images(cache_url: str, shard: int, tables: list) -> dict[str, str]:
    """Write a shard's stored images (`riskprep.cameras.stored_images`: one table per sample, one
    row group each, with page checksums); returns relative path -> sha256."""
    import pyarrow as pa
    import pyarrow.parquet as pq

    sink = pa.BufferOutputStream()
    with pq.ParquetWriter(
        sink, IMAGES_SCHEMA, compression="none", write_page_checksum=True
    ) as parquet:
        for table in tables:
            if table.num_rows:
                parquet.write_table(table)
    rel = image_file(shard)
    return {rel: _put(cache_url, shard, rel, sink.getvalue().to_pybytes())}


def shard_files(spec: CacheSpec, shard: int, buffers: dict[str, np.ndarray]) -> dict[str, bytes]:
    """The shard file of every array: relative path -> bytes (`encode_shard`)."""
    return {
        shard_file(name, buf.ndim, shard): encode_shard(
            buf, spec.store.shard_size, spec.store.zstd_level
        )
        for name, buf in buffers.items()
    }


@contextmanager
def writing(what: str) -> Iterator[None]:
    """Turn an OS error of a write (disk full, read-only or missing folder, permission) into a
    `CacheError` naming ``what`` and the reason."""
    try:
        yield
    except OSError as exc:
        where = f" ({exc.filename})" if exc.filename else ""
        raise CacheError(f"{what}: could not write{where}: {exc.strerror or exc}") from exc


def write_bytes_atomic(fs: fsspec.AbstractFileSystem, path: str, data: bytes) -> None:
    """Write ``data`` to ``path`` through a temporary file, flushed to disk, and a rename: a reader
    (or a process killed meanwhile) sees the old file or the new one, never a torn one."""
    from fsspec.implementations.local import LocalFileSystem

    tmp = path + ".tmp"
    if isinstance(fs, LocalFileSystem):
        with open(tmp, "wb") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
        return
    with fs.open(tmp, "wb") as f:
        f.write(data)
    fs.mv(tmp, path)


def write_text_atomic(fs: fsspec.AbstractFileSystem, path: str, text: str) -> None:
    """`write_bytes_atomic` of UTF-8 text."""
    write_bytes_atomic(fs, path, text.encode())


def write_json_atomic(fs: fsspec.AbstractFileSystem, path: str, data: Any) -> None:
    """Write JSON to ``path`` through a temporary file and a rename."""
    write_text_atomic(fs, path, json.dumps(data, indent=1, sort_keys=True) + "\n")


@dataclass(frozen=True)
class BuildLock:
    """An exclusive build lock: a file holding host and pid, created with O_EXCL on local disks.

    A lock left by a process that no longer runs on this host (killed builder) is taken over; a
    live one makes the second builder refuse.
    """

    fs: fsspec.AbstractFileSystem
    path: str

    def acquire(self) -> None:
        me = {"host": socket.gethostname(), "pid": os.getpid()}
        for _ in range(2):
            try:
                self._create(json.dumps(me))
                return
            except FileExistsError:
                holder = self._holder()
                if (
                    holder
                    and holder.get("host") == me["host"]
                    and not _alive(int(holder.get("pid", -1)))
                ):
                    self.fs.rm(self.path)  # stale: its builder died
                    continue
                raise CacheError(
                    f"{self.path}: another build of this cache is running "
                    f"(host {holder.get('host') if holder else '?'}, "
                    f"pid {holder.get('pid') if holder else '?'}); "
                    f"wait for it or remove the lock file if it is stale"
                ) from None
        raise CacheError(f"{self.path}: could not take the build lock")

    def _create(self, text: str) -> None:
        from fsspec.implementations.local import LocalFileSystem

        if isinstance(self.fs, LocalFileSystem):
            fd = os.open(self.path, os.O_CREAT | os.O_EXCL | os.O_WRONLY, 0o644)
            with os.fdopen(fd, "w") as f:
                f.write(text)
            return
        if self.fs.exists(self.path):  # object stores have no O_EXCL: best effort
            raise FileExistsError(self.path)
        with self.fs.open(self.path, "w") as f:
            f.write(text)

    def _holder(self) -> dict[str, Any] | None:
        try:
            return json.loads(self.fs.cat_file(self.path))
        except (FileNotFoundError, json.JSONDecodeError):
            return None

    def release(self) -> None:
        if self.fs.exists(self.path):
            self.fs.rm(self.path)


def _alive(pid: int) -> bool:
    if pid <= 0:
        return False
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True
