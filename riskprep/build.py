"""Cache build: canonical logs -> risk cache, in work units of whole shards.

A work unit is one shard: the contiguous cache rows ``k*S .. k*S + S - 1``. It computes every
sample in memory, encodes and writes each array's shard file once, reads the files back and checks
their sha256 against the bytes it encoded, and only then records completion in ``units/<k>.json``
(with those sha256 and the index rows of its samples). A rerun skips units whose record and
files agree and redoes the others, so a killed build resumes where it stopped. A lock refuses a
second concurrent builder. The manifest is written last.

Faults: a write that fails (disk full, read-only or vanished folder) raises `CacheError` naming the
shard or file, and its unit is not recorded; Ctrl-C or SIGTERM (`riskprep.commands.run` turns it
into ``KeyboardInterrupt``) stops the workers, releases the lock and records nothing partial; a
unit recorded by another content version refuses the resume, naming both versions. A rerun after
any of these resumes to the bytes of a clean build.

Units run through joblib: locally on loky processes, or on a Dask distributed cluster through
joblib's dask backend (``backend="dask"``; a ``LocalCluster`` of ``workers`` processes when no
scheduler address is given). Both compute the same bytes.

Cache rows are the samples of the requested splits, split by split in the order given, each in
canonical-log order (scene by scene, in time order), so that shards rarely mix splits.
"""

from __future__ import annotations

import hashlib
import json
import signal
import subprocess
import sys
import time
import typing
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
from tqdm import tqdm

import riskprep
from riskprep.cameras import CAMERAS, camera_table, stored_images
from riskprep.choices import check_choices
from riskprep.codebook import Codebook, dumps_codebook, fit_codebook, load_codebook, loads_codebook
from riskprep.errors import CacheError, CodebookError
from riskprep.maps import MapIndex
from riskprep.sample import SamplePipeline
from riskprep.schema import PRIVILEGED_INPUTS, sample_arrays
from riskprep.sources import ADAPTERS, SourceName, open_logs
from riskprep.sources.base import LogsWindow
from riskprep.spec import CacheSpec, load_spec, spec_from_dict, spec_hash
from riskprep.store.layout import (
    ARRAYS,
    CAMERA_TABLE,
    CODEBOOK,
    INDEX,
    INDEX_SCHEMA,
    LOCK,
    MANIFEST,
    MANIFEST_DIGEST,
    UNITS,
    filesystem,
    join,
    manifest_digest,
)
from riskprep.store.reader import first_bad_file, sha256_of
from riskprep.store.writer import (
    BuildLock,
    create_arrays,
    shard_files,
    write_bytes_atomic,
    write_images,
    write_json_atomic,
    write_shard,
    write_text_atomic,
    writing,
)
from riskprep.versions import CONTENT_VERSION, EXTRACTOR_VERSION, SCHEMA_VERSION, sources_digest

Backend = Literal["loky", "dask"]
"""The parallel engines of a build: loky processes on this machine, or Dask (via joblib)."""
BACKENDS: tuple[str, ...] = typing.get_args(Backend)


@dataclass(frozen=True)
class BuildRequest:
    """What to build.

    Attributes:
        spec_path: cache spec TOML.
        dataroot, version: the dataroot and version of ``source`` (extracted if ``logs`` is
            missing; ``dataroot`` may be None when ``logs`` holds finished canonical logs): a
            nuScenes version, or for AV2 ``av2-sensor`` / ``av2-sensor-<split>``.
        out: output root (local path or fsspec URL); the cache goes to ``out/<name>-<hash12>``.
        logs: canonical logs folder (local); default ``out/logs/<dataroot name>-<version>``.
        workers: parallel work units.
        backend: ``loky`` or ``dask``.
        scheduler: Dask scheduler address (``backend="dask"``); default a LocalCluster.
        splits: splits to include, in row order.
        codebook: an existing codebook JSON to use instead of fitting one on the logs' train split
            (required when the logs hold no train split).
        progress: show progress bars.
        source: the adapter that extracts ``dataroot`` (`riskprep.sources.ADAPTERS`).
    """

    spec_path: Path
    dataroot: Path | None
    version: str
    out: str
    logs: Path | None = None
    workers: int = 2
    backend: Backend = "loky"
    scheduler: str | None = None
    splits: tuple[str, ...] = ("train", "val")
    codebook: Path | None = None
    progress: bool = True
    source: SourceName = "nuscenes"

    def __post_init__(self) -> None:
        check_choices(self)


