"""Benchmark: canonical-log extraction, on each data source of ``--source`` (default both).

Sources: the synthetic town at nuScenes density, and the real nuScenes dataroot of ``--dataroot``
(default the reference v1.0-mini dataroot beside the checkout, `bench_common.REAL_DATAROOT`: 8
scenes, 323 samples, four maps, metadata only). Prints JSON lines, each naming its source
(``"source": "synthetic"`` / ``"real"``): the synthetic dataroot's generation (``synth``, synthetic
only), then per source the nuscenes-devkit table load alone (``devkit_table_load``) and the whole
``riskprep extract`` (devkit load + conversion + map tables + parquet; ``extract``), each timed in
its own fresh process with its peak RSS, so that the ratio extract / devkit-load is measured in one
run on the same dataroot.
"""

from __future__ import annotations

import argparse
import json
import shutil
import subprocess
import sys
from pathlib import Path

from bench_common import (
    add_source_options,
    add_town_options,
    chosen_sources,
    data_sources,
    emit,
    work_folder,
)

DEVKIT_LOAD = """
import json, resource, sys, time
t0 = time.perf_counter()
from nuscenes.nuscenes import NuScenes
t1 = time.perf_counter()
nusc = NuScenes(version=sys.argv[2], dataroot=sys.argv[1], verbose=False)
t2 = time.perf_counter()
print(json.dumps({"import_s": t1 - t0, "load_s": t2 - t1, "samples": len(nusc.sample),
                  "annotations": len(nusc.sample_annotation),
                  "peak_rss_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024}))
"""

EXTRACT = """
import json, sys, time
from riskprep.sources.nuscenes import NuScenesSource
t0 = time.perf_counter()
s = NuScenesSource(sys.argv[1], sys.argv[2]).extract(
    __import__("pathlib").Path(sys.argv[3]), progress=False
)
print(json.dumps({"wall_s": time.perf_counter() - t0, "counts": s.counts,
                  "peak_rss_mb": s.peak_rss_mb}))
"""


def _child(code: str, *args: str) -> dict:
    out = subprocess.run(
        [sys.executable, "-c", code, *args], check=True, capture_output=True, text=True
    )
    return json.loads(out.stdout.strip().splitlines()[-1])


def main() -> None:
    p = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    add_town_options(p, 40, "6x4")
    p.add_argument("--workdir", type=Path, default=None, help="default: a temporary folder")
    add_source_options(p)
    args = p.parse_args()
    names = chosen_sources(p, args)

    with work_folder(args.workdir) as work:
        for name, data in data_sources(args, names, work, logs=False):
            if name == "synthetic":
                emit(
                    {
                        "bench": "synth",
                        **data.fields,
                        "scenes": args.scenes,
                        "density": args.density,
                        "blocks": args.blocks,
                        "seconds": round(data.seconds, 3),
                        "summary": data.summary,
                    }
                )
            root, version = data.dataroot, data.version
            load = _child(DEVKIT_LOAD, str(root), version)
            emit(
                {
                    "bench": "devkit_table_load",
                    **data.fields,
                    **{k: round(v, 3) if isinstance(v, float) else v for k, v in load.items()},
                }
            )
            shutil.rmtree(data.logs, ignore_errors=True)  # a fresh extraction
            ext = _child(EXTRACT, str(root), version, str(data.logs))
            samples = ext["counts"]["samples"]
            emit(
                {
                    "bench": "extract",
                    **data.fields,
                    "seconds": round(ext["wall_s"], 3),
                    "samples": samples,
                    "boxes": ext["counts"]["boxes"],
                    "samples_per_s": round(samples / ext["wall_s"], 1),
                    "peak_rss_mb": round(ext["peak_rss_mb"], 1),
                    "ratio_to_devkit_load": round(ext["wall_s"] / load["load_s"], 2),
                }
            )


if __name__ == "__main__":
    main()
