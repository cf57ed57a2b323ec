"""Network timing (paper sec. IV): the `riskworld bench` figures and the FPS and K-scaling rows of
`riskworld eval`.

Every figure of `bench_model` is one JSON-ready dict:

* ``model_params``: parameters per module and in total, for each named size;
* ``model_latency``: batch-1 latency for each K and precision (fp32, bf16 autocast): the full
  forward and, separately, the shared world prediction (RiskExpert + fusion + evolution), as
  medians over timed iterations after warm-up, with the device synchronized around each call and
  the device named; the visual frontend is excluded (inputs carry no visual features);
* ``model_k_scaling``: the K = max / K = min ratio of both medians against the target 1.05
  (paper: 44.16 -> 45.20 ms total, 13.76 -> 13.87 ms world from K = 1 to 24).

With ``frontend=True`` (``riskworld bench --frontend``) the model is ``visual = "camera"`` and
the inputs carry six images at the size's ``camera_size``: ``model_params`` then count the camera
encoder too (``camera`` and its parts ``camera.backbone``, ``camera.neck``, ``camera.depth_head``,
``camera.bev``; paper: 90.81 M in all with its GeoBEV frontend), and ``model_fps`` gives the
batch-1 frames per second of the full forward, images to selection, at the cache's K (the
paper's 11.5 FPS protocol); the K-scaling figures exclude the frontend as the paper's do.

The K values are timed round-robin (one call of each per round) so that drift of the machine
affects them alike.

For a checkpoint on a cache split (`riskworld_model.evaluate`), `measure_fps` times the batch-1
forward over the first samples and `measure_scalability` the same medians per K on one sample
whose candidates `repeat_candidates` extends to K. Every call is timed by `timed`.
"""

from __future__ import annotations

import contextlib
import platform
import statistics
import time
from collections.abc import Callable, Iterator
from functools import partial
from pathlib import Path
from typing import Any

import torch
from torch import Tensor

from riskprep.errors import InputError
from riskprep.spec import CacheSpec
from riskworld_model.camera import parameter_counts as camera_parameter_counts
from riskworld_model.config import SIZES, RiskWorldConfig
from riskworld_model.data import RiskCacheDataset
from riskworld_model.model import RiskWorld, parameter_counts, synthetic_inputs

K_SCALING_TARGET = 1.05
"""Largest acceptable latency ratio K = 24 / K = 1 (docs/benchmarks.md)."""

SCALING_KS = (1, 6, 12, 24)
JITTER_M = 0.25
"""Lateral shift (m) of each further copy of the K cache candidates when K exceeds them."""
FPS_SAMPLES = 32
TIMING_WARMUP = 3
TIMING_ITERS = 20


def device_name(device: torch.device) -> str:
    """The GPU name, or the CPU model from /proc/cpuinfo (platform string elsewhere)."""
    if device.type == "cuda":
        return torch.cuda.get_device_name(device)
    cpuinfo = Path("/proc/cpuinfo")
    if cpuinfo.exists():
        for line in cpuinfo.read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    return platform.processor() or platform.machine()


def timed(fn: Callable[[], object], device: torch.device) -> float:
    """Milliseconds of one call of ``fn()``, the device synchronized before and after (CUDA runs
    asynchronously: without it the clock would stop before the kernels finish).

    Args:
        fn: the call to time; its result is discarded.
        device: the device ``fn`` runs on (synchronized only when it is a CUDA device).

    Returns:
        Wall-clock milliseconds (``time.perf_counter``).
    """
    if device.type == "cuda":
        torch.cuda.synchronize(device)
    start = time.perf_counter()
    fn()
    if device.type == "cuda":
        torch.cuda.synchronize(device)
    return 1e3 * (time.perf_counter() - start)


def time_candidate_counts(
    model: RiskWorld,
    inputs: dict[int, dict[str, torch.Tensor]],
    device: torch.device,
    iters: int,
    warmup: int,
) -> dict[int, tuple[float, float]]:
    """Median milliseconds ``(forward, shared world prediction)`` per K of ``inputs`` (K -> batch),
    the K values timed round-robin (one call of each per round) so that drift affects them alike."""
    forward: dict[int, list[float]] = {k: [] for k in inputs}
    world: dict[int, list[float]] = {k: [] for k in inputs}
    with torch.inference_mode():
        for round_ in range(warmup + iters):
            for k, batch in inputs.items():
                w = timed(partial(model.predict_world, batch), device)
                f = timed(partial(model, batch), device)
                if round_ >= warmup:
                    world[k].append(w)
                    forward[k].append(f)
    return {k: (statistics.median(forward[k]), statistics.median(world[k])) for k in inputs}


