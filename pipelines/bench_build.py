"""Benchmark: end-to-end cache build on 2 cores, and stored bytes per sample, at the default spec.

Synthetic town at nuScenes density -> canonical logs (timed apart) -> `riskprep build` with 2 loky
workers. Prints JSON lines: ``extract`` and ``build`` (samples/s end to end, logs -> zarr, including
worker start-up, JIT cache loading, map indexing, codebook fitting, index and manifest), and
``cache_size`` (bytes per sample, per array). Targets: >= 100 samples/s, <= 150 KB per sample.
Add ``--keep DIR`` to keep the cache for `bench_loader.py`.
"""

from __future__ import annotations

import argparse
import json
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def main() -> None:
    p = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    p.add_argument("--scenes", type=int, default=16)
    p.add_argument("--density", type=float, default=1.0)
    p.add_argument("--blocks", default="3x3")
    p.add_argument("--workers", type=int, default=2)
    p.add_argument("--spec", type=Path, default=ROOT / "cache_specs" / "nuscenes_drf.toml")
    p.add_argument("--keep", type=Path, help="write into this folder and keep it")
    args = p.parse_args()
    from riskprep.build import BuildRequest, build_cache
    from riskprep.inspection import inspect_cache
    from riskprep.sources.nuscenes import NuScenesSource
    from riskprep.synthetic import SynthConfig, write_dataroot

    with tempfile.TemporaryDirectory() as tmp:
        work = args.keep or Path(tmp)
        root, logs = work / "synth", work / "logs"
        blocks = tuple(int(v) for v in args.blocks.split("x"))
        write_dataroot(root, SynthConfig(scenes=args.scenes, density=args.density, blocks=blocks))
        t0 = time.perf_counter()
        ext = NuScenesSource(root, "v1.0-trainval").extract(logs, progress=False)
        extract_s = time.perf_counter() - t0
        n = ext.counts["samples"]
        print(
            json.dumps(
                {
                    "bench": "extract",
                    "samples": n,
                    "seconds": round(extract_s, 2),
                    "samples_per_s": round(n / extract_s, 1),
                }
            )
        )
        t0 = time.perf_counter()
        summary = build_cache(
            BuildRequest(
                spec_path=args.spec,
                dataroot=root,
                version="v1.0-trainval",
                out=str(work / "caches"),
                logs=logs,
                workers=args.workers,
                progress=False,
            )
        )
        build_s = time.perf_counter() - t0
        built = summary.samples * summary.built / summary.shards
        print(
            json.dumps(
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
        )
        report = inspect_cache(summary.cache)
        print(
            json.dumps(
                {
                    "bench": "cache_size",
                    "bytes_per_sample": report["bytes_per_sample"],
                    "target_bytes_per_sample": 150_000,
                    "per_array": {k: v["bytes_per_sample"] for k, v in report["arrays"].items()},
                }
            )
        )


if __name__ == "__main__":
    main()
