"""Benchmark: how the cost of each step grows with the data, from towns of 50 and 200 scenes to
nuScenes trainval's 850 (``make bench-scale``).

For each ``--scenes`` value a synthetic town (density 0.7, the demo's) goes through every step,
each timed on its own, at the mini spec (``cache_specs/mini.toml``, the one ``make demo`` and the
tests use, so that a training epoch of 850 scenes fits in the run):

- ``synth_s``: writing the town (``riskprep synth``);
- ``extract_s`` and ``build``: ``riskprep extract`` and ``riskprep build`` (2 loky workers) as
  processes of their own, watched every `POLL_S` by psutil: samples/s of the build, the peak RSS
  (``VmHWM``) of the builder process and the largest of its worker processes;
- ``cache_bytes``: the cache folder on disk;
- ``loader``: one epoch of `RiskCacheDataset` (network inputs) through a DataLoader, 2 workers,
  batch 16 (`bench_common.time_loader`);
- ``train_epoch``: one epoch of the tiny model's scorer stage over the train split at batch 16
  (`riskworld_model.train`), samples/s;
- ``eval_plan_s``: ``riskprep eval-plan --protocol vad`` of the GT on the val split.

One ``scale`` JSON line per town, then ``scale_growth``: for each cost the slope of log(cost) over
log(samples) between the smallest and the largest town (1 is linear), and ``scale_dask``: the
middle town built again with the Dask backend (a LocalCluster of 2 worker processes) beside
loky, with whether both caches hold the same bytes. ``--plot`` draws cost against samples
(log-log).

    python pipelines/bench_scale.py --scenes 50,200,850 --out out/scale \\
        --jsonl docs/results/scale.jsonl --plot docs/results/scale.png
"""

from __future__ import annotations

import argparse
import hashlib
import json
import math
import subprocess
import sys
import threading
import time
from pathlib import Path

from bench_common import ROOT, emit, machine, time_loader

SPEC = ROOT / "cache_specs" / "mini.toml"
VERSION = "v1.0-trainval"
DENSITY = 0.7
WORKERS = 2
BATCH = 16
POLL_S = 0.2
COSTS = (
    "synth_s",
    "extract_s",
    "build_s",
    "cache_bytes",
    "loader_s",
    "train_epoch_s",
    "eval_plan_s",
    "builder_peak_rss_mb",
    "worker_peak_rss_mb",
)
"""The figures of a ``scale`` line whose growth ``scale_growth`` reports."""


def _vm_hwm_mb(pid: int) -> float:
    """Peak resident set (``VmHWM``) of a live process, MB; 0 when it is gone."""
    try:
        for line in Path(f"/proc/{pid}/status").read_text().splitlines():
            if line.startswith("VmHWM:"):
                return int(line.split()[1]) / 1024
    except OSError:
        pass
    return 0.0


def watched(argv: list[str]) -> tuple[float, float, float]:
    """Run ``argv``; returns (seconds, peak RSS of the process, largest peak RSS of its
    descendants) in MB, sampled every `POLL_S`."""
    import psutil

    peaks: dict[int, float] = {}
    start = time.perf_counter()
    proc = subprocess.Popen(argv, stdout=subprocess.DEVNULL)
    done = threading.Event()

    def poll() -> None:
        parent = psutil.Process(proc.pid)
        while not done.is_set():
            try:
                pids = [proc.pid] + [c.pid for c in parent.children(recursive=True)]
            except psutil.Error:
                pids = [proc.pid]
            for pid in pids:
                peaks[pid] = max(peaks.get(pid, 0.0), _vm_hwm_mb(pid))
            done.wait(POLL_S)

    thread = threading.Thread(target=poll, daemon=True)
    thread.start()
    code = proc.wait()
    seconds = time.perf_counter() - start
    done.set()
    thread.join()
    if code:
        raise SystemExit(f"bench_scale: {' '.join(argv)} exited {code}")
    workers = [v for pid, v in peaks.items() if pid != proc.pid]
    return seconds, peaks.get(proc.pid, 0.0), max(workers, default=0.0)


def _tool(name: str) -> str:
    return str(Path(sys.executable).parent / name)


def _bytes(folder: Path) -> int:
    return sum(p.stat().st_size for p in folder.rglob("*") if p.is_file())


def _digest(cache: Path) -> str:
    """sha256 over the cache's data: the shards, the index, the codebook and the camera table;
    not the manifest and the ``units/`` records, which describe the build (its timings)."""
    h = hashlib.sha256()
    for p in sorted(cache.rglob("*")):
        if p.is_file() and p.name != "manifest.json" and "units" not in p.relative_to(cache).parts:
            h.update(p.relative_to(cache).as_posix().encode())
            h.update(p.read_bytes())
    return h.hexdigest()


def _build(logs: Path, out: Path, backend: str) -> tuple[Path, float, float, float]:
    argv = [_tool("riskprep"), "build", "--spec", str(SPEC), "--logs", str(logs)]
    argv += ["--out", str(out), "--workers", str(WORKERS), "--backend", backend, "--no-progress"]
    seconds, builder, worker = watched(argv)
    cache = next(p for p in out.iterdir() if (p / "manifest.json").exists())
    return cache, seconds, builder, worker


