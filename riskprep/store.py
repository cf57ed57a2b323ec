"""The risk cache on disk (README's risk-cache section): zarr v3 shards, parquet index, manifest.

::

    <root>/<spec.name>-<hash12>/
      manifest.json      written last, atomically; it records the sha256 of every other file and
                         its own (``manifest_sha256``, of its canonical JSON without that key)
      index.parquet      one row per sample (INDEX_SCHEMA)
      arrays.zarr/       zarr v3 group: one array per name of riskprep.schema.sample_arrays, sample
                         axis first, one chunk = one sample, one shard = store.shard_size samples,
                         zstd, then a crc32c per chunk
      codebook.json      the codebook the candidates came from
      units/<k>.json     build records of finished shards (resume); kept for inspection

The root may be a local path or an fsspec URL (``file://``, ``s3://``, ...). Reading a cache needs
only numpy, pyarrow, zarr (for its store metadata) and numcodecs; no devkit, numba or torch.

Shard files do not go through zarr's array API: a shard file is the concatenation of its chunks
(bytes codec + zstd + crc32c) followed by the shard index (offset, nbytes as little-endian uint64
per chunk, then a crc32c), zarr v3's ``sharding_indexed`` layout. `encode_shard` writes exactly that
(zarr creates the metadata and reads the files like its own; a test checks it), and `ShardReader`
reads and caches a shard's index once and then fetches and decodes single chunks: both are several
times faster than zarr's per-call machinery (``zarr.Array.__setitem__`` / ``__getitem__``).

Integrity: every read is checked. A shard's index carries a crc32c and so does each chunk (of its
compressed bytes, zarr's ``crc32c`` codec), so a truncated file or any flipped byte makes the read
raise `CacheError` naming the file, never return other numbers (without the chunk checksum, 98% of
single-bit flips in a zstd frame decode silently to different values). Opening a cache checks the
manifest's own digest and the sha256 of the index; `RiskCache.verify` rechecks every file.
"""

from __future__ import annotations

import hashlib
import json
import os
import posixpath
import socket
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from functools import cached_property
from typing import Any

import fsspec
import numpy as np
import pyarrow as pa
from numcodecs import Zstd

from riskprep.errors import CacheError
from riskprep.parquet import read_table
from riskprep.schema import ArraySpec, sample_arrays
from riskprep.spec import CacheSpec, canonical_json, spec_from_dict, spec_hash
from riskprep.versions import CONTENT_VERSION, EXTRACTOR_VERSION, SCHEMA_VERSION, cache_key

ARRAYS = "arrays.zarr"
MANIFEST = "manifest.json"
INDEX = "index.parquet"
CODEBOOK = "codebook.json"
UNITS = "units"
LOCK = "build.lock"
EMPTY = np.uint64(2**64 - 1)

INDEX_SCHEMA = pa.schema(
    [
        ("row", pa.int64()),
        ("token", pa.string()),
        ("scene", pa.string()),
        ("split", pa.string()),
        ("location", pa.string()),
        ("timestamp", pa.int64()),
        ("index_in_scene", pa.int32()),
        ("shard", pa.int32()),
        ("command", pa.int8()),
        ("ego_speed", pa.float32()),
        ("has_full_future", pa.bool_()),
        ("n_actors", pa.int32()),
        ("n_boxes_dropped", pa.int32()),
    ]
)


def cache_arrays(spec: CacheSpec) -> dict[str, ArraySpec]:
    """Every stored per-sample array of a spec, in storage order."""
    return sample_arrays(spec)


def filesystem(url: str) -> tuple[fsspec.AbstractFileSystem, str]:
    """fsspec filesystem and path of a local path or URL."""
    fs, path = fsspec.core.url_to_fs(url)
    return fs, path.rstrip("/")


def join(*parts: str) -> str:
    return posixpath.join(*parts)


def zarr_store(url: str):
    """A zarr store for a cache's ``arrays.zarr`` (local path or fsspec URL)."""
    import zarr

    if "://" in url and not url.startswith("file://"):
        return zarr.storage.FsspecStore.from_url(url)
    return zarr.storage.LocalStore(url.removeprefix("file://"))


def shard_file(name: str, ndim: int, shard: int) -> str:
    """Path of a shard file relative to the cache folder (zarr v3 default chunk key encoding)."""
    return join(ARRAYS, name, "c", str(shard), *(["0"] * (ndim - 1)))


def create_arrays(cache_url: str, spec: CacheSpec, n_samples: int) -> None:
    """Create (or re-open and check) the zarr group with one empty sharded array per name."""
    import zarr
    from zarr.codecs import Crc32cCodec, ZstdCodec

    group = zarr.open_group(store=zarr_store(join(cache_url, ARRAYS)), mode="a", zarr_format=3)
    s = spec.store.shard_size
    for name, a in cache_arrays(spec).items():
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


def crc32c(data: bytes | memoryview) -> bytes:
    """The crc32c of ``data`` as 4 little-endian bytes (zarr's ``crc32c`` codec and shard index)."""
    import google_crc32c

    return np.uint32(google_crc32c.value(data)).astype("<u4").tobytes()


