"""Reading a finished risk cache: `RiskCache`, its `ShardReader` and the checks of every read.

Reading a cache needs only numpy, pyarrow, zarr (for its store metadata) and numcodecs; no devkit,
numba or torch, and nothing of the writing side (`riskprep.store.writer`).

Integrity: every read is checked. A shard's index carries a crc32c and so does each chunk (of its
compressed bytes, zarr's ``crc32c`` codec), so a truncated file or any flipped byte makes the read
raise `CacheError` naming the file, never return other numbers (without the chunk checksum, 98% of
single-bit flips in a zstd frame decode silently to different values). Opening a cache checks the
manifest's own digest and the sha256 of the index; `RiskCache.verify` rechecks every file.

Speed: `RiskCache.read_into` reads each array's chunks of consecutive rows with one ``pread`` (the
chunks of a shard lie back to back) and decodes every chunk with one reused zstd context straight
into the caller's buffer (`ZstdDecoder`); the per-chunk checks stay. The bytes read are the same.
"""

from __future__ import annotations

import copy
import ctypes
import hashlib
import json
import os
import threading
from collections import OrderedDict
from functools import cached_property
from typing import Any

import fsspec
import google_crc32c
import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
from fsspec.implementations.local import LocalFileSystem
from numcodecs import Zstd

from riskprep.cameras import CameraRecords, camera_records
from riskprep.errors import CacheError
from riskprep.parquet import read_table
from riskprep.schema import ArraySpec, sample_arrays
from riskprep.spec import spec_from_dict, spec_hash
from riskprep.store.layout import (
    ARRAYS,
    CAMERA_TABLE,
    EMPTY,
    INDEX,
    MANIFEST,
    MANIFEST_DIGEST,
    crc32c,
    filesystem,
    image_file,
    join,
    manifest_digest,
    shard_file,
)
from riskprep.versions import CONTENT_VERSION, EXTRACTOR_VERSION, SCHEMA_VERSION, cache_key


def sha256_of(fs: fsspec.AbstractFileSystem, path: str) -> str:
    return hashlib.sha256(fs.cat_file(path)).hexdigest()


def first_bad_file(
    fs: fsspec.AbstractFileSystem, root: str, files: dict[str, str]
) -> tuple[str, str] | None:
    """The first of ``files`` (relative path -> sha256, in sorted order) that is missing or differs,
    with ``"missing"`` or ``"corrupted (sha256 differs)"``; None when all match."""
    for rel, digest in sorted(files.items()):
        path = join(root, rel)
        if not fs.exists(path):
            return rel, "missing"
        if sha256_of(fs, path) != digest:
            return rel, "corrupted (sha256 differs)"
    return None