@dataclass
class BuildSummary:
    """What a build did."""

    cache: str
    samples: int
    shards: int
    built: int
    skipped: int
    seconds: float
    bytes: int
    per_split: dict[str, int] = field(default_factory=dict)
    # the parallel stage alone (work units), without start-up and the final writes
    unit_seconds: float = 0.0

    def format(self) -> str:
        # shards are equal but the last
        built_samples = self.samples * self.built / max(self.shards, 1)
        rate = built_samples / max(self.unit_seconds, 1e-9) if self.built else 0.0
        return (
            f"cache: {self.cache}\n"
            f"samples: {self.samples} "
            f"({', '.join(f'{k}={v}' for k, v in self.per_split.items())}), "
            f"shards: {self.shards} (built {self.built}, already done {self.skipped})\n"
            f"time: {self.seconds:.1f} s ({rate:.1f} samples/s in the work units), "
            f"size: {self.bytes / 2**20:.1f} MiB "
            f"({self.bytes / max(self.samples, 1) / 1024:.1f} KiB per sample)"
        )


# ------------------------------------------------------------------------------------- one sample


# -------------------------------------------------------------------------------------- one unit


@dataclass(frozen=True)
class Unit:
    """One work unit: a shard, the logs rows of its samples and the window of the logs that holds
    their scenes (what the worker reads)."""

    shard: int
    start: int
    rows: tuple[int, ...]
    window: LogsWindow | None  # None: the whole logs (`_unit_window`)
    cache_url: str
    logs_dir: str
    spec: dict[str, Any]
    codebook: str  # the codebook JSON text: workers need no shared file

    def local_rows(self) -> np.ndarray:
        """`rows` in the logs opened with `window`."""
        rows = np.asarray(self.rows, dtype=np.int64)
        return rows if self.window is None else self.window.local(rows)


_PIPELINE: dict[tuple[Any, ...], SamplePipeline] = {}
"""The worker's pipeline of the unit at hand (one slot: a worker holds the logs window of one unit,
so that its memory does not grow with the logs)."""

_MAP_INDICES: dict[str, dict[str, MapIndex]] = {}
"""logs folder -> location -> `riskprep.maps.MapIndex`, kept across units (map geometry does not
depend on the window)."""


def _pipeline(unit: Unit) -> SamplePipeline:
    """The per-process sample pipeline of ``unit`` (map indices and JIT code are reused across
    units)."""
    spec = spec_from_dict(unit.spec)
    codebook = loads_codebook(unit.codebook)
    key = (unit.logs_dir, unit.window, spec.hash12, codebook.hash)
    if key not in _PIPELINE:
        _PIPELINE.clear()
        logs = open_logs(unit.logs_dir, unit.window)
        maps = _MAP_INDICES.setdefault(unit.logs_dir, {})
        _PIPELINE[key] = SamplePipeline(logs, spec, codebook, maps)
    return _PIPELINE[key]


def compute_unit(unit: Unit) -> tuple[dict[str, np.ndarray], dict[str, list[Any]]]:
    """Every stored array of one shard's samples (name -> (n, *shape)) and their index fields."""
    pipeline = _pipeline(unit)
    arrays = sample_arrays(pipeline.spec)
    buffers = {
        name: np.zeros((len(unit.rows), *a.shape), dtype=a.dtype) for name, a in arrays.items()
    }
    meta: dict[str, list[Any]] = {}
    for i, row in enumerate(unit.local_rows()):
        values, info = pipeline.stored(int(row))
        for name, value in values.items():
            buffers[name][i] = value
        for k, v in info.items():
            meta.setdefault(k, []).append(v)
    return buffers, meta


