"""Benchmark: torch loading from a risk cache on local disk, 2 workers, batch 16.

Prints JSON lines for the map-style `RiskCacheDataset` and the `StreamingRiskDataset`: samples/s
over one pass (all stored arrays) and the time to the first batch (DataLoader start included).
Targets: >= 1,000 samples/s, first batch < 2 s. Builds a cache with `bench_build.py` settings
unless ``--cache`` is given.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def _time_loader(dataset, workers: int, batch: int) -> dict:
    import torch

    from riskworld_model.data import collate

    t0 = time.perf_counter()
    loader = torch.utils.data.DataLoader(dataset, batch_size=batch, num_workers=workers, collate_fn=collate,
                                         persistent_workers=False)
    first, n = None, 0
    for b in loader:
        if first is None:
            first = time.perf_counter() - t0
        n += len(b)
    total = time.perf_counter() - t0
    return {"samples": n, "first_batch_s": round(first, 3), "samples_per_s": round(n / total, 1),
            "samples_per_s_after_first": round((n - len(b)) / max(total - first, 1e-9), 1)}


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--cache", help="an existing cache (default: build one)")
    p.add_argument("--workers", type=int, default=2)
    p.add_argument("--batch", type=int, default=16)
    args = p.parse_args()
    from riskworld_model.data import RiskCacheDataset, StreamingRiskDataset

    with tempfile.TemporaryDirectory() as tmp:
        cache = args.cache
        if cache is None:
            out = subprocess.run([sys.executable, str(ROOT / "pipelines" / "bench_build.py"), "--keep", tmp],
                                 check=True, capture_output=True, text=True)
            cache = next(json.loads(l) for l in out.stdout.splitlines() if '"build"' in l)["cache"]
        for name, ds in (("map_style", RiskCacheDataset(cache)), ("streaming", StreamingRiskDataset(cache))):
            print(json.dumps({"bench": f"loader_{name}", "workers": args.workers, "batch": args.batch,
                              **_time_loader(ds, args.workers, args.batch), "target_samples_per_s": 1000,
                              "target_first_batch_s": 2.0}))


if __name__ == "__main__":
    main()