class ZstdDecoder:
    """zstd frames decoded straight into a buffer with one decompression context per thread.

    numcodecs' ``Zstd.decode`` creates a context per call and validates its arguments in Python:
    about 10 us per call, most of the time of a cache's small chunks (a sample has 21). numcodecs'
    zstd extension also exports libzstd's C API, so this calls ``ZSTD_decompressDCtx`` on it through
    ctypes with a context kept per thread (contexts are not thread-safe; a forked DataLoader worker
    gets its own copy). Where those symbols are not exported it falls back to ``Zstd.decode``: same
    results, slower. Frames are the ones numcodecs wrote (content size in the header).
    """

    def __init__(self) -> None:
        self._local = threading.local()
        self._lib = self._load()
        self._fallback = Zstd()

    @staticmethod
    def _load():
        try:
            import numcodecs.zstd

            lib = ctypes.CDLL(numcodecs.zstd.__file__)
            lib.ZSTD_createDCtx.restype = ctypes.c_void_p
            lib.ZSTD_createDCtx.argtypes = []
            lib.ZSTD_decompressDCtx.restype = ctypes.c_size_t
            lib.ZSTD_decompressDCtx.argtypes = [ctypes.c_void_p] + [
                ctypes.c_void_p,
                ctypes.c_size_t,
            ] * 2
            lib.ZSTD_isError.restype = ctypes.c_uint
            lib.ZSTD_isError.argtypes = [ctypes.c_size_t]
            lib.ZSTD_getErrorName.restype = ctypes.c_char_p
            lib.ZSTD_getErrorName.argtypes = [ctypes.c_size_t]
        except (OSError, AttributeError):
            return None
        return lib

    @property
    def fast(self) -> bool:
        """Whether the ctypes path is available (else numcodecs' ``Zstd.decode``)."""
        return self._lib is not None

    def decode_addr(self, src: int, src_len: int, dst: int, dst_len: int) -> None:
        """Decode the frame of ``src_len`` bytes at address ``src`` into the ``dst_len`` bytes at
        ``dst``, which it must fill exactly (only where `fast`).

        Raises:
            ValueError: the frame is invalid or does not decode to ``dst_len`` bytes.
        """
        dctx = getattr(self._local, "dctx", None)
        if dctx is None:
            dctx = self._local.dctx = self._lib.ZSTD_createDCtx()
            if not dctx:
                raise MemoryError("ZSTD_createDCtx failed")
        n = self._lib.ZSTD_decompressDCtx(dctx, dst, dst_len, src, src_len)
        if n != dst_len:
            if self._lib.ZSTD_isError(n):
                raise ValueError(f"zstd: {self._lib.ZSTD_getErrorName(n).decode()}")
            raise ValueError(f"zstd: decoded {n} bytes, expected {dst_len}")

    def decode_into(self, src: memoryview, out: np.ndarray) -> None:
        """Decode the frame ``src`` into the C-contiguous ``out``, which it must fill exactly.

        Raises:
            ValueError: the frame is invalid or does not decode to ``out.nbytes`` bytes.
        """
        if self._lib is None:
            try:
                self._fallback.decode(src, out=out.reshape(-1).view(np.uint8))
            except RuntimeError as exc:
                raise ValueError(str(exc)) from None
            return
        src = np.frombuffer(src, dtype=np.uint8)
        if not out.flags.c_contiguous:
            raise ValueError("out must be C-contiguous")
        self.decode_addr(src.ctypes.data if len(src) else 0, len(src), out.ctypes.data, out.nbytes)


ZSTD = ZstdDecoder()
"""The process's decoder (`ZstdDecoder`)."""

_EMPTY = int(EMPTY)


MAX_OPEN_FILES = 256
"""Shard files a `ShardReader` keeps open at most (each array of each shard is one file)."""


