"""Benchmark: end-to-end cache build on 2 cores, and stored bytes per sample, at the default spec.

Synthetic town at nuScenes density -> canonical logs (timed apart) -> `riskprep build` with 2 loky
workers. Prints JSON lines: ``extract`` and ``build`` (samples/s end to end, logs -> zarr, including
worker start-up, JIT cache loading, map indexing, codebook fitting, index and manifest), and
``cache_size`` (bytes per sample, per array). Targets: >= 100 samples/s, <= 150 KB per sample.
Add ``--keep DIR`` to keep the cache for `bench_loader.py`.
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

from bench_common import DEFAULT_SPEC, emit, extract_logs, parse_blocks, work_folder, write_town


def main() -> None:
    p = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    p.add_argument("--scenes", type=int, default=16)
    p.add_argument("--density", type=float, default=1.0)
    p.add_argument("--blocks", default="3x3")
    p.add_argument("--workers", type=int, default=2)
    p.add_argument("--spec", type=Path, default=DEFAULT_SPEC)
    p.add_argument("--keep", type=Path, help="write into this folder and keep it")
    args = p.parse_args()
    from riskprep.build import BuildRequest, build_cache
    from riskprep.inspection import inspect_cache

    with work_folder(args.keep) as work:
        town = write_town(work, args.scenes, args.density, parse_blocks(args.blocks))
        ext, extract_s = extract_logs(town)
        n = ext.counts["samples"]
        emit(
            {
                "bench": "extract",
                "samples": n,
                "seconds": round(extract_s, 2),
                "samples_per_s": round(n / extract_s, 1),
            }
        )
        t0 = time.perf_counter()
        summary = build_cache(
            BuildRequest(
                spec_path=args.spec,
                dataroot=town.dataroot,
                version=town.version,
                out=str(work / "caches"),
                logs=town.logs,
                workers=args.workers,
                progress=False,
            )
        )
        build_s = time.perf_counter() - t0
        built = summary.samples * summary.built / summary.shards
        emit(
            {
                "bench": "build",
                "samples": summary.samples,
                "workers": args.workers,
                "seconds": round(build_s, 2),
                "samples_per_s": round(summary.samples / build_s, 1),
                "work_units_seconds": round(summary.unit_seconds, 2),
                "work_units_samples_per_s": round(built / summary.unit_seconds, 1),
                "target_samples_per_s": 100,
                "cache": summary.cache if args.keep else None,
            }
        )
        report = inspect_cache(summary.cache)
        emit(
            {
                "bench": "cache_size",
                "bytes_per_sample": report["bytes_per_sample"],
                "target_bytes_per_sample": 150_000,
                "per_array": {k: v["bytes_per_sample"] for k, v in report["arrays"].items()},
            }
        )


if __name__ == "__main__":
    main()
