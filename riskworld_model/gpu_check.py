"""`riskworld gpu-check`: one short run that says how a machine trains and runs RiskWorld, as JSON
lines (``OUT/gpu.jsonl`` and stdout).

On a GPU (``--device cuda``, or ``auto`` where one is present) it checks the paper-size model;
on a CPU the tiny one, so that the same code path runs in the test suite (about a minute on two
cores). `PLANS` fixes both.

1. ``gpu_check_machine``: the device, its name, torch and CUDA versions, the plan.
2. Inference (`riskworld_model.bench.bench_model`): ``model_params`` of every size, camera
   encoder included; batch-1 ``model_latency`` and ``model_k_scaling`` for K = 1, 6, 12, 24 in
   fp32 and bf16 (the paper's K-scaling protocol: the shared world prediction and the full
   forward, no frontend), and ``model_fps`` of the camera model from images to selection at the
   cache's K (the paper's 11.5 FPS protocol).
3. A small synthetic town and its cache at the plan's spec (``OUT/town``, ``OUT/cache``; kept and
   reused by a rerun).
4. ``gpu_check_train``: each stage for the plan's steps at the plan's size on that cache (risk
   input, no camera), in fp32 and bf16 (`riskworld_model.train.TrainConfig.precision`): wall
   samples/s (loading included), steady samples/s (the median step of ``metrics.jsonl`` after
   the first `WARM_STEPS`, computation only) and the peak memory (the CUDA allocator's peak of
   the stage; on a CPU the process's peak RSS so far).
5. ``gpu_check_loader``: the training DataLoader alone over the same arrays (samples/s), beside
   the fastest steady training rate: ``loader_bound`` is true when the loader is slower, i.e. the
   loader would be the bottleneck.
6. ``gpu_check_ddp``: a one-process process group (NCCL on a GPU, gloo on a CPU), the network
   wrapped in DistributedDataParallel, one step and an all-reduce.
"""

from __future__ import annotations

import contextlib
import json
import os
import resource
import socket
import statistics
import sys
import time
from collections.abc import Iterator
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import torch
from torch.utils.data import DataLoader

from riskprep.spec import load_spec
from riskprep.store.reader import RiskCache
from riskworld_model.bench import SCALING_KS, bench_model, device_name
from riskworld_model.config import RiskWorldConfig
from riskworld_model.data import RiskCacheDataset, collate
from riskworld_model.model import RiskWorld
from riskworld_model.stages import INPUTS, STAGES
from riskworld_model.train import PRECISIONS, TrainConfig, train

ROOT = Path(__file__).resolve().parents[1]
WARM_STEPS = 2
"""Steps of a stage left out of its steady rate (allocator, autotuning and first-call costs)."""


@dataclass(frozen=True)
class Plan:
    """What one device class checks.

    Attributes:
        size: model size. spec: cache spec, relative to the repository root.
        scenes: synthetic town size (half train, half val). steps: optimizer steps per stage.
        batch: training batch. workers: DataLoader workers. iters, warmup: timed and untimed
        calls per K and precision of the inference figures. loader_batches: batches the loader
        check reads.
    """

    size: str
    spec: str
    scenes: int
    steps: int
    batch: int
    workers: int
    iters: int
    warmup: int
    loader_batches: int


PLANS = {
    "cuda": Plan("paper", "cache_specs/nuscenes_drf.toml", 4, 50, 16, 4, 30, 5, 40),
    "cpu": Plan("tiny", "cache_specs/mini.toml", 2, 4, 4, 1, 2, 1, 6),
}
"""Device type -> `Plan`: the paper size for 50 steps on a GPU, the tiny model briefly on a CPU."""


def resolve_device(device: str) -> torch.device:
    """``auto``: the first GPU where torch sees one, else the CPU."""
    if device == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    return torch.device(device)


def _peak_memory_mb(device: torch.device) -> float:
    if device.type == "cuda":
        return torch.cuda.max_memory_allocated(device) / 2**20
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024


def small_cache(out: Path, plan: Plan, workers: int) -> str:
    """The check's town and its cache (built once; a rerun reuses them)."""
    from riskprep.build import BuildRequest, build_cache
    from riskprep.synthetic import SynthConfig, write_dataroot

    town = out / "town"
    config = SynthConfig(scenes=plan.scenes, seed=7, val_fraction=0.5)
    if not (town / config.version / "scene.json").exists():
        write_dataroot(town, config, progress=False)
    request = BuildRequest(
        spec_path=ROOT / plan.spec,
        dataroot=town,
        version=config.version,
        out=str(out / "cache"),
        workers=workers,
        progress=False,
    )
    return build_cache(request).cache


def _stage_lines(run: Path, stage: str) -> list[dict[str, Any]]:
    lines = [json.loads(x) for x in (run / "metrics.jsonl").read_text().splitlines()]
    return [x for x in lines if x["stage"] == stage]