def run_unit(unit: Unit) -> dict[str, Any]:
    """Compute, write, verify and record one shard; returns its unit record."""
    buffers, meta = compute_unit(unit)
    spec = spec_from_dict(unit.spec)
    fs, root = filesystem(unit.cache_url)
    written = write_shard(unit.cache_url, spec, unit.shard, buffers)
    if spec.cameras.store_images:
        images = stored_images(
            _pipeline(unit).logs,
            unit.local_rows(),
            unit.start,
            tuple(spec.cameras.stored_size),
            spec.cameras.jpeg_quality,
        )
        written.update(write_images(unit.cache_url, unit.shard, images))
    for rel, digest in written.items():  # verify: the files hold exactly the bytes encoded
        if sha256_of(fs, join(root, rel)) != digest:
            raise CacheError(
                f"{unit.cache_url}: shard {unit.shard} file {rel} does not read back as written"
            )
    record = {
        "shard": unit.shard,
        "rows": [unit.start, unit.start + len(unit.rows)],
        "files": written,
        "meta": meta,
        "sources": sources_digest(),
        **VERSIONS,
    }
    with writing(f"{unit.cache_url}: shard {unit.shard} unit record"):
        write_json_atomic(fs, join(root, UNITS, f"{unit.shard}.json"), record)
    return record


VERSIONS = {"content_version": CONTENT_VERSION, "extractor_version": EXTRACTOR_VERSION}
"""The versions a unit record and a manifest carry (`riskprep.versions`)."""


SOURCES = join(UNITS, "sources.json")
"""The source digests known to build the recorded units' bytes (`check_sources`)."""


def check_sources(
    fs, root: str, units: list[Unit], done: dict[int, dict[str, Any]], spec: CacheSpec
) -> str | None:
    """After an edit of riskprep's sources, rebuild the first finished unit and the one with the
    most actors in memory and compare their bytes with the recorded ones, so that a content change
    without a bump of `CONTENT_VERSION` never resumes into the old bytes. Returns what was checked,
    None if nothing.

    Raises:
        CacheError: naming the shard and the arrays whose bytes the edited code changes.
    """
    current, path = sources_digest(), join(root, SOURCES)
    known = set(json.loads(fs.cat_file(path))) if fs.exists(path) else set()
    known |= {r.get("sources") for r in done.values()}
    if not done or current in known:
        return None
    # the most actors: the most fields
    busiest = max(sorted(done), key=lambda k: sum(done[k]["meta"]["n_actors"]))
    checked = sorted({min(done), busiest})
    for k in checked:
        files = shard_files(spec, k, compute_unit(units[k])[0])
        changed = [
            rel.split("/")[1]
            for rel, data in files.items()
            if hashlib.sha256(data).hexdigest() != done[k]["files"].get(rel)
        ]
        if changed:
            raise CacheError(
                f"{root}: riskprep's sources changed since this cache was built "
                f"(sources {current}, built by {', '.join(sorted(str(s) for s in known))}) "
                "and now build other bytes for "
                f"shard {k} ({', '.join(changed)}): bump CONTENT_VERSION in riskprep/versions.py "
                f"(the build then goes to a new folder), or remove {root} and rebuild. If only "
                "float arrays differ and the code did not change what they mean, this numpy may "
                "run other kernels than the one that built the cache (AVX-512): build with "
                "NPY_DISABLE_CPU_FEATURES set as the Makefile sets it"
            )
    with writing(f"{root}: {SOURCES}"):
        write_json_atomic(fs, path, sorted(s for s in known | {current} if s))
    return (
        f"sources changed since this cache was built: shards {', '.join(map(str, checked))} "
        "rebuilt in memory "
        "give the recorded bytes; resuming"
    )


def _finished(fs, root: str, unit: Unit) -> dict[str, Any] | None:
    """The unit's record if it exists, covers the same rows and every file still matches."""
    path = join(root, UNITS, f"{unit.shard}.json")
    if not fs.exists(path):
        return None
    try:
        record = json.loads(fs.cat_file(path))
    except (UnicodeDecodeError, json.JSONDecodeError):
        return None  # unreadable: the unit is simply redone
    built = {k: record.get(k) for k in VERSIONS}
    if built != VERSIONS:
        raise CacheError(
            f"{path}: shard {unit.shard} was built by content version {built['content_version']}, "
            f"extractor version {built['extractor_version']}; "
            f"this riskprep is {VERSIONS['content_version']}, "
            f"{VERSIONS['extractor_version']}; rebuild: remove {root} and rerun riskprep build"
        )
    if record.get("rows") != [unit.start, unit.start + len(unit.rows)]:
        return None
    return None if first_bad_file(fs, root, record["files"]) else record