def bench_model(
    spec: CacheSpec,
    size: str = "tiny",
    device: str = "cpu",
    ks: tuple[int, ...] = (1, 6, 12, 24),
    iters: int = 50,
    warmup: int = 5,
    precisions: tuple[str, ...] = ("fp32", "bf16"),
    seed: int = 0,
    frontend: bool = False,
) -> Iterator[dict]:
    """Yield the benchmark figures (see the module docstring).

    Args:
        spec: cache spec giving the data geometry.
        size: the named size to time (parameter counts cover every size).
        device: torch device string, e.g. ``cpu`` or ``cuda``.
        ks: candidate counts to time.
        iters: timed calls per K and precision.
        warmup: untimed calls per K and precision first.
        precisions: ``fp32`` and / or ``bf16`` (bfloat16 autocast).
        seed: seed of the weights and the synthetic inputs.
        frontend: time the camera model, images included (module docstring).
    """
    unknown = [p for p in precisions if p not in ("fp32", "bf16")]
    if unknown:
        raise InputError(f"unknown precision {unknown[0]!r} (fp32, bf16)")
    visual = {"visual": "camera"} if frontend else {}
    for name in SIZES:
        net = RiskWorld(RiskWorldConfig.from_spec(spec, name, **visual))
        counts = parameter_counts(net)
        if frontend:
            counts |= {f"camera.{k}": n for k, n in camera_parameter_counts(net.camera).items()}
        for module, n in counts.items():
            yield {"bench": "model_params", "size": name, "module": module, "params": n}

    dev = torch.device(device)
    torch.manual_seed(seed)
    config = RiskWorldConfig.from_spec(spec, size, **visual)
    model = RiskWorld(config).to(dev).eval()
    if frontend:
        ks = (config.candidates,)
    inputs = {k: synthetic_inputs(config, batch=1, candidates=k, seed=seed, device=dev) for k in ks}
    common = {
        "size": size,
        "device": dev.type,
        "device_name": device_name(dev),
        "batch": 1,
        "grid": [config.grid_height, config.grid_width],
        "world_grid": [config.world_grid.height, config.world_grid.width],
        "frontend": frontend,
        **({"camera_size": list(config.camera_size)} if frontend else {}),
    }
    for precision in precisions:
        autocast = (
            torch.autocast(dev.type, dtype=torch.bfloat16)
            if precision == "bf16"
            else contextlib.nullcontext()
        )
        with autocast:
            medians = time_candidate_counts(model, inputs, dev, iters, warmup)
        for k in ks:
            yield {
                "bench": "model_latency",
                **common,
                "precision": precision,
                "K": k,
                "iters": iters,
                "forward_ms": round(medians[k][0], 3),
                "world_ms": round(medians[k][1], 3),
            }
        if frontend:
            forward = medians[config.candidates][0]
            yield {
                "bench": "model_fps",
                **common,
                "precision": precision,
                "K": config.candidates,
                "forward_ms": round(forward, 3),
                "fps": float(f"{1e3 / forward:.4g}"),  # 4 significant digits: slow CPUs run < 1 FPS
            }
            continue
        lo, hi = min(ks), max(ks)
        ratio = medians[hi][0] / medians[lo][0]
        yield {
            "bench": "model_k_scaling",
            **common,
            "precision": precision,
            "K": [lo, hi],
            "forward_ratio": round(ratio, 4),
            "world_ratio": round(medians[hi][1] / medians[lo][1], 4),
            "target": K_SCALING_TARGET,
            "ok": ratio <= K_SCALING_TARGET,
        }


# ---------------------------------------------------------------- timings of riskworld eval


def repeat_candidates(candidates: Tensor, k: int) -> Tensor:
    """(B, k, T, 3) from (B, K0, T, 3): the first k of the K0, then further copies shifted right by
    `JITTER_M` metres per copy (deterministic)."""
    k0 = candidates.shape[1]
    index = torch.arange(k, device=candidates.device)
    shift = torch.zeros(k, 1, 3, device=candidates.device, dtype=candidates.dtype)
    shift[:, 0, 0] = JITTER_M * (index // k0).to(candidates.dtype)
    return candidates[:, index % k0] + shift


def measure_fps(
    model: RiskWorld,
    dataset: RiskCacheDataset,
    device: str,
    variant: str,
    risk_features: str,
    n: int = FPS_SAMPLES,
    warmup: int = TIMING_WARMUP,
) -> dict[str, Any]:
    """Samples per second of the full forward at batch 1 over the first ``n`` samples, inputs on the
    device beforehand, after ``warmup`` untimed calls (data loading excluded)."""
    dev = torch.device(device)
    samples = [dataset.__getitems__([i]).to(dev).data for i in range(min(n, len(dataset)))]
    with torch.inference_mode():
        for _ in range(warmup):
            model(samples[0], variant, risk_features)
        ms = [timed(lambda s=s: model(s, variant, risk_features), dev) for s in samples]
    return {"fps": 1e3 * len(ms) / sum(ms), "fps_samples": len(ms), "fps_warmup": warmup}


def measure_scalability(
    model: RiskWorld,
    inputs: dict[str, Tensor],
    device: str,
    ks: tuple[int, ...] = SCALING_KS,
    iters: int = TIMING_ITERS,
    warmup: int = TIMING_WARMUP,
) -> dict[str, Any]:
    """Median batch-1 milliseconds of the forward and of the shared world prediction per K
    (candidates from `repeat_candidates`; `time_candidate_counts`), and the K = max / K = min
    ratios."""
    per_k = {k: {**inputs, "candidates": repeat_candidates(inputs["candidates"], k)} for k in ks}
    medians = time_candidate_counts(model, per_k, torch.device(device), iters, warmup)
    rows = [{"K": k, "forward_ms": medians[k][0], "world_ms": medians[k][1]} for k in ks]
    lo, hi = rows[0], rows[-1]
    return {
        "rows": rows,
        "iters": iters,
        "warmup": warmup,
        "batch": 1,
        "forward_ratio": hi["forward_ms"] / lo["forward_ms"],
        "world_ratio": hi["world_ms"] / lo["world_ms"],
    }