def train_throughput(
    cache: str, out: Path, plan: Plan, device: torch.device, precision: str
) -> Iterator[dict[str, Any]]:
    """``gpu_check_train`` lines: every stage in order, one run folder per precision."""
    run = out / f"train-{precision}"
    for k, stage in enumerate(STAGES):
        if device.type == "cuda":
            torch.cuda.reset_peak_memory_stats(device)
        start = time.perf_counter()
        train(
            TrainConfig(
                cache=cache,
                out=str(run),
                stage=stage,
                steps=plan.steps,
                batch=plan.batch,
                size=plan.size,
                workers=plan.workers,
                device=str(device),
                ckpt_every=plan.steps,
                resume=k > 0,  # each stage starts from the weights of the one before
                progress=False,
                precision=precision,
            )
        )
        wall = time.perf_counter() - start
        steps = [x["seconds"] for x in _stage_lines(run, stage)][WARM_STEPS:]
        yield {
            "bench": "gpu_check_train",
            "stage": stage,
            "precision": precision,
            "size": plan.size,
            "steps": plan.steps,
            "batch": plan.batch,
            "wall_s": round(wall, 3),
            "samples_per_s": round(plan.steps * plan.batch / wall, 2),
            "steady_samples_per_s": round(plan.batch / statistics.median(steps), 2),
            "peak_memory_mb": round(_peak_memory_mb(device), 1),
        }


def loader_throughput(cache: str, plan: Plan, fastest_train: float) -> dict[str, Any]:
    """``gpu_check_loader``: the training loader over every array a stage reads."""
    reads = tuple(dict.fromkeys(f for s in STAGES.values() for f in s.reads))
    dataset = RiskCacheDataset(cache, fields=INPUTS + reads, split="train")
    loader = DataLoader(
        dataset,
        batch_size=plan.batch,
        shuffle=True,
        num_workers=plan.workers,
        collate_fn=collate,
        generator=torch.Generator().manual_seed(0),
    )
    seen, start = 0, time.perf_counter()
    while seen < plan.loader_batches * plan.batch:
        for batch in loader:
            seen += len(batch.data["candidates"])
            if seen >= plan.loader_batches * plan.batch:
                break
    rate = seen / (time.perf_counter() - start)
    return {
        "bench": "gpu_check_loader",
        "workers": plan.workers,
        "batch": plan.batch,
        "samples": seen,
        "samples_per_s": round(rate, 2),
        "fastest_steady_train_samples_per_s": fastest_train,
        "loader_bound": rate < fastest_train,
    }


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def ddp_check(cache: str, plan: Plan, device: torch.device) -> dict[str, Any]:
    """``gpu_check_ddp``: a one-process group, DDP around the network, one step, an all-reduce."""
    backend = "nccl" if device.type == "cuda" else "gloo"
    start = time.perf_counter()
    torch.distributed.init_process_group(
        backend, init_method=f"tcp://127.0.0.1:{_free_port()}", rank=0, world_size=1
    )
    try:
        init = time.perf_counter() - start
        spec = RiskCache(cache).spec
        torch.manual_seed(0)
        model = RiskWorld(RiskWorldConfig.from_spec(spec, plan.size)).to(device)
        stage = STAGES["scorer"]
        model.set_trainable(stage.prefixes(model))
        net = torch.nn.parallel.DistributedDataParallel(model, find_unused_parameters=True)
        ds = RiskCacheDataset(cache, fields=INPUTS + stage.reads, split="train")
        batch = collate([ds[i] for i in range(min(plan.batch, len(ds)))]).to(device).data
        loss, _ = stage.loss(net(batch, until=stage.until), batch, model.config)
        loss.backward()
        total = torch.ones(1, device=device)
        torch.distributed.all_reduce(total)
        ok = bool(torch.isfinite(loss)) and float(total) == 1.0
    finally:
        torch.distributed.destroy_process_group()
    return {
        "bench": "gpu_check_ddp",
        "backend": backend,
        "world_size": 1,
        "init_s": round(init, 3),
        "step_s": round(time.perf_counter() - start - init, 3),
        "ok": ok,
    }


def gpu_check(out: Path, device: str = "auto") -> Iterator[dict[str, Any]]:
    """Yield the check's lines (module docstring) and append each to ``out/gpu.jsonl``."""
    dev = resolve_device(device)
    plan = PLANS["cuda" if dev.type == "cuda" else "cpu"]
    out.mkdir(parents=True, exist_ok=True)
    with open(out / "gpu.jsonl", "w") as log:

        def emit(line: dict[str, Any]) -> dict[str, Any]:
            log.write(json.dumps(line) + "\n")
            log.flush()
            return line

        yield emit(
            {
                "bench": "gpu_check_machine",
                "device": dev.type,
                "device_name": device_name(dev),
                "torch": torch.__version__,
                "cuda": torch.version.cuda,
                "python": sys.version.split()[0],
                "cpus": len(os.sched_getaffinity(0)),
                "plan": asdict(plan),
            }
        )
        spec = load_spec(ROOT / plan.spec)
        timing = dict(iters=plan.iters, warmup=plan.warmup, precisions=PRECISIONS)
        for line in bench_model(spec, plan.size, str(dev), SCALING_KS, **timing):
            if line["bench"] != "model_params":  # counted with the camera encoder below
                yield emit(line)
        for line in bench_model(spec, plan.size, str(dev), frontend=True, **timing):
            yield emit(line)
        with contextlib.redirect_stdout(sys.stderr):  # stdout holds the JSON lines only
            cache = small_cache(out, plan, plan.workers)
        rates = []
        for precision in PRECISIONS:
            lines = train_throughput(cache, out, plan, dev, precision)
            while True:
                with contextlib.redirect_stdout(sys.stderr):
                    line = next(lines, None)
                if line is None:
                    break
                rates.append(line["steady_samples_per_s"])
                yield emit(line)
        yield emit(loader_throughput(cache, plan, max(rates)))
        yield emit(ddp_check(cache, plan, dev))