# ------------------------------------------------------------------------------------ the build


def _logs_dir(req: BuildRequest) -> Path:
    if req.logs is not None:
        return Path(req.logs)
    if "://" in req.out and not req.out.startswith("file://"):
        raise CacheError(
            f"output root {req.out} is remote: give a local --logs folder for the canonical logs"
        )
    if req.dataroot is None:
        raise CacheError("give a dataroot or an existing canonical logs folder")
    return (
        Path(req.out.removeprefix("file://")) / "logs" / f"{Path(req.dataroot).name}-{req.version}"
    )


def _ensure_logs(req: BuildRequest) -> Path:
    """The canonical logs folder, extracted first if it holds no finished logs."""
    logs_dir = _logs_dir(req)
    if not (logs_dir / "logs.json").exists():
        if req.dataroot is None:
            raise CacheError(f"{logs_dir}: no canonical logs, and no dataroot to extract them from")
        source = ADAPTERS[req.source].make(Path(req.dataroot), req.version)
        summary = source.extract(logs_dir, progress=req.progress)
        print(f"extracted canonical logs into {logs_dir}\n{summary.format()}")
    elif req.dataroot is not None:
        meta = json.loads((logs_dir / "logs.json").read_text())
        want = str(Path(req.dataroot).resolve())
        if meta.get("dataroot") != want or meta.get("version") != req.version:
            raise CacheError(
                f"{logs_dir}: logs come from {meta.get('dataroot')} {meta.get('version')}, "
                f"not {want} {req.version}; pass another --logs folder"
            )
        if meta.get("extractor_sources") != sources_digest("sources"):
            print(
                f"riskprep build: warning: {logs_dir} was extracted by other extractor sources "
                f"({meta.get('extractor_sources')}, now {sources_digest('sources')}); "
                "if the edit changes what the extractor writes, "
                "bump EXTRACTOR_VERSION in riskprep/versions.py, or extract again: riskprep "
                f"extract --dataroot {req.dataroot} {ADAPTERS[req.source].options(req.version)} "
                f"--out {logs_dir}",
                file=sys.stderr,
            )
    return logs_dir


def _codebook(req: BuildRequest, fs, root: str, logs, spec: CacheSpec) -> Codebook:
    """The cache's codebook: the one it was started with, else ``req.codebook``, else fitted on
    train (a `CodebookError` saying what to pass when the logs hold no train split)."""
    path = join(root, CODEBOOK)
    given = load_codebook(req.codebook) if req.codebook else None
    if fs.exists(path):
        existing = loads_codebook(fs.cat_file(path).decode(), path)
        if given is not None and existing.hash != given.hash:
            raise CacheError(
                f"{path}: the cache was started with codebook {existing.hash[:12]}, "
                f"not {given.hash[:12]}"
            )
        return existing
    splits = set(logs.samples.column("split").to_pylist())
    if given is None and "train" not in splits:
        raise CodebookError(
            f"{logs.root}: no train split to fit the codebook on (its splits: "
            f"{', '.join(sorted(splits))}); a codebook is fitted on train data only: pass "
            "--codebook FILE, one of the same spec fitted on another source's train split "
            "(riskprep codebook --logs LOGS --spec SPEC --out FILE, or a cache's codebook.json)"
        )
    codebook = given or fit_codebook(logs, spec)
    write_text_atomic(fs, path, dumps_codebook(codebook))  # a killed build leaves no torn codebook
    return codebook


def _selected_rows(logs, splits: tuple[str, ...]) -> dict[str, np.ndarray]:
    split = np.asarray(logs.samples.column("split").to_pylist())
    return {s: np.flatnonzero(split == s) for s in splits}


def _git_rev() -> str:
    try:
        out = subprocess.run(
            ["git", "rev-parse", "HEAD"],
            capture_output=True,
            text=True,
            check=True,
            cwd=Path(riskprep.__file__).resolve().parent,
        )
        return out.stdout.strip()
    except (OSError, subprocess.CalledProcessError):
        return "unknown"


