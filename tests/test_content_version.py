"""Content versions: the golden digests that force a version bump, and what a stale cache or logs
folder does (`riskprep.versions`).

The golden file ``tests/golden/content.json`` holds, per version, the sha256 of every array of the
toy cache (the toy logs at the mini spec, the `toy_cache` fixture) and of every table of the real
mini logs, with the fingerprint of the dataroot they were extracted from. A change to those bytes
fails here unless CONTENT_VERSION (or EXTRACTOR_VERSION) was bumped in the same change and the new
digests recorded::

    NUMBA_CACHE_DIR=.cache/numba .venv/bin/python tests/test_content_version.py
"""

from __future__ import annotations

import hashlib
import json
import shutil
import sys
from pathlib import Path

import numpy as np
import pytest

from riskprep import RiskCache
from riskprep.build import build_cache
from riskprep.errors import CacheError, LogsError
from riskprep.parquet import read_table
from riskprep.sample import SamplePipeline
from riskprep.sources import open_logs
from riskprep.store.layout import MANIFEST_DIGEST, manifest_digest
from riskprep.versions import CONTENT_VERSION, EXTRACTOR_VERSION, cache_key

sys.path.insert(0, str(Path(__file__).resolve().parent))
from conftest import build_request, shard_digests  # noqa: E402

GOLDEN = Path(__file__).resolve().parent / "golden" / "content.json"
RECORD = "NUMBA_CACHE_DIR=.cache/numba .venv/bin/python tests/test_content_version.py"


def _sha(data: bytes) -> str:
    return hashlib.sha256(data).hexdigest()


def cache_digests(cache_dir: str) -> dict[str, str]:
    """sha256 of every array (all rows, little-endian storage bytes) and of the index's content."""
    cache = RiskCache(cache_dir)
    data = cache.read_rows(np.arange(len(cache)))
    out = {
        name: _sha(np.ascontiguousarray(v, dtype=v.dtype.newbyteorder("<")).tobytes())
        for name, v in data.items()
    }
    out["index"] = _sha(json.dumps(cache.index.to_pydict(), sort_keys=True).encode())
    return dict(sorted(out.items()))


def logs_digests(logs_dir: Path) -> dict[str, str]:
    """sha256 of the content of every canonical table and map table."""
    paths = sorted(logs_dir.glob("*.parquet")) + sorted((logs_dir / "maps").glob("*.parquet"))
    return {
        str(p.relative_to(logs_dir)): _sha(
            json.dumps(read_table(p).to_pydict(), sort_keys=True).encode()
        )
        for p in paths
    }


def _check(kind: str, version_name: str, version: int, digests: dict[str, str]) -> None:
    golden = json.loads(GOLDEN.read_text())[kind]
    assert golden["version"] == version, (
        f"{version_name} is {version} but the golden {kind} digests are of version "
        f"{golden['version']}: record the new ones with `{RECORD}`"
    )
    changed = sorted(
        k for k in set(golden["sha256"]) | set(digests) if golden["sha256"].get(k) != digests.get(k)
    )
    assert not changed, (
        f"the bytes of {', '.join(changed)} changed but {version_name} is still {version}: "
        f"bump {version_name} in riskprep/versions.py in this change "
        "(a build of this code is another cache) and record the digests with "
        f"`{RECORD}` (if you changed tests/toylogs.py instead, record them without a bump)"
    )


def test_toy_cache_bytes_are_those_of_this_content_version(toy_cache):
    _check("toy_cache", "CONTENT_VERSION", CONTENT_VERSION, cache_digests(toy_cache))


def dataroot_fingerprint(dataroot: Path) -> str:
    """sha256 over the names and bytes of a v1.0-mini dataroot's metadata tables and vector maps:
    the dataroot the golden logs digests were recorded on."""
    digest = hashlib.sha256()
    files = sorted((dataroot / "v1.0-mini").glob("*.json"))
    files += sorted((dataroot / "maps" / "expansion").glob("*.json"))
    for path in files:
        digest.update(str(path.relative_to(dataroot)).encode() + b"\0" + path.read_bytes())
    return digest.hexdigest()


def test_real_mini_logs_are_those_of_this_extractor_version(real_mini, real_logs_dir, tmp_path):
    """On the dataroot the golden digests were recorded on (the reference dataroot), the logs
    digests are the golden ones. On any other v1.0-mini (a user's download) there is nothing
    recorded to compare with: its logs must then at least be reproducible, a second extraction
    giving the same digests."""
    digests = logs_digests(real_logs_dir)
    if dataroot_fingerprint(real_mini) == json.loads(GOLDEN.read_text())["real_mini_logs"].get(
        "dataroot_sha256"
    ):
        _check("real_mini_logs", "EXTRACTOR_VERSION", EXTRACTOR_VERSION, digests)
        return
    from riskprep.sources.nuscenes import NuScenesSource

    NuScenesSource(real_mini, "v1.0-mini").extract(tmp_path / "again", progress=False)
    assert logs_digests(tmp_path / "again") == digests