def write_shard(
    cache_url: str, spec: CacheSpec, shard: int, buffers: dict[str, np.ndarray]
) -> dict[str, str]:
    """Write one whole shard of every array (one file each); returns relative path -> sha256 of
    the bytes written. The arrays' zarr metadata must exist (`create_arrays`)."""
    fs, root = filesystem(cache_url)
    digests = {}
    for rel, data in shard_files(spec, shard, buffers).items():
        with writing(f"{cache_url}: shard {shard} file {rel}"):
            fs.makedirs(posixpath.dirname(join(root, rel)), exist_ok=True)
            with fs.open(join(root, rel), "wb") as f:
                f.write(data)
        digests[rel] = hashlib.sha256(data).hexdigest()
    return digests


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


class ShardReader:
    """Direct chunk reads from zarr v3 shard files, with each shard's index read once.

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
        self._fds: dict[str, int] = {}
        self._codec = Zstd()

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

    def path(self, name: str, shard: int) -> str:
        fs, root = self.fs
        return join(root, shard_file(name, len(self.arrays[name].shape) + 1, shard))

    def shard_index(self, name: str, shard: int) -> np.ndarray:
        """(S, 2) uint64 (offset, nbytes) of the shard's chunks; EMPTY marks unwritten chunks.

        Raises:
            CacheError: naming the shard file if it is missing, too short or its index checksum
                fails.
        """
        key = (name, shard)
        if key not in self._index:
            fs, _ = self.fs
            path = self.path(name, shard)
            tail = 16 * self.shard_size + 4
            try:
                size = fs.size(path)
                raw = fs.cat_file(path, start=max(size - tail, 0), end=size)
            except FileNotFoundError:
                raise CacheError(f"{path}: shard {shard} of '{name}' is missing") from None
            self._index[key] = self._parse_index(name, shard, raw, size)
        return self._index[key]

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

    def _decode(
        self, name: str, shard: int, raw: bytes, out: np.ndarray | None = None
    ) -> np.ndarray:
        a = self.arrays[name]
        raw = memoryview(raw)
        if len(raw) < 4 or crc32c(raw[:-4]) != raw[-4:]:
            raise CacheError(
                f"{self.path(name, shard)}: shard {shard} of '{name}' is corrupted (chunk checksum)"
            )
        raw = raw[:-4]
        try:
            if out is not None:  # decode in place (``out`` is C-contiguous, little-endian)
                self._codec.decode(raw, out=out.reshape(-1).view(np.uint8))
                return out
            data = self._codec.decode(raw)
            return np.frombuffer(data, dtype=np.dtype(a.dtype).newbyteorder("<")).reshape(a.shape)
        except (RuntimeError, ValueError) as exc:
            raise CacheError(
                f"{self.path(name, shard)}: shard {shard} of '{name}' is corrupted ({exc})"
            ) from None

    def _bytes(self, path: str, start: int, stop: int) -> bytes:
        """Bytes [start, stop) of a file: ``os.pread`` on a cached descriptor for local files."""
        from fsspec.implementations.local import LocalFileSystem

        fs, _ = self.fs
        if not isinstance(fs, LocalFileSystem):
            return fs.cat_file(path, start=start, end=stop)
        fd = self._fds.get(path)
        if fd is None:
            fd = self._fds[path] = os.open(path, os.O_RDONLY)
        return os.pread(fd, stop - start, start)

    def read(self, name: str, row: int, out: np.ndarray | None = None) -> np.ndarray:
        """One sample of one array: freshly decoded (read-only), or into ``out`` if given."""
        shard, k = divmod(row, self.shard_size)
        offset, nbytes = self.shard_index(name, shard)[k]
        a = self.arrays[name]
        if offset == EMPTY:
            if out is None:
                return np.zeros(a.shape, dtype=a.dtype)
            out[...] = 0
            return out
        return self._decode(
            name, shard, self._bytes(self.path(name, shard), int(offset), int(offset + nbytes)), out
        )

    def read_shard(self, name: str, shard: int, count: int) -> np.ndarray:
        """The first ``count`` samples of a shard, from one read of the whole file:
        (count, *shape)."""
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
        index = self._index[key]
        a = self.arrays[name]
        out = np.zeros((count, *a.shape), dtype=a.dtype)
        for k in range(count):
            offset, nbytes = index[k]
            if offset != EMPTY:
                out[k] = self._decode(name, shard, data[int(offset) : int(offset + nbytes)])
        return out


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


MANIFEST_DIGEST = "manifest_sha256"


def manifest_digest(manifest: dict[str, Any]) -> str:
    """sha256 of the canonical JSON of a manifest without its own digest."""
    return hashlib.sha256(
        canonical_json({k: v for k, v in manifest.items() if k != MANIFEST_DIGEST}).encode()
    ).hexdigest()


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
        arrays = cache_arrays(self.spec)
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
        return {name: self.reader.read(name, row) for name in self.arrays}

    def read_into(self, rows: np.ndarray, out: dict[str, np.ndarray]) -> None:
        """Decode samples ``rows`` straight into ``out[name][i]`` (C-contiguous (len(rows), *shape)
        arrays of the storage dtypes, e.g. views of pinned or shared-memory tensors): no extra
        copy."""
        for i, row in enumerate(rows):
            if not 0 <= row < len(self):
                raise IndexError(f"row {row} out of range for a cache of {len(self)} samples")
            for name in out:
                # a view, also for 0-d samples
                self.reader.read(name, int(row), out[name][i : i + 1])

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
