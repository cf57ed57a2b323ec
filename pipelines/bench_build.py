"""Benchmark: end-to-end cache build on 2 cores, and stored bytes per sample, at the default spec.

On each data source of ``--source`` (default both, here all three): the synthetic town at
nuScenes density, the real nuScenes dataroot of ``--dataroot`` (default the reference v1.0-mini
dataroot beside the checkout, `bench_common.REAL_DATAROOT`: 323 samples, all in its one split,
train; the build takes the train and val splits, so all of them), and the Argoverse 2 root of
``--av2-root`` (default the reference root beside the checkout, `bench_common.AV2_ROOT`: one val
log, 32 samples; the build takes every split its logs hold). Each source: dataroot -> canonical
logs (timed apart) -> `riskprep build` with 2 loky workers into a cache of its own. Prints JSON
lines per source, each naming it (``"source": "synthetic"`` / ``"real"`` / ``"av2"``):
``extract`` and ``build`` (samples/s end to end, logs -> zarr, including worker start-up, JIT
cache loading, map indexing, codebook fitting, index and manifest; ``ms_per_sample``: the work
units' time per sample on one worker, workers x work-unit seconds / samples built), and
``cache_size`` (bytes per sample, per array). Targets: >= 100 samples/s, <= 150 KB per sample.
A source whose logs hold no train split (the AV2 val log) has no codebook of its own: it is built
with ``--codebook``, by default the one of this run's synthetic cache (fitted on the town's train
split). Add ``--keep DIR`` to keep the caches (``DIR/caches/<source>/``, named in the ``build``
lines) for `bench_loader.py`.
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

from bench_common import (
    DEFAULT_SPEC,
    add_source_options,
    add_town_options,
    chosen_sources,
    data_sources,
    emit,
    extract_logs,
    work_folder,
)


def main() -> None:
    p = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    add_town_options(p, 16, "3x3")
    p.add_argument("--workers", type=int, default=2)
    p.add_argument("--spec", type=Path, default=DEFAULT_SPEC)
    p.add_argument("--keep", type=Path, help="write into this folder and keep it")
    p.add_argument(
        "--codebook",
        type=Path,
        help="codebook JSON (of --spec) for a source without a train split, e.g. the AV2 val log "
        "(default: the one of this run's synthetic cache)",
    )
    add_source_options(p, av2=True)
    args = p.parse_args()
    names = chosen_sources(p, args)
    if "av2" in names and args.codebook is None and "synthetic" not in names:
        p.error("--source av2 needs --codebook (the AV2 logs may hold no train split to fit one)")
    from riskprep.build import BuildRequest, build_cache
    from riskprep.inspection import inspect_cache
    from riskprep.sources import open_logs
    from riskprep.store.layout import CODEBOOK

    codebooks = {}  # source -> the codebook its cache was built with
    with work_folder(args.keep) as work:
        for name, data in data_sources(args, names, work, logs=False):
            ext, extract_s = extract_logs(data)
            n = ext.counts["samples"]
            emit(
                {
                    "bench": "extract",
                    **data.fields,
                    "samples": n,
                    "seconds": round(extract_s, 2),
                    "samples_per_s": round(n / extract_s, 1),
                }
            )
            splits = _splits(open_logs(data.logs))
            t0 = time.perf_counter()
            summary = build_cache(
                BuildRequest(
                    spec_path=args.spec,
                    dataroot=data.dataroot,
                    version=data.version,
                    out=str(work / "caches" / name),
                    logs=data.logs,
                    workers=args.workers,
                    splits=splits,
                    codebook=None if "train" in splits else args.codebook or codebooks["synthetic"],
                    progress=False,
                    source=data.adapter,
                )
            )
            build_s = time.perf_counter() - t0
            codebooks[name] = Path(summary.cache) / CODEBOOK
            built = summary.samples * summary.built / summary.shards
            emit(
                {
                    "bench": "build",
                    **data.fields,
                    "samples": summary.samples,
                    "per_split": summary.per_split,
                    "workers": args.workers,
                    "seconds": round(build_s, 2),
                    "samples_per_s": round(summary.samples / build_s, 1),
                    "work_units_seconds": round(summary.unit_seconds, 2),
                    "work_units_samples_per_s": round(built / summary.unit_seconds, 1),
                    "ms_per_sample": round(1000 * args.workers * summary.unit_seconds / built, 1),
                    "target_samples_per_s": 100,
                    "cache": summary.cache if args.keep else None,
                }
            )
            report = inspect_cache(summary.cache)
            emit(
                {
                    "bench": "cache_size",
                    **data.fields,
                    "bytes_per_sample": report["bytes_per_sample"],
                    "target_bytes_per_sample": 150_000,
                    "per_array": {k: v["bytes_per_sample"] for k, v in report["arrays"].items()},
                }
            )


def _splits(logs) -> tuple[str, ...]:
    """The splits a source's cache takes: train and val, as `riskprep build` does by default,
    or, for logs without a train split, every split they hold."""
    held = set(logs.samples.column("split").to_pylist())
    if "train" in held:
        return ("train", "val")
    return tuple(s for s in ("val", "test", "unassigned") if s in held)


if __name__ == "__main__":
    main()