def test_a_resume_over_units_of_another_content_version_refuses(
    built, spec4, toy_logs_dir, tmp_path
):
    name = Path(built.cache).name
    shutil.copytree(built.cache, tmp_path / name)
    unit = tmp_path / name / "units" / "7.json"
    record = json.loads(unit.read_text())
    unit.write_text(json.dumps({**record, "content_version": CONTENT_VERSION - 1}))
    with pytest.raises(CacheError) as err:
        build_cache(build_request(spec4, toy_logs_dir, tmp_path, workers=1))
    message = str(err.value)
    assert f"shard 7 was built by content version {CONTENT_VERSION - 1}" in message
    assert f"this riskprep is {CONTENT_VERSION}" in message and "rerun riskprep build" in message


def test_a_resume_after_a_source_edit_checks_two_units_and_refuses_other_bytes(
    built, spec4, toy_logs_dir, tmp_path, monkeypatch
):
    """An edit without a CONTENT_VERSION bump: the same bytes resume, other bytes are refused."""
    import riskprep.build as build

    name = Path(built.cache).name
    shutil.copytree(built.cache, tmp_path / name)
    original = json.loads((tmp_path / name / "units" / "0.json").read_text())["sources"]
    # an edit that keeps the bytes
    monkeypatch.setattr(build, "sources_digest", lambda folder="": "refactor0000")
    resumed = build_cache(build_request(spec4, toy_logs_dir, tmp_path, workers=1))
    assert resumed.skipped == 21 and shard_digests(resumed.cache) == shard_digests(built.cache)
    assert json.loads((tmp_path / name / "units" / "sources.json").read_text()) == sorted(
        [original, "refactor0000"]
    )
    assert RiskCache(resumed.cache).manifest["sources_digest"] == "refactor0000"
    stored = SamplePipeline.stored

    def edited(pipeline, row):  # an edit of the occupancy raster, without a bump
        arrays, meta = stored(pipeline, row)
        return {**arrays, "occ": 1 - arrays["occ"]}, meta

    monkeypatch.setattr(build, "sources_digest", lambda folder="": "fieldsedit00")
    monkeypatch.setattr(SamplePipeline, "stored", edited)
    with pytest.raises(CacheError) as err:
        build_cache(build_request(spec4, toy_logs_dir, tmp_path, workers=1))
    message = str(err.value)
    assert "sources changed since this cache was built (sources fieldsedit00" in message
    assert (
        "other bytes for shard 0 (occ)" in message
        and "bump CONTENT_VERSION in riskprep/versions.py" in message
    )
    assert shard_digests(str(tmp_path / name)) == shard_digests(built.cache)  # nothing overwritten


def test_logs_of_another_extractor_version_are_refused_with_the_command(toy_logs_dir, tmp_path):
    copy = tmp_path / "logs"
    shutil.copytree(toy_logs_dir, copy)
    meta = json.loads((copy / "logs.json").read_text())
    (copy / "logs.json").write_text(
        json.dumps({**meta, "extractor_version": EXTRACTOR_VERSION + 1})
    )
    with pytest.raises(LogsError) as err:
        open_logs(copy)
    message = str(err.value)
    assert (
        f"extractor version {EXTRACTOR_VERSION + 1}" in message
        and f"writes version {EXTRACTOR_VERSION}" in message
    )
    assert (
        f"riskprep extract --dataroot {meta['dataroot'] if 'dataroot' in meta else 'DATAROOT'}"
        in message
    )


def _as_if_built_by(cache_dir: Path, content_version: int) -> None:
    """Rewrite a manifest as an older riskprep would have signed it."""
    path = cache_dir / "manifest.json"
    m = {k: v for k, v in json.loads(path.read_text()).items() if k != MANIFEST_DIGEST}
    m = {
        **m,
        "content_version": content_version,
        "hash12": cache_key(m["spec_hash"], content_version, m["extractor_version"]),
    }
    path.write_text(json.dumps({**m, MANIFEST_DIGEST: manifest_digest(m)}))


def test_a_cache_of_another_content_version_opens_stale_and_evaluation_warns(built, tmp_path):
    from riskprep.inspection import format_report, inspect_cache
    from riskworld_model.checkpoint import cache_identity
    from riskworld_model.evaluate import cache_warnings

    current = RiskCache(built.cache)
    assert current.content_version == CONTENT_VERSION and not current.stale
    assert cache_warnings(current, {"cache": cache_identity(current)}) == []
    copy = tmp_path / "old"
    shutil.copytree(built.cache, copy)
    _as_if_built_by(copy, CONTENT_VERSION - 1)
    old = RiskCache(copy)
    assert old.stale and old.content_version == CONTENT_VERSION - 1
    assert "STALE" in format_report(inspect_cache(str(copy)))
    warnings = cache_warnings(old, {"cache": cache_identity(current)})
    assert len(warnings) == 2
    assert f"content_version {CONTENT_VERSION} -> {CONTENT_VERSION - 1}" in warnings[0]
    assert f"built by content version {CONTENT_VERSION - 1}" in warnings[1]