class ShardReader:
    """Direct chunk reads from zarr v3 shard files, with each shard's index read once and at most
    `MAX_OPEN_FILES` files open; for one thread at a time (DataLoader workers each unpickle their
    own).

    Args:
        cache_url: the cache folder.
        arrays: name -> ArraySpec of the arrays to read.
        shard_size: samples per shard.
    """

    def __init__(self, cache_url: str, arrays: dict[str, ArraySpec], shard_size: int) -> None:
        self.cache_url = cache_url
        self.arrays = arrays
        self.shard_size = shard_size
        self._fs_path: tuple[fsspec.AbstractFileSystem, str] | None = None
        self._index: dict[tuple[str, int], np.ndarray] = {}
        self._paths: dict[tuple[str, int], str] = {}
        self._fds: OrderedDict[str, int] = OrderedDict()  # least recently used first

    def __del__(self) -> None:
        for fd in getattr(self, "_fds", {}).values():
            os.close(fd)

    def __getstate__(self) -> dict[str, Any]:  # DataLoader workers open their own files
        return {"cache_url": self.cache_url, "arrays": self.arrays, "shard_size": self.shard_size}

    def __setstate__(self, state: dict[str, Any]) -> None:
        self.__init__(state["cache_url"], state["arrays"], state["shard_size"])

    @property
    def fs(self) -> tuple[fsspec.AbstractFileSystem, str]:
        if self._fs_path is None:
            self._fs_path = filesystem(self.cache_url)
        return self._fs_path

    @property
    def local(self) -> bool:
        """Whether the cache is on the local file system (read with ``os.pread``)."""
        return isinstance(self.fs[0], LocalFileSystem)

    def path(self, name: str, shard: int) -> str:
        key = (name, shard)
        path = self._paths.get(key)
        if path is None:
            _, root = self.fs
            ndim = len(self.arrays[name].shape) + 1
            path = self._paths[key] = join(root, shard_file(name, ndim, shard))
        return path

    def _fd(self, path: str) -> int:
        """An open descriptor of a shard file; at most `MAX_OPEN_FILES` stay open (the least
        recently used is closed), since a cache of trainval's size has tens of thousands of shard
        files and a process may hold only so many descriptors."""
        fd = self._fds.get(path)
        if fd is None:
            if len(self._fds) >= MAX_OPEN_FILES:
                os.close(self._fds.popitem(last=False)[1])
            fd = self._fds[path] = os.open(path, os.O_RDONLY)
        else:
            self._fds.move_to_end(path)
        return fd

    def shard_index(self, name: str, shard: int) -> np.ndarray:
        """(S, 2) uint64 (offset, nbytes) of the shard's chunks; EMPTY marks unwritten chunks.

        Raises:
            CacheError: naming the shard file if it is missing, too short or its index checksum
                fails.
        """
        key = (name, shard)
        index = self._index.get(key)
        if index is None:
            path = self.path(name, shard)
            tail = 16 * self.shard_size + 4
            try:
                if self.local:
                    fd = self._fd(path)
                    size = os.fstat(fd).st_size
                    raw = os.pread(fd, min(tail, size), max(size - tail, 0))
                else:
                    fs, _ = self.fs
                    size = fs.size(path)
                    raw = fs.cat_file(path, start=max(size - tail, 0), end=size)
            except FileNotFoundError:
                raise CacheError(f"{path}: shard {shard} of '{name}' is missing") from None
            index = self._index[key] = self._parse_index(name, shard, raw, size)
        return index

    def _parse_index(self, name: str, shard: int, raw: bytes, size: int) -> np.ndarray:
        """The checked (S, 2) index from the last ``16 S + 4`` bytes ``raw`` of a ``size``-byte
        shard file."""
        n = self.shard_size
        path = self.path(name, shard)
        if len(raw) != 16 * n + 4 or crc32c(raw[:-4]) != raw[-4:]:
            raise CacheError(
                f"{path}: shard {shard} of '{name}' is truncated or corrupted (index checksum)"
            )
        index = np.frombuffer(raw[:-4], dtype="<u8").reshape(n, 2)
        used = index[:, 0] != EMPTY
        if np.any(index[used, 0] + index[used, 1] > size - (16 * n + 4)):
            raise CacheError(
                f"{path}: shard {shard} of '{name}' is truncated (chunks beyond the data)"
            )
        return index

    def _corrupted(self, name: str, shard: int, why: str) -> CacheError:
        return CacheError(
            f"{self.path(name, shard)}: shard {shard} of '{name}' is corrupted ({why})"
        )

    def _decode_run(
        self,
        name: str,
        shard: int,
        data: bytes,
        start: int,
        chunks: list[tuple[int, int, int]],
        out: np.ndarray,
    ) -> None:
        """Check and decode chunks ``(i, offset, nbytes)`` of shard file bytes ``data`` (which
        begin at file offset ``start``) into ``out[i]`` (``out`` C-contiguous, little-endian, one
        sample per row along its first axis)."""
        view = memoryview(data)
        per = out.nbytes // len(out) if len(out) else 0
        fast = ZSTD.fast
        if fast:
            src = np.frombuffer(data, dtype=np.uint8).ctypes.data if len(data) else 0
            dst = out.ctypes.data
        for i, offset, nbytes in chunks:
            lo = offset - start
            hi = lo + nbytes
            if nbytes < 4 or hi > len(data):
                raise self._corrupted(name, shard, "chunk checksum")
            if google_crc32c.value(view[lo : hi - 4]) != int.from_bytes(
                view[hi - 4 : hi], "little"
            ):
                raise self._corrupted(name, shard, "chunk checksum")
            try:
                if fast:
                    ZSTD.decode_addr(src + lo, nbytes - 4, dst + i * per, per)
                else:
                    ZSTD.decode_into(view[lo : hi - 4], out[i])
            except ValueError as exc:
                raise self._corrupted(name, shard, str(exc)) from None

    def _bytes(self, path: str, start: int, stop: int) -> bytes:
        """Bytes [start, stop) of a file: ``os.pread`` on a cached descriptor for local files."""
        if not self.local:
            fs, _ = self.fs
            return fs.cat_file(path, start=start, end=stop)
        return os.pread(self._fd(path), stop - start, start)

    def read(self, name: str, row: int, out: np.ndarray | None = None) -> np.ndarray:
        """One sample of one array: freshly decoded, or into ``out`` if given."""
        a = self.arrays[name]
        if out is None:
            target = np.empty((1, *a.shape), dtype=a.dtype)
        elif out.flags.c_contiguous:
            target = out.reshape(1, *a.shape)  # a view
        else:
            raise ValueError(f"'{name}': out must be C-contiguous")
        self.read_into(name, np.array([row], dtype=np.int64), target)
        return target[0] if out is None else out

    def read_into(self, name: str, rows: np.ndarray, out: np.ndarray) -> None:
        """Samples ``rows`` of array ``name`` decoded into ``out[i]`` (C-contiguous
        ``(len(rows), *shape)`` of the array's dtype; rows past the written ones read as zeros).

        The chunks of rows that follow each other in one shard lie back to back in its file: each
        such run is one read.
        """
        a = self.arrays[name]
        if out.shape != (len(rows), *a.shape) or out.dtype != np.dtype(a.dtype):
            raise ValueError(
                f"'{name}': out is {out.dtype}{out.shape}, not {a.dtype}{(len(rows), *a.shape)}"
            )
        if not out.flags.c_contiguous:
            raise ValueError(f"'{name}': out must be C-contiguous")
        if len(rows) == 0:
            return
        flat = out.reshape(len(rows), -1)
        s = self.shard_size
        run: list[tuple[int, int, int]] = []
        run_shard = -1
        for i, row in enumerate(rows.tolist()):
            shard, k = divmod(row, s)
            offset, nbytes = self.shard_index(name, shard)[k].tolist()
            if offset == _EMPTY:
                flat[i] = 0
                continue
            if run and (shard != run_shard or offset != run[-1][1] + run[-1][2]):
                self._read_run(name, run_shard, run, flat)
                run = []
            run.append((i, offset, nbytes))
            run_shard = shard
        if run:
            self._read_run(name, run_shard, run, flat)

    def _read_run(self, name: str, shard: int, run: list[tuple[int, int, int]], out: np.ndarray):
        start, stop = run[0][1], run[-1][1] + run[-1][2]
        path = self.path(name, shard)
        try:
            data = self._bytes(path, start, stop)
        except FileNotFoundError:
            raise CacheError(f"{path}: shard {shard} of '{name}' is missing") from None
        if len(data) != stop - start:
            raise CacheError(
                f"{path}: shard {shard} of '{name}' is truncated (chunks beyond the data)"
            )
        self._decode_run(name, shard, data, start, run, out)

    def load_shard(self, name: str, shard: int) -> tuple[bytes, np.ndarray]:
        """A shard's whole file (one read) and its checked index (`shard_index`), for decoding its
        chunks with `decode_chunks`."""
        fs, _ = self.fs
        path = self.path(name, shard)
        try:
            data = fs.cat_file(path)
        except FileNotFoundError:
            raise CacheError(f"{path}: shard {shard} of '{name}' is missing") from None
        key = (name, shard)
        if key not in self._index:  # the index is in the bytes just read
            self._index[key] = self._parse_index(
                name, shard, data[-(16 * self.shard_size + 4) :], len(data)
            )
        return data, self._index[key]

    def decode_chunks(
        self,
        name: str,
        shard: int,
        loaded: tuple[bytes, np.ndarray],
        ks: list[int],
        out: np.ndarray,
    ) -> None:
        """Samples ``ks`` (positions in the shard) of a `load_shard` result decoded into
        ``out[i]`` (C-contiguous, first axis ``len(ks)``; unwritten chunks read as zeros)."""
        data, index = loaded
        flat = out.reshape(len(ks), -1)
        chunks = []
        for i, k in enumerate(ks):
            offset, nbytes = index[k].tolist()
            if offset == _EMPTY:
                flat[i] = 0
            else:
                chunks.append((i, offset, nbytes))
        self._decode_run(name, shard, data, 0, chunks, flat)

    def read_shard(self, name: str, shard: int, count: int) -> np.ndarray:
        """The first ``count`` samples of a shard, from one read of the whole file:
        (count, *shape)."""
        a = self.arrays[name]
        out = np.empty((count, *a.shape), dtype=a.dtype)
        self.decode_chunks(name, shard, self.load_shard(name, shard), list(range(count)), out)
        return out


