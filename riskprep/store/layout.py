"""The risk cache's on-disk layout, shared by its reader and writer: names, index schema, paths.

::

    <root>/<spec.name>-<hash12>/
      manifest.json      written last, atomically; it records the sha256 of every other file and
                         its own (``manifest_sha256``, of its canonical JSON without that key)
      index.parquet      one row per sample (INDEX_SCHEMA)
      arrays.zarr/       zarr v3 group: one array per name of riskprep.schema.sample_arrays, sample
                         axis first, one chunk = one sample, one shard = store.shard_size samples,
                         zstd, then a crc32c per chunk
      codebook.json      the codebook the candidates came from
      cameras.parquet    one row per camera image of a sample (CAMERAS_SCHEMA; no rows when the
                         dataroot had no camera sample_data): `riskprep.cameras`
      images/<k>.parquet the images of shard k as JPEG bytes (IMAGES_SCHEMA, one row group per
                         sample, page checksums), only with ``cameras.store_images``
      units/<k>.json     build records of finished shards (resume); kept for inspection

The root may be a local path or an fsspec URL (``file://``, ``s3://``, ...).

Shard files do not go through zarr's array API: a shard file is the concatenation of its chunks
(bytes codec + zstd + crc32c) followed by the shard index (offset, nbytes as little-endian uint64
per chunk, then a crc32c), zarr v3's ``sharding_indexed`` layout. `encode_shard`
(`riskprep.store.writer`) writes exactly that (zarr creates the metadata and reads the files like
its own; a test checks it), and `ShardReader` (`riskprep.store.reader`) reads and caches a shard's
index once and then fetches and decodes single chunks: both are several times faster than zarr's
per-call machinery (``zarr.Array.__setitem__`` / ``__getitem__``).
"""

from __future__ import annotations

import hashlib
import posixpath
from typing import Any

import fsspec
import numpy as np
import pyarrow as pa

from riskprep.spec import canonical_json

ARRAYS = "arrays.zarr"
MANIFEST = "manifest.json"
INDEX = "index.parquet"
CODEBOOK = "codebook.json"
CAMERA_TABLE = "cameras.parquet"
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


CAMERAS_SCHEMA = pa.schema(
    [
        ("row", pa.int64()),
        ("channel", pa.string()),  # one of riskprep.cameras.CAMERAS
        ("token", pa.string()),  # the camera's sample_data
        ("filename", pa.string()),  # relative to the dataroot
        ("timestamp", pa.int64()),  # the camera's own time, microseconds
        ("width", pa.int32()),
        ("height", pa.int32()),
        ("intrinsic", pa.list_(pa.float64(), 9)),  # row-major 3 x 3
        # row-major 4 x 4: camera frame (x right, y down, z forward) -> planning frame (the
        # sample's LIDAR_TOP frame), from the camera's calibration and its own ego pose
        ("cam_to_plan", pa.list_(pa.float64(), 16)),
    ]
)


IMAGES_SCHEMA = pa.schema(
    [
        ("row", pa.int64()),
        ("channel", pa.string()),
        ("jpeg", pa.binary()),  # at spec.cameras.stored_size, riskprep.images.fit_geometry
    ]
)


def image_file(shard: int) -> str:
    """Path of a shard's stored images relative to the cache folder."""
    return join("images", f"{shard}.parquet")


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


def crc32c(data: bytes | memoryview) -> bytes:
    """The crc32c of ``data`` as 4 little-endian bytes (zarr's ``crc32c`` codec and shard index)."""
    import google_crc32c

    return np.uint32(google_crc32c.value(data)).astype("<u4").tobytes()


MANIFEST_DIGEST = "manifest_sha256"


def manifest_digest(manifest: dict[str, Any]) -> str:
    """sha256 of the canonical JSON of a manifest without its own digest."""
    return hashlib.sha256(
        canonical_json({k: v for k, v in manifest.items() if k != MANIFEST_DIGEST}).encode()
    ).hexdigest()