def _record() -> None:
    """Rebuild the toy cache and extract the real mini logs (of `REAL_MINI`: the reference
    dataroot, unless ``RISKWORLD_REAL_MINI`` names another) in a temporary folder; write the
    golden."""
    import tempfile

    from conftest import REAL_MINI, SPECS
    from toylogs import default_scenes, write_toy_logs

    from riskprep.sources.nuscenes import NuScenesSource

    with tempfile.TemporaryDirectory() as tmp:
        logs = write_toy_logs(Path(tmp) / "toy_logs", default_scenes())
        cache = build_cache(
            build_request(SPECS / "mini.toml", logs, Path(tmp) / "cache", workers=1)
        ).cache
        real = Path(tmp) / "real_logs"
        NuScenesSource(REAL_MINI, "v1.0-mini").extract(real, progress=False)
        golden = {
            "toy_cache": {"version": CONTENT_VERSION, "sha256": cache_digests(cache)},
            "real_mini_logs": {
                "version": EXTRACTOR_VERSION,
                "dataroot_sha256": dataroot_fingerprint(REAL_MINI),
                "sha256": logs_digests(real),
            },
        }
    GOLDEN.parent.mkdir(exist_ok=True)
    GOLDEN.write_text(json.dumps(golden, indent=1, sort_keys=True) + "\n")
    print(
        f"recorded {GOLDEN}: content version {CONTENT_VERSION}, "
        f"extractor version {EXTRACTOR_VERSION}"
    )


if __name__ == "__main__":
    _record()


def test_every_numba_kernel_lives_in_the_keyed_raster_package():
    """The JIT cache is keyed by ``riskprep/raster/`` alone, so no module outside it may use
    numba (a kernel elsewhere would load stale machine code after an edit)."""
    root = Path(__file__).resolve().parents[1] / "riskprep"
    outside = [
        p.relative_to(root).as_posix()
        for p in root.rglob("*.py")
        if "raster" not in p.relative_to(root).parts
        and any(
            line.strip().startswith(("import numba", "from numba"))
            for line in p.read_text().splitlines()
        )
    ]
    assert outside == []


def test_the_jit_cache_is_keyed_by_the_sources(tmp_path):
    """numba checks only a kernel's own file: an edit to an inlined helper must not reuse old
    code."""
    import os
    import subprocess

    copy = tmp_path / "src"
    shutil.copytree(
        Path(__file__).resolve().parents[1] / "riskprep",
        copy / "riskprep",
        ignore=shutil.ignore_patterns("__pycache__"),
    )
    code = (
        "import os, subprocess, sys, riskprep; print(os.environ['NUMBA_CACHE_DIR']); "
        "print(subprocess.run([sys.executable, '-c', "
        "'import os, riskprep; print(os.environ[\"NUMBA_CACHE_DIR\"])'], "
        "capture_output=True, text=True).stdout.strip())"
    )

    def keyed() -> str:
        env = {**os.environ, "PYTHONPATH": str(copy), "NUMBA_CACHE_DIR": str(tmp_path / "numba")}
        parent, child = subprocess.run(
            [sys.executable, "-c", code],
            env=env,
            capture_output=True,
            text=True,
            check=True,
            cwd=tmp_path,
        ).stdout.split()
        assert child == parent  # a worker process uses the folder of its parent
        assert Path(parent).parent == tmp_path / "numba" and Path(parent).name.startswith(
            "riskprep-"
        )
        return parent

    before = keyed()
    assert keyed() == before
    cli = copy / "riskprep" / "cli.py"
    cli.write_text(cli.read_text() + "\n# an edit outside the kernels keeps their compiled code\n")
    assert keyed() == before
    grid = copy / "riskprep" / "raster" / "grid.py"
    grid.write_text(
        grid.read_text() + "\n# an edit to a helper that kernels in other files inline\n"
    )
    assert keyed() != before


def test_logs_from_other_extractor_sources_warn_with_the_extract_command(
    spec4, toy_logs_dir, tmp_path, capsys
):
    from riskprep.build import BuildRequest, _ensure_logs
    from riskprep.versions import sources_digest

    copy = tmp_path / "logs"
    shutil.copytree(toy_logs_dir, copy)
    dataroot = tmp_path / "dataroot"
    meta = json.loads((copy / "logs.json").read_text())
    req = BuildRequest(
        spec_path=spec4,
        dataroot=dataroot,
        version="toy",
        out=str(tmp_path),
        logs=copy,
        progress=False,
    )
    for sources, warned in ((sources_digest("sources"), False), ("0ld50urce5", True)):
        (copy / "logs.json").write_text(
            json.dumps(
                {
                    **meta,
                    "dataroot": str(dataroot.resolve()),
                    "version": "toy",
                    "extractor_sources": sources,
                }
            )
        )
        assert _ensure_logs(req) == copy
        err = capsys.readouterr().err
        assert ("was extracted by other extractor sources (0ld50urce5" in err) == warned, err
        assert (
            f"riskprep extract --dataroot {dataroot} --version toy --out {copy}" in err
        ) == warned