def read_manifest(fs: fsspec.AbstractFileSystem, path: str) -> dict[str, Any]:
    """A cache's manifest, checked: valid JSON, this schema version, its own digest.

    Raises:
        CacheError: naming the file when it is torn, edited, or of another schema version.
    """
    try:
        manifest = json.loads(fs.cat_file(path))
    except (UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise CacheError(f"{path}: not valid JSON (torn or edited): {exc}") from None
    if not isinstance(manifest, dict):
        raise CacheError(f"{path}: not a cache manifest (a JSON object)")
    if manifest.get("schema_version") != SCHEMA_VERSION:
        raise CacheError(
            f"{path}: schema version {manifest.get('schema_version')} != {SCHEMA_VERSION} of this "
            "riskprep; rebuild the cache (riskprep build with its spec)"
        )
    if manifest.get(MANIFEST_DIGEST) != manifest_digest(manifest):
        raise CacheError(
            f"{path}: edited or corrupted (its {MANIFEST_DIGEST} does not match its content)"
        )
    return manifest


class RiskCache:
    """A finished risk cache opened for reading (no torch).

    Opening validates the manifest (`read_manifest`; the spec hash recomputed from the stored spec;
    hash12 from the spec hash and the content versions) and the sha256 of the index. A cache of
    another content version opens (`stale` says so): its arrays keep their meaning. ``cache[i]``
    returns a dict of numpy arrays of sample i in storage dtypes (quantized fields stay uint8;
    `riskprep.schema.ArraySpec.scale` says how to dequantize).

    Args:
        path: the cache folder (local path or fsspec URL).
        fields: names to read (default: all stored arrays).
    """

    def __init__(self, path: str | os.PathLike, fields: tuple[str, ...] | None = None) -> None:
        self.url = str(path).rstrip("/")
        self.fs, self.root = filesystem(self.url)
        manifest_path = join(self.root, MANIFEST)
        if not self.fs.exists(manifest_path):
            hint = (
                " (a build is unfinished or running)"
                if self.fs.exists(join(self.root, ARRAYS))
                else ""
            )
            raise CacheError(f"{self.url}: no {MANIFEST}{hint}")
        self.manifest = read_manifest(self.fs, manifest_path)
        self.spec = spec_from_dict(self.manifest["spec"], where=manifest_path)
        if spec_hash(self.spec) != self.manifest.get("spec_hash"):
            raise CacheError(
                f"{manifest_path}: stored spec does not match its hash (edited or corrupted)"
            )
        if (
            cache_key(self.manifest["spec_hash"], self.content_version, self.extractor_version)
            != self.manifest["hash12"]
        ):
            raise CacheError(
                f"{manifest_path}: hash12 does not match the spec and versions it records (edited)"
            )
        arrays = sample_arrays(self.spec)
        unknown = [f for f in (fields or ()) if f not in arrays]
        if unknown:
            raise CacheError(f"{self.url}: no array '{unknown[0]}' (arrays: {', '.join(arrays)})")
        self.arrays = {k: arrays[k] for k in (fields or arrays)}
        index_path = join(self.root, INDEX)
        if not self.fs.exists(index_path):
            raise CacheError(f"{index_path}: missing")
        raw = self.fs.cat_file(index_path)
        if hashlib.sha256(raw).hexdigest() != self.manifest["files"][INDEX]:
            raise CacheError(
                f"{index_path}: corrupted or truncated (sha256 differs from the manifest)"
            )
        self.index = read_table(pa.BufferReader(raw))
        self.reader = ShardReader(self.url, self.arrays, self.spec.store.shard_size)
        self._image_groups: dict[int, dict[int, int]] = {}  # shard -> cache row -> row group

    def restrict(self, fields: tuple[str, ...]) -> None:
        """Read only ``fields`` (opened arrays, in that order) from now on; an empty tuple reads
        none.

        Raises:
            CacheError: naming the first of ``fields`` that is not an opened array.
        """
        unknown = [f for f in fields if f not in self.arrays]
        if unknown:
            raise CacheError(
                f"{self.url}: no array '{unknown[0]}' (arrays: {', '.join(self.arrays)})"
            )
        self.arrays = {k: self.arrays[k] for k in fields}
        self.reader = ShardReader(self.url, self.arrays, self.spec.store.shard_size)

    def view(self, fields: tuple[str, ...] | None = None) -> RiskCache:
        """The same open cache reading only ``fields`` (None: its opened arrays): the manifest,
        index and checks of this one are shared, nothing is read or verified again (one
        evaluation opens its cache once and hands views of it to its readers).

        Raises:
            CacheError: naming the first of ``fields`` that is not an opened array.
        """
        out = copy.copy(self)
        out.restrict(tuple(self.arrays) if fields is None else tuple(fields))
        return out

    @property
    def content_version(self) -> int:
        """`riskprep.versions.CONTENT_VERSION` of the code that built the cache."""
        return int(self.manifest["content_version"])

    @property
    def extractor_version(self) -> int:
        """`riskprep.versions.EXTRACTOR_VERSION` of the logs the cache was built from."""
        return int(self.manifest["extractor_version"])

    @property
    def stale(self) -> bool:
        """True when this riskprep would build other bytes (other content or extractor version)."""
        return (self.content_version, self.extractor_version) != (
            CONTENT_VERSION,
            EXTRACTOR_VERSION,
        )

    def __len__(self) -> int:
        return self.index.num_rows

    def __getitem__(self, row: int) -> dict[str, np.ndarray]:
        if not 0 <= row < len(self):
            raise IndexError(f"row {row} out of range for a cache of {len(self)} samples")
        return {name: self.reader.read(name, int(row)) for name in self.arrays}

    def read_into(self, rows: np.ndarray, out: dict[str, np.ndarray]) -> None:
        """Decode samples ``rows`` straight into ``out[name][i]`` (C-contiguous (len(rows), *shape)
        arrays of the storage dtypes, e.g. views of pinned or shared-memory tensors): no extra
        copy."""
        rows = np.asarray(rows, dtype=np.int64).reshape(-1)
        bad = rows[(rows < 0) | (rows >= len(self))]
        if len(bad):
            raise IndexError(f"row {int(bad[0])} out of range for a cache of {len(self)} samples")
        for name in out:
            self.reader.read_into(name, rows, out[name])

    @cached_property
    def cameras(self) -> CameraRecords:
        """The camera records of every row (`riskprep.cameras.CameraRecords`; all filenames empty
        when the dataroot had no camera sample_data), read once and checked against the
        manifest's sha256."""
        path = join(self.root, CAMERA_TABLE)
        if not self.fs.exists(path):
            raise CacheError(f"{path}: missing")
        raw = self.fs.cat_file(path)
        if hashlib.sha256(raw).hexdigest() != self.manifest["files"][CAMERA_TABLE]:
            raise CacheError(f"{path}: corrupted or truncated (sha256 differs from the manifest)")
        stored = self.spec.cameras.stored_size if self.spec.cameras.store_images else None
        return camera_records(
            read_table(pa.BufferReader(raw)),
            self.columns["token"],
            None if stored is None else (int(stored[0]), int(stored[1])),
        )

    def stored_images(self, row: int) -> dict[str, bytes]:
        """The JPEG bytes the cache stores of row ``row``'s camera images, by channel
        (``cameras.store_images``; page checksums are verified on every read).

        Raises:
            CacheError: the cache stores no images, or the shard's image file is missing or
                corrupted (naming it).
        """
        if not self.spec.cameras.store_images:
            raise CacheError(f"{self.url}: stores no camera images (cameras.store_images false)")
        shard = row // self.spec.store.shard_size
        path = join(self.root, image_file(shard))
        try:
            if shard not in self._image_groups:
                with self.fs.open(path, "rb") as f:
                    rows = pq.ParquetFile(f).read(columns=["row"]).column(0).to_numpy()
                first = np.flatnonzero(np.r_[True, rows[1:] != rows[:-1]])
                self._image_groups[shard] = dict(
                    zip(rows[first].tolist(), range(len(first)), strict=True)
                )
            group = self._image_groups[shard].get(row)
            if group is None:
                return {}
            with self.fs.open(path, "rb") as f:
                table = pq.ParquetFile(f, page_checksum_verification=True).read_row_group(group)
        except (OSError, pa.ArrowException) as exc:
            raise CacheError(f"{path}: stored images unreadable or corrupted ({exc})") from exc
        return dict(
            zip(table.column("channel").to_pylist(), table.column("jpeg").to_pylist(), strict=True)
        )

    @cached_property
    def columns(self) -> dict[str, np.ndarray]:
        """The index as numpy columns."""
        return {
            name: self.index.column(name).to_numpy(zero_copy_only=False)
            for name in self.index.column_names
        }

    def shard_rows(self, shard: int) -> range:
        s = self.spec.store.shard_size
        return range(shard * s, min((shard + 1) * s, len(self)))

    def read_shard(
        self, shard: int, fields: tuple[str, ...] | None = None
    ) -> dict[str, np.ndarray]:
        """The selected arrays (or ``fields`` among them) of a whole shard, one file read each:
        name -> (n, *shape)."""
        names = tuple(self.arrays) if fields is None else fields
        unknown = [f for f in names if f not in self.arrays]
        if unknown:
            raise KeyError(
                f"{self.url}: arrays {unknown} are not among the opened ones {sorted(self.arrays)}"
            )
        n = len(self.shard_rows(shard))
        return {name: self.reader.read_shard(name, shard, n) for name in names}

    def read_rows(
        self, rows: np.ndarray, fields: tuple[str, ...] | None = None
    ) -> dict[str, np.ndarray]:
        """The selected arrays (or ``fields``) of ``rows`` (ascending), shard by shard with one
        file read per shard and array: name -> (len(rows), *shape)."""
        rows = np.asarray(rows, dtype=np.int64)
        parts: dict[str, list[np.ndarray]] = {}
        for shard in np.unique(rows // self.spec.store.shard_size):
            data = self.read_shard(int(shard), fields)
            keep = np.isin(np.asarray(self.shard_rows(int(shard))), rows)
            for name, value in data.items():
                parts.setdefault(name, []).append(value[keep])
        return {name: np.concatenate(v) for name, v in parts.items()}

    def select(
        self,
        split: str | None = None,
        scenes: list[str] | None = None,
        full_future: bool | None = None,
    ) -> np.ndarray:
        """Rows (int64, ascending) matching every given filter."""
        c = self.columns
        keep = np.ones(len(self), dtype=bool)
        if split is not None:
            keep &= c["split"] == split
        if scenes is not None:
            keep &= np.isin(c["scene"], list(scenes))
        if full_future is not None:
            keep &= c["has_full_future"] == full_future
        return np.flatnonzero(keep).astype(np.int64)

    def verify(self) -> None:
        """Recheck the sha256 of every file (index, codebook, zarr metadata, shards) against the
        manifest.

        Raises:
            CacheError: naming the first file that is missing or differs.
        """
        bad = first_bad_file(self.fs, self.root, self.manifest["files"])
        if bad is not None:
            raise CacheError(f"{self.url}: file {bad[0]} is {bad[1]}")
        for shard in sorted(self.manifest["shards"], key=int):
            bad = first_bad_file(self.fs, self.root, self.manifest["shards"][shard]["files"])
            if bad is not None:
                raise CacheError(f"{self.url}: shard {shard} file {bad[0]} is {bad[1]}")
