"""Benchmark: torch loading from a risk cache on local disk, 2 workers, batch 16.

Prints JSON lines for the map-style `RiskCacheDataset` and the `StreamingRiskDataset`, reading the
network inputs (what inference reads, ~0.6 MB raw per sample), the datasets' defaults
(``fields=None``: `riskworld_model.data.DEFAULT_FIELDS`, what the network, every training stage and
the evaluator read) and all 21 stored arrays (``fields="all"``, ~1.7 MB raw per sample): samples/s
over one pass and the time to the first batch (DataLoader start included), the median of
``--repeats`` passes.
Targets: >= 1,000 samples/s (network inputs and defaults; all arrays >= 600), first batch < 2 s.
A last line times the integrity check of every
read: reading every sample against checking the crc32c of the same chunks alone, in the same run;
``ratio`` = read time / (read time - crc time), what the check costs (target: at most 5%).

One cache per data source of ``--source`` (default both), each built by `bench_build.py` with its
settings: the synthetic town, and the real nuScenes dataroot of ``--dataroot`` (default the
reference v1.0-mini dataroot, 323 samples). Every line names its source (``"source": "synthetic"`` /
``"real"``). ``--cache`` times an existing cache instead; then ``--source`` must name the one it
was built from (``synthetic`` or ``real``, with its ``--dataroot`` / ``--version``).
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from bench_common import (
    ROOT,
    add_source_options,
    chosen_sources,
    emit,
    real_data,
    time_loader,
)

INPUTS = ("risk_hist", "map_layers", "actors", "actors_mask", "ego_hist", "command", "candidates")
"""What the network reads at inference (training stages add their targets)."""


def _source_fields(name: str, args: argparse.Namespace) -> dict:
    """The ``source`` fields of a JSON line (`bench_common`'s ``data.fields``)."""
    if name == "synthetic":
        return {"source": "synthetic"}
    return real_data(Path(), args.dataroot, args.version).fields


def _build(args: argparse.Namespace, names: tuple[str, ...], tmp: str) -> dict[str, str]:
    """The cache of each source, built by `bench_build.py` into ``tmp``: source -> cache."""
    out = subprocess.run(
        [
            sys.executable,
            str(ROOT / "pipelines" / "bench_build.py"),
            "--keep",
            tmp,
            "--source",
            names[0] if len(names) == 1 else "both",
            "--dataroot",
            str(args.dataroot),
            "--version",
            args.version,
        ],
        capture_output=True,
        text=True,
    )
    if out.returncode != 0:
        sys.exit(f"bench_loader: bench_build.py failed ({out.returncode}):\n{out.stderr}")
    lines = [json.loads(line) for line in out.stdout.splitlines() if line.startswith("{")]
    return {line["source"]: line["cache"] for line in lines if line["bench"] == "build"}


def _checksum_cost(cache_url: str, repeats: int = 5) -> dict:
    """Reading every sample (all arrays, batches of 16, one process) against checking the crc32c of
    the same compressed chunks alone; the best of ``repeats`` passes each."""
    import google_crc32c

    from riskprep.store.layout import EMPTY
    from riskprep.store.reader import RiskCache
    from riskworld_model.data import RiskCacheDataset

    cache = RiskCache(cache_url)
    chunks = []
    for name in cache.arrays:
        for shard in range(-(-len(cache) // cache.spec.store.shard_size)):
            data = Path(cache.reader.path(name, shard)).read_bytes()
            chunks += [
                memoryview(data)[int(o) : int(o + n) - 4]
                for o, n in cache.reader.shard_index(name, shard)
                if o != EMPTY
            ]
    read, crc = [], []
    for _ in range(repeats):
        ds = RiskCacheDataset(cache_url, fields="all")
        t0 = time.perf_counter()
        for i in range(0, len(ds), 16):
            ds.__getitems__(list(range(i, min(i + 16, len(ds)))))
        read.append(time.perf_counter() - t0)
        t0 = time.perf_counter()
        for c in chunks:  # the call the reader makes per chunk
            google_crc32c.value(c)
        crc.append(time.perf_counter() - t0)
    return {
        "bench": "read_checksum",
        "samples": len(cache),
        "chunks": len(chunks),
        "read_s": round(min(read), 4),
        "crc_s": round(min(crc), 4),
        "ratio": round(min(read) / (min(read) - min(crc)), 4),
        "target_ratio": 1.05,
    }


def main() -> None:
    p = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    p.add_argument(
        "--cache",
        help="an existing cache, built from the one source --source names "
        "(default: build one per source)",
    )
    p.add_argument("--workers", type=int, default=2)
    p.add_argument("--batch", type=int, default=16)
    p.add_argument(
        "--repeats", type=int, default=3, help="passes per setting; the median is reported"
    )
    add_source_options(p)
    args = p.parse_args()
    if args.cache is not None and args.source == "both":
        p.error("--cache: name the source the cache was built from, --source synthetic or real")
    names = chosen_sources(p, args)
    from riskworld_model.data import RiskCacheDataset, StreamingRiskDataset

    with tempfile.TemporaryDirectory() as tmp:
        caches = {names[0]: args.cache} if args.cache else _build(args, names, tmp)
        for source in names:
            cache, fields_of_source = caches[source], _source_fields(source, args)
            for fields_name, fields in (
                ("network_inputs", INPUTS),
                ("defaults", None),
                ("all_arrays", "all"),
            ):
                for name, kind in (
                    ("map_style", RiskCacheDataset),
                    ("streaming", StreamingRiskDataset),
                ):
                    runs = [
                        time_loader(kind(cache, fields=fields), args.workers, args.batch)
                        for _ in range(args.repeats)
                    ]
                    # the median pass
                    best = sorted(runs, key=lambda r: r["samples_per_s"])[len(runs) // 2]
                    emit(
                        {
                            "bench": f"loader_{name}",
                            **fields_of_source,
                            "fields": fields_name,
                            "workers": args.workers,
                            "batch": args.batch,
                            **best,
                            "target_samples_per_s": 600 if fields == "all" else 1000,
                            "target_first_batch_s": 2.0,
                        }
                    )
            line = _checksum_cost(cache)
            emit({"bench": line.pop("bench"), **fields_of_source, **line})


if __name__ == "__main__":
    main()
