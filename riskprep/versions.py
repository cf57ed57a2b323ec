"""The versions that say what a cache or a logs folder holds, and the cache key built from them.

Four integers, each bumped by hand in the change that needs it:

* `SCHEMA_VERSION`: the on-disk cache layout and array contract (names, shapes, dtypes, codecs).
  A reader refuses a cache of another schema version.
* `CONTENT_VERSION`: the bytes a build writes for given logs and spec: the rasterizer
  (`riskprep.fields`, `riskprep.raster`), the labels and targets, the codebook fit, the
  quantization. Bump it in any change that alters one stored byte of a cache.
* `LOGS_SCHEMA_VERSION`: the canonical logs layout (`riskprep.sources.base`).
* `EXTRACTOR_VERSION`: the rows the extractors write for a given dataroot
  (`riskprep.sources.nuscenes`, `riskprep.sources.av2`). Bump it in any change that alters the
  logs' content (the golden digests cover the nuScenes logs; ``tests/test_av2.py`` checks the
  AV2 logs against their files).

Why explicit versions and not a digest of the source files: a digest changes with every comment,
rename or refactor and would force hour-long rebuilds of unchanged caches, and it cannot tell a
reader what changed. A missed bump is caught instead by the golden test
(``tests/test_content_version.py``): it records the sha256 of every array of a toy cache and of
every table of the real mini logs, per version, and fails when the bytes change while the version
stays.

Which code built a cache is recorded too (`sources_digest`, in every unit record and the manifest):
a resume after any edit of the sources first rebuilds two finished units in memory (the first, the
busiest) and refuses when their bytes differ, so a forgotten bump is caught at build time as well,
not only by the golden test.

The cache key ``hash12`` (`cache_key`) covers the spec, `SCHEMA_VERSION`, `CONTENT_VERSION` and
`EXTRACTOR_VERSION`: a build after a content change goes to a new folder instead of resuming into
the old bytes, and the old cache stays readable (its manifest records the versions it was built
with; `riskprep.store.reader.RiskCache.stale` says whether they are the current ones).
"""

from __future__ import annotations

import functools
import hashlib
import json
from pathlib import Path

SCHEMA_VERSION = 5
"""Cache layout and spec fields; 5: the camera table ``cameras.parquet``; 4: the inert
``ego.use_can`` removed from the spec; 3: a crc32c per chunk, a self-checking manifest (2, zstd
frame checksums, was a development state)."""

CONTENT_VERSION = 1
"""Bytes a build writes for given logs and spec."""

LOGS_SCHEMA_VERSION = 2
"""Canonical logs layout; 2: the cameras table."""

EXTRACTOR_VERSION = 2
"""Rows the extractors write for a given dataroot; 2: camera records."""


def cache_key(
    spec_hash: str,
    content_version: int = CONTENT_VERSION,
    extractor_version: int = EXTRACTOR_VERSION,
) -> str:
    """``hash12``: the first 12 hex digits of the sha256 of the spec hash and content versions."""
    payload = json.dumps(
        {
            "spec_hash": spec_hash,
            "content_version": content_version,
            "extractor_version": extractor_version,
        },
        sort_keys=True,
        separators=(",", ":"),
    )
    return hashlib.sha256(payload.encode()).hexdigest()[:12]


@functools.cache
def sources_digest(folder: str = "") -> str:
    """First 12 hex digits of the sha256 of riskprep's Python sources (those under ``folder``, e.g.
    ``"sources"``, when given): which code built a unit or extracted logs. Not part of any key: a
    resume after a change of it rebuilds a sample of units to check the bytes (`riskprep.build`)."""
    root = Path(__file__).resolve().parent
    digest = hashlib.sha256()
    for path in sorted((root / folder).rglob("*.py")):
        digest.update(path.relative_to(root).as_posix().encode() + b"\0" + path.read_bytes())
    return digest.hexdigest()[:12]