def _run(units: list[Unit], req: BuildRequest, progress: tqdm) -> list[dict[str, Any]]:
    from joblib import Parallel, delayed, parallel_config

    if not units:
        return []
    if req.backend == "dask":
        from dask.distributed import Client, LocalCluster

        cluster = (
            None
            if req.scheduler
            else LocalCluster(
                n_workers=req.workers, threads_per_worker=1, processes=True, dashboard_address=None
            )
        )
        client = Client(req.scheduler or cluster)
        try:
            with parallel_config(backend="dask"):
                records = Parallel(n_jobs=req.workers)(delayed(run_unit)(u) for u in units)
            progress.update(sum(len(u.rows) for u in units))
            return records
        finally:
            client.close()
            if cluster is not None:
                cluster.close()
    records = []
    with parallel_config(backend="loky", initializer=_ignore_sigint):
        parallel = Parallel(n_jobs=req.workers, return_as="generator_unordered")
        for record in parallel(delayed(run_unit)(u) for u in units):
            records.append(record)
            progress.update(record["rows"][1] - record["rows"][0])
    return records


def _ignore_sigint() -> None:
    """Loky worker initializer: Ctrl-C (SIGINT to the whole process group) is the main process's to
    handle (it stops the workers), so that no worker prints a KeyboardInterrupt traceback."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)


def build_cache(req: BuildRequest) -> BuildSummary:
    """Build (or resume) the cache of ``req``; returns the summary. See the module docstring."""
    t0 = time.perf_counter()
    spec = load_spec(req.spec_path)
    logs_dir = _ensure_logs(req)
    logs = open_logs(logs_dir)
    fs, out_root = filesystem(req.out)
    root = join(out_root, spec.cache_dirname)
    cache_url = join(req.out.rstrip("/"), spec.cache_dirname)
    with writing(f"output root {req.out}"):
        fs.makedirs(join(root, UNITS), exist_ok=True)
        lock = BuildLock(fs, join(root, LOCK))
        lock.acquire()
    try:
        by_split = _selected_rows(logs, req.splits)
        rows = np.concatenate([by_split[s] for s in req.splits]).astype(np.int64)
        if len(rows) == 0:
            raise CacheError(f"{logs_dir}: no samples in splits {', '.join(req.splits)}")
        with writing(f"{cache_url}: codebook and array metadata"):
            codebook = _codebook(req, fs, root, logs, spec)
            create_arrays(cache_url, spec, len(rows))
        s = spec.store.shard_size
        windowed = logs.windowed
        if not windowed:
            print(
                f"riskprep build: note: {logs_dir} stores each table in one parquet row group "
                "(extracted by an older riskprep), so every worker opens the whole logs and its "
                "memory grows with them; extract again to open one window per work unit",
                file=sys.stderr,
            )
        units = [
            Unit(
                k,
                k * s,
                tuple(int(r) for r in rows[k * s : (k + 1) * s]),
                logs.window(rows[k * s : (k + 1) * s]) if windowed else None,
                cache_url,
                str(logs_dir.resolve()),  # a worker on another machine opens the same path
                spec.to_dict(),
                dumps_codebook(codebook),
            )
            for k in range((len(rows) + s - 1) // s)
        ]
        done = {u.shard: rec for u in units if (rec := _finished(fs, root, u)) is not None}
        checked = check_sources(fs, root, units, done, spec)
        if checked and req.progress:
            print(checked)
        with writing(f"{cache_url}: manifest"):
            if fs.exists(join(root, MANIFEST)):
                # the cache is being (re)built: not readable until the end
                fs.rm(join(root, MANIFEST))
        todo = [u for u in units if u.shard not in done]
        t_units = time.perf_counter()
        with tqdm(
            total=len(rows),
            initial=sum(len(u.rows) for u in units if u.shard in done),
            unit="sample",
            desc=f"build {spec.cache_dirname}",
            disable=not req.progress,
        ) as bar:
            for record in _run(todo, req, bar):
                done[record["shard"]] = record
        t_units = time.perf_counter() - t_units
        records = [done[k] for k in sorted(done)]
        with writing(f"{cache_url}: index and manifest"):
            _write_index(fs, root, records)
            cameras = camera_table(logs, rows)
            _write_parquet(fs, join(root, CAMERA_TABLE), cameras)
            total_bytes = sum(fs.size(join(root, rel)) for r in records for rel in r["files"])
            _write_manifest(
                fs, root, req, spec, logs, codebook, records, rows, by_split, total_bytes, cameras
            )
    finally:
        lock.release()
    return BuildSummary(
        cache=cache_url,
        samples=len(rows),
        shards=len(units),
        built=len(todo),
        skipped=len(units) - len(todo),
        seconds=time.perf_counter() - t0,
        bytes=total_bytes,
        per_split={k: int(len(v)) for k, v in by_split.items()},
        unit_seconds=t_units,
    )


def _write_index(fs, root: str, records: list[dict[str, Any]]) -> None:
    cols: dict[str, list[Any]] = {name: [] for name in INDEX_SCHEMA.names}
    for r in records:
        n = r["rows"][1] - r["rows"][0]
        cols["row"] += list(range(*r["rows"]))
        cols["shard"] += [r["shard"]] * n
        for k, v in r["meta"].items():
            cols[k] += v
    _write_parquet(fs, join(root, INDEX), pa.Table.from_pydict(cols, schema=INDEX_SCHEMA))


def _write_parquet(fs, path: str, table: pa.Table) -> None:
    sink = pa.BufferOutputStream()
    pq.write_table(table, sink)
    write_bytes_atomic(fs, path, sink.getvalue().to_pybytes())


def _write_manifest(
    fs, root, req, spec, logs, codebook, records, rows, by_split, total_bytes, cameras
) -> None:
    import zarr

    arrays = sample_arrays(spec)
    full = sum(sum(r["meta"]["has_full_future"]) for r in records)
    metadata = [join(ARRAYS, "zarr.json")] + [join(ARRAYS, name, "zarr.json") for name in arrays]
    manifest = {
        "schema_version": SCHEMA_VERSION,
        **VERSIONS,
        "sources_digest": sources_digest(),
        "riskprep_version": riskprep.__version__,
        "zarr_version": zarr.__version__,
        "numpy_version": np.__version__,
        "git_rev": _git_rev(),
        "name": spec.name,
        "hash12": spec.hash12,
        "spec_hash": spec_hash(spec),
        "spec": spec.to_dict(),
        "source": {
            "name": logs.meta.get("source", "nuscenes"),
            "dataroot": logs.meta.get("dataroot"),
            "version": logs.meta.get("version"),
            "devkit_version": logs.meta.get("devkit_version"),
            "logs_counts": logs.meta.get("counts"),
        },
        "codebook": {"hash": codebook.hash, "file": CODEBOOK, "n_train": codebook.n_train},
        "channels": {
            "risk": list(spec.channels.risk),
            "map": list(spec.channels.map),
            "risk_future": list(spec.channels.risk_future),
        },
        "arrays": {
            k: {"shape": list(a.shape), "dtype": a.dtype, "scale": a.scale, "doc": a.doc}
            for k, a in arrays.items()
        },
        "privileged_inputs": [dict(p) for p in PRIVILEGED_INPUTS],
        "splits": list(req.splits),
        "counts": {
            "samples": int(len(rows)),
            "shards": len(records),
            "full_future": int(full),
            "per_split": {k: int(len(v)) for k, v in by_split.items()},
            "bytes": int(total_bytes),
            "boxes_dropped": int(sum(sum(r["meta"]["n_boxes_dropped"]) for r in records)),
        },
        "cameras": {
            "channels": list(CAMERAS),
            "images": cameras.num_rows,
            "samples_with_all": int(
                (
                    np.bincount(cameras.column("row").to_numpy(), minlength=len(rows))
                    == len(CAMERAS)
                ).sum()
            ),
            "stored_images": spec.cameras.store_images,
        },
        "skip_counts": logs.meta.get("skip_counts", {}),
        "skips": logs.meta.get("skips", []),
        "shards": {str(r["shard"]): {"rows": r["rows"], "files": r["files"]} for r in records},
        "files": {
            rel: sha256_of(fs, join(root, rel))
            for rel in (INDEX, CAMERA_TABLE, CODEBOOK, *metadata)
        },
    }
    write_json_atomic(
        fs, join(root, MANIFEST), {**manifest, MANIFEST_DIGEST: manifest_digest(manifest)}
    )