def scale_line(scenes: int, work: Path) -> tuple[dict, Path, Path]:
    """The ``scale`` line of one town, its canonical logs and cache."""
    import torch

    from riskprep.baselines import run_baselines
    from riskprep.metrics import evaluate_many
    from riskprep.store.reader import RiskCache
    from riskprep.synthetic import SynthConfig, write_dataroot
    from riskworld_model.data import RiskCacheDataset
    from riskworld_model.stages import INPUTS
    from riskworld_model.train import TrainConfig, train

    folder = work / f"town-{scenes}"
    start = time.perf_counter()
    write_dataroot(folder / "synth", SynthConfig(scenes=scenes, density=DENSITY), progress=False)
    synth_s = time.perf_counter() - start
    logs = folder / "logs"
    argv = [_tool("riskprep"), "extract", "--dataroot", str(folder / "synth")]
    extract_s, _, _ = watched([*argv, "--version", VERSION, "--out", str(logs), "--no-progress"])
    cache, build_s, builder, worker = _build(logs, folder / "loky", "loky")
    rc = RiskCache(str(cache))
    n, n_train = len(rc.columns["token"]), len(rc.select(split="train"))
    loader = time_loader(RiskCacheDataset(str(cache), fields=INPUTS), WORKERS, BATCH)
    steps = math.ceil(n_train / BATCH)
    torch.manual_seed(0)
    start = time.perf_counter()
    train(
        TrainConfig(
            str(cache),
            str(folder / "run"),
            stage="scorer",
            steps=steps,
            batch=BATCH,
            workers=WORKERS,
            progress=False,
            ckpt_every=steps,
        )
    )
    train_s = time.perf_counter() - start
    run_baselines(cache, folder / "preds", names=["gt"], progress=False)
    start = time.perf_counter()
    evaluate_many(str(cache), [folder / "preds" / "gt.parquet"], ["vad"], split="val")
    eval_s = time.perf_counter() - start
    line = {
        "bench": "scale",
        "scenes": scenes,
        "samples": n,
        "train_samples": n_train,
        "synth_s": round(synth_s, 2),
        "extract_s": round(extract_s, 2),
        "build_s": round(build_s, 2),
        "build_samples_per_s": round(n / build_s, 1),
        "builder_peak_rss_mb": round(builder, 1),
        "worker_peak_rss_mb": round(worker, 1),
        "cache_bytes": _bytes(cache),
        "loader_s": round(loader["samples"] / loader["samples_per_s"], 2),
        "loader_samples_per_s": loader["samples_per_s"],
        "train_epoch_s": round(train_s, 2),
        "train_samples_per_s": round(steps * BATCH / train_s, 1),
        "eval_plan_s": round(eval_s, 2),
    }
    return line, logs, cache


def growth(lines: list[dict]) -> dict:
    """``scale_growth``: the log-log slope of each cost between the smallest and largest town."""
    lo, hi = min(lines, key=lambda x: x["samples"]), max(lines, key=lambda x: x["samples"])
    ratio = math.log(hi["samples"] / lo["samples"])
    slopes = {
        k: round(math.log(max(hi[k], 1e-9) / max(lo[k], 1e-9)) / ratio, 3)
        for k in COSTS
        if lo[k] > 0
    }
    return {"bench": "scale_growth", "samples": [lo["samples"], hi["samples"]], "slopes": slopes}


def dask_line(logs: Path, loky_cache: Path, loky_s: float, work: Path) -> dict:
    """``scale_dask``: the same logs built on a Dask LocalCluster of 2 worker processes."""
    from riskprep.store.reader import RiskCache

    cache, seconds, _, _ = _build(logs, work / "dask", "dask")
    n = len(RiskCache(str(cache)).columns["token"])
    return {
        "bench": "scale_dask",
        "samples": n,
        "loky_samples_per_s": round(n / loky_s, 1),
        "dask_samples_per_s": round(n / seconds, 1),
        "workers": WORKERS,
        "same_bytes": _digest(cache) == _digest(loky_cache),
    }


def plot(lines: list[dict], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(7, 4.5))
    xs = [x["samples"] for x in lines]
    for k in ("synth_s", "extract_s", "build_s", "loader_s", "train_epoch_s", "eval_plan_s"):
        ax.loglog(xs, [x[k] for x in lines], "o-", label=k.removesuffix("_s"))
    ax.loglog(xs, [x["cache_bytes"] / 1e6 for x in lines], "s--", label="cache MB")
    ax.set_xlabel("samples")
    ax.set_ylabel("seconds (MB for the cache)")
    ax.set_title("cost against data size (2 CPU cores, mini spec)")
    ax.grid(True, which="both", alpha=0.3)
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=110)


def main() -> None:
    p = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    p.add_argument("--scenes", default="50,200,850", help="town sizes (default 50,200,850)")
    p.add_argument("--out", type=Path, default=ROOT / "out" / "scale", help="work folder")
    p.add_argument("--jsonl", type=Path, help="also write the lines to this file")
    p.add_argument("--plot", type=Path, help="write the log-log plot to this PNG")
    args = p.parse_args()
    sizes = sorted(int(s) for s in args.scenes.split(","))
    args.out.mkdir(parents=True, exist_ok=True)
    lines = [machine()]
    emit(lines[0])
    results = []
    for scenes in sizes:
        line, logs, cache = scale_line(scenes, args.out)
        results.append((line, logs, cache))
        lines.append(line)
        emit(line)
    if len(results) > 1:
        lines.append(growth([r[0] for r in results]))
        emit(lines[-1])
    middle, logs, cache = results[len(results) // 2]  # large enough that start-up is not all
    lines.append(dask_line(logs, cache, middle["build_s"], args.out / f"town-{middle['scenes']}"))
    emit(lines[-1])
    if args.jsonl:
        args.jsonl.parent.mkdir(parents=True, exist_ok=True)
        args.jsonl.write_text("".join(json.dumps(x) + "\n" for x in lines))
    if args.plot:
        plot([r[0] for r in results], args.plot)


if __name__ == "__main__":
    main()
