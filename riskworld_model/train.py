"""Staged training from a risk cache (paper sec. III-E), single process or DDP under torchrun.

Stages in the order of `riskworld_model.stages.STAGES`, the one table of what each stage trains,
on which loss, from which cache arrays (``pri_bce`` swaps in the evolution stage with the p^F BCE).

AdamW (lr 1e-4 by default; the calibration stage at its own ``calibration_lr``, the paper's 1e-4),
global batch 16 split evenly over the ranks. Batches are drawn per
step from a generator seeded by (seed, stage, step): the order does not depend on the process
count or on where a run was interrupted, so ``resume`` continues the same run exactly. The
calibration stage samples event-balanced: samples with a collision label among their candidates
make up half of each batch in expectation.

A run folder holds ``checkpoint.pt`` (the latest state: weights, the optimizer of the stage in
progress, that stage and step, the steps done per stage, RNG),
``metrics.jsonl`` (one line per step: stage, step, loss and its components, seconds) and, when
every requested stage is done, ``model.pt`` (weights and config, for evaluation). Checkpoints load
with ``weights_only=True``.
"""

from __future__ import annotations

import contextlib
import dataclasses
import json
import math
import os
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch.utils.data import DataLoader, Sampler
from tqdm import tqdm

from riskprep.errors import CheckpointError, InputError
from riskprep.store.reader import RiskCache
from riskprep.versions import CONTENT_VERSION, EXTRACTOR_VERSION
from riskworld_model.camera import load_backbone_weights
from riskworld_model.checkpoint import (
    cache_identity,
    checkpoint_config,
    config_to_dict,
    read_checkpoint,
    save_checkpoint,
)
from riskworld_model.config import RiskWorldConfig
from riskworld_model.data import RiskCacheDataset, collate
from riskworld_model.model import RiskWorld
from riskworld_model.stages import INPUTS, STAGES, Stage, stage_table
from riskworld_model.visual import VisualSource


@dataclass(frozen=True)
class TrainConfig:
    """A training run.

    Attributes:
        cache: risk cache; its ``train`` split is used.
        out: run folder.
        stage: a stage of `riskworld_model.stages.STAGES`, or ``all`` for every stage in order.
        steps: optimizer steps per stage.
        batch: global batch size (over all ranks; must divide evenly).
        lr: AdamW learning rate of every stage but calibration. weight_decay: AdamW weight decay.
        calibration_lr: AdamW learning rate of the calibration stage (the bridge): the paper's
            1e-4 by default, whatever ``lr`` is.
        size: named model size (`riskworld_model.config.SIZES`) of a new run.
        seed: seed of the initial weights and of the batch order.
        workers: DataLoader worker processes per rank.
        device: ``cpu`` or ``cuda`` (under torchrun, the local rank's GPU).
        ckpt_every: steps between checkpoints (and at each stage's end).
        resume: continue from ``out/checkpoint.pt``: each stage runs from the steps it has done to
            ``steps`` (an interrupted stage resumes, a finished one is skipped or, given more steps,
            continued).
        progress: show a progress bar (rank 0).
        pri_bce: train PRI in the evolution stage with a BCE of p^F (`riskworld_model.stages`;
            not in the paper). Default False.
        visual: the visual input of a new run: ``none``, ``camera`` (the built-in encoder on the
            six images, from ``camera_root`` or the cache's ``stored_images``) or
            ``precomputed:PATH`` (`riskworld_model.visual.VisualSource`); a resumed run keeps
            its checkpoint's.
        camera_root, stored_images: where ``camera`` images come from.
        camera_size: (width, height) of the images a new camera model reads (default: the
            size's, `riskworld_model.config.SIZES`).
        backbone_weights: a local torchvision state dict of the camera backbone (for example
            ImageNet ResNet weights) loaded into a new camera model (``weights_only=True``;
            nothing downloads); None starts from random weights.
        evidence: the evidence encoder of a new run (`riskworld_model.config.EVIDENCE_MODES`;
            a resumed run keeps its checkpoint's). Default ``shared``.
        csr_state_gradient: a new run lets CSR's losses reach the current state
            (`riskworld_model.config.RiskWorldConfig.csr_state_gradient`). Default False.
        precision: ``fp32`` (the default) or ``bf16``: the forward pass under bf16 autocast
            (matrix products and convolutions in bfloat16, reductions and the network's own
            ``.float()`` outputs in float32), the outputs cast to float32 before the losses, the
            weights, gradients and AdamW state in float32 (no loss scaling: bf16 has float32's
            exponent range). Runs on CPU too. `PRECISION_TOLERANCE` is what it may change.
        compile: ``torch.compile`` the network for the training steps (default off; the saved
            weights are the plain module's).
        holdout_every: hold every k-th scene of the train split out of the stages that fit the
            network; the stages marked ``heldout`` (calibration) train on those scenes only, so
            the bridge learns from the scorer's errors on scenes it has not fitted
            (`holdout_scenes`; not in the paper, which does not say on which data the bridge is
            calibrated). 0 (the default): every stage trains on the whole train split.
    """

    cache: str
    out: str
    stage: str = "all"
    steps: int = 200
    batch: int = 16
    lr: float = 1e-4
    calibration_lr: float = 1e-4
    weight_decay: float = 0.01
    size: str = "tiny"
    seed: int = 0
    workers: int = 2
    device: str = "cpu"
    ckpt_every: int = 50
    resume: bool = False
    progress: bool = True
    pri_bce: bool = False
    visual: str = "none"
    camera_root: str | None = None
    stored_images: bool = False
    camera_size: tuple[int, int] | None = None
    backbone_weights: str | None = None
    holdout_every: int = 0
    evidence: str = "shared"
    csr_state_gradient: bool = False
    precision: str = "fp32"
    compile: bool = False

    @property
    def visual_source(self) -> VisualSource:
        return VisualSource.parse(self.visual, self.camera_root, self.stored_images)


PRECISIONS = ("fp32", "bf16")
"""`TrainConfig.precision` choices."""
PRECISION_TOLERANCE = 0.01
"""Largest relative difference of a stage's bf16 loss from fp32's at the same weights and batch
(`tests/test_train.py`; measured on the toy cache: 0.006 % expert, 0.06 % scorer, 0.25 %
evolution and calibration; bf16 keeps 8 bits of mantissa)."""


def autocast(device: torch.device, precision: str):
    """The autocast context of ``precision`` on ``device`` (a no-op for fp32)."""
    return torch.autocast(device.type, dtype=torch.bfloat16, enabled=precision == "bf16")


def as_float32(outputs: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
    """The network's outputs with every floating tensor in float32 (the losses' precision)."""
    return {k: v.float() if v.is_floating_point() else v for k, v in outputs.items()}


class StepBatches(Sampler[list[int]]):
    """Per-step batches of dataset indices from ``pool``: step s draws ``batch`` of them with a
    generator seeded by (seed, stage, s) (with replacement when ``weights`` over the pool are given,
    by those probabilities), and this rank takes every ``world``-th. Stateless, so a run resumes at
    any step exactly."""

    def __init__(
        self,
        pool: np.ndarray,
        batch: int,
        seed: int,
        stage: int,
        start: int,
        stop: int,
        rank: int,
        world: int,
        weights: np.ndarray | None = None,
    ) -> None:
        self.pool, self.n, self.batch, self.seed, self.stage = (
            np.asarray(pool),
            len(pool),
            batch,
            seed,
            stage,
        )
        self.start, self.stop, self.rank, self.world, self.weights = (
            start,
            stop,
            rank,
            world,
            weights,
        )

    def __len__(self) -> int:
        return max(self.stop - self.start, 0)

    def __iter__(self):
        for step in range(self.start, self.stop):
            rng = np.random.default_rng([self.seed, self.stage, step])
            if self.weights is not None:
                idx = rng.choice(self.n, size=self.batch, replace=True, p=self.weights)
            else:
                idx = rng.choice(self.n, size=self.batch, replace=self.batch > self.n)
            yield [int(i) for i in self.pool[idx[self.rank :: self.world]]]


def holdout_scenes(scenes: np.ndarray, every: int) -> np.ndarray:
    """(N,) bool: the rows of every ``every``-th scene, counted in order of first appearance from
    the first; all False when ``every`` is 0."""
    if every < 0:
        raise InputError(f"holdout_every must be >= 0, got {every}")
    if every == 0:
        return np.zeros(len(scenes), dtype=bool)
    names, first, inverse = np.unique(scenes, return_index=True, return_inverse=True)
    rank = np.empty(len(names), dtype=np.int64)
    rank[np.argsort(first, kind="stable")] = np.arange(len(names))
    return rank[inverse] % every == 0


def event_weights(cache: RiskCache, rows: np.ndarray) -> np.ndarray | None:
    """Sampling probabilities that give samples with a collision label half of the mass (None if a
    class is empty)."""
    data = cache.read_rows(rows, ("cand_coll", "cand_coll_mask"))
    events = (data["cand_coll"] & data["cand_coll_mask"]).reshape(len(rows), -1).any(1)
    n_pos = int(events.sum())
    if n_pos in (0, len(events)):
        return None
    return np.where(events, 0.5 / n_pos, 0.5 / (len(events) - n_pos))


def _distributed() -> tuple[int, int, int]:
    """(rank, world size, local rank); initializes the process group under torchrun."""
    world = int(os.environ.get("WORLD_SIZE", 1))
    if world == 1:
        return 0, 1, 0
    if not torch.distributed.is_initialized():
        backend = "nccl" if torch.cuda.is_available() else "gloo"
        torch.distributed.init_process_group(backend)
    return torch.distributed.get_rank(), world, int(os.environ.get("LOCAL_RANK", 0))


def _model_config(
    cfg: TrainConfig, cache: RiskCache, ckpt: dict[str, Any] | None
) -> RiskWorldConfig:
    if ckpt is not None:
        return checkpoint_config(Path(cfg.out) / "checkpoint.pt", ckpt)
    overrides = cfg.visual_source.config_overrides()
    overrides |= {"evidence": cfg.evidence, "csr_state_gradient": cfg.csr_state_gradient}
    if cfg.camera_size is not None:
        if cfg.visual != "camera":
            raise InputError("camera_size needs visual camera")
        overrides["camera_size"] = tuple(cfg.camera_size)
    return RiskWorldConfig.from_spec(cache.spec, cfg.size, **overrides)


def _check(cfg: TrainConfig) -> None:
    """Refuse settings no run can use, naming the option."""
    if cfg.stage != "all" and cfg.stage not in STAGES:
        raise InputError(f"stage must be one of {', '.join(STAGES)} or all, got {cfg.stage!r}")
    for name, minimum in (
        ("steps", 1),
        ("batch", 1),
        ("ckpt_every", 1),
        ("workers", 0),
        ("holdout_every", 0),
    ):
        if getattr(cfg, name) < minimum:
            raise InputError(
                f"--{name.replace('_', '-')} must be >= {minimum}, got {getattr(cfg, name)}"
            )
    for name in ("lr", "calibration_lr"):
        if not (math.isfinite(getattr(cfg, name)) and getattr(cfg, name) > 0):
            raise InputError(
                f"--{name.replace('_', '-')} must be a finite number > 0, got {getattr(cfg, name)}"
            )
    if cfg.precision not in PRECISIONS:
        raise InputError(
            f"--precision must be one of {', '.join(PRECISIONS)}, got {cfg.precision!r}"
        )
    if not (math.isfinite(cfg.weight_decay) and cfg.weight_decay >= 0):
        raise InputError(f"weight decay must be a finite number >= 0, got {cfg.weight_decay}")


def train(cfg: TrainConfig) -> dict[str, Any]:
    """Run the stages of ``cfg``; returns a summary (first and last loss per stage, model path)."""
    _check(cfg)
    source = cfg.visual_source  # an unusable --visual fails here, before any work
    rank, world, local_rank = _distributed()
    if cfg.batch % world:
        raise InputError(f"batch {cfg.batch} does not divide over {world} ranks")
    device = torch.device(
        f"cuda:{local_rank}" if cfg.device == "cuda" and world > 1 else cfg.device
    )
    out = Path(cfg.out)
    ckpt_path = out / "checkpoint.pt"
    ckpt = read_checkpoint(ckpt_path, "cpu") if cfg.resume and ckpt_path.exists() else None
    if cfg.resume and ckpt is None and rank == 0:
        print(f"riskworld train: no checkpoint in {out}, starting a new run")
    cache = RiskCache(cfg.cache)
    identity = cache_identity(cache)
    if cache.stale and rank == 0:
        print(
            f"riskworld train: warning: {cfg.cache} was built by content version "
            f"{cache.content_version}, extractor version {cache.extractor_version}; "
            f"this riskprep builds {CONTENT_VERSION}, {EXTRACTOR_VERSION} "
            "(rebuild it for the current features)",
            file=sys.stderr,
        )
    if ckpt is not None and ckpt["cache"] != identity:
        raise CheckpointError(
            f"{ckpt_path} was trained on cache {ckpt['cache']}, not {identity} ({cfg.cache}); "
            f"use another --out"
        )
    torch.manual_seed(cfg.seed)
    model = RiskWorld(_model_config(cfg, cache, ckpt))
    done: dict[str, int] = {k: int(v) for k, v in ckpt["done"].items()} if ckpt else {}
    if ckpt is not None:
        model.load_state_dict(ckpt["model"])
        torch.set_rng_state(ckpt["rng"])
    elif cfg.backbone_weights is not None:
        if model.config.visual != "camera":
            raise InputError("backbone_weights needs visual camera")
        load_backbone_weights(model.camera.backbone, cfg.backbone_weights)
    model.to(device)
    table = stage_table(cfg.pri_bce)
    names = list(table) if cfg.stage == "all" else [cfg.stage]
    if rank == 0:
        out.mkdir(parents=True, exist_ok=True)
    summary: dict[str, Any] = {"out": str(out), "stages": {}}
    for name in names:
        stage = table[name]
        start = done.get(name, 0)
        if start >= cfg.steps:
            continue
        model.set_trainable(stage.prefixes(model))
        params = [p for p in model.parameters() if p.requires_grad]
        lr = getattr(cfg, stage.lr)
        optimizer = torch.optim.AdamW(params, lr=lr, weight_decay=cfg.weight_decay)
        if start > 0 and ckpt is not None and ckpt["stage"] == name:
            optimizer.load_state_dict(ckpt["optimizer"])
        net = (
            torch.nn.parallel.DistributedDataParallel(model, find_unused_parameters=True)
            if world > 1
            else model
        )
        net = torch.compile(net) if cfg.compile else net
        # RiskExpert's pretraining reads no visual input
        visual = {} if stage.until == "reconstruction" else source.dataset_kwargs(model.config)
        dataset = RiskCacheDataset(cfg.cache, fields=INPUTS + stage.reads, split="train", **visual)
        held = holdout_scenes(cache.columns["scene"][dataset.rows], cfg.holdout_every)
        pool = (
            np.flatnonzero(held == stage.heldout) if cfg.holdout_every else np.arange(len(dataset))
        )
        if len(pool) == 0:
            raise InputError(
                f"stage {name}: holdout_every={cfg.holdout_every} leaves it no train sample"
            )
        weights = event_weights(cache, dataset.rows[pool]) if stage.balanced else None
        sampler = StepBatches(
            pool,
            cfg.batch,
            cfg.seed,
            list(table).index(name),
            start,
            cfg.steps,
            rank,
            world,
            weights,
        )
        loader = DataLoader(
            dataset,
            batch_sampler=sampler,
            num_workers=cfg.workers,
            collate_fn=collate,
            pin_memory=device.type == "cuda",  # Batch.to copies with non_blocking=True
        )
        losses = _run_stage(
            stage, net, model, optimizer, loader, start, cfg, rank, device, done, out, identity
        )
        done[name] = cfg.steps
        _save(out, model, optimizer, name, cfg.steps, done, cfg, identity, rank)
        summary["stages"][name] = losses
    if rank == 0:
        save_checkpoint(
            out / "model.pt",
            _payload(model, names[-1], done.get(names[-1], 0), done, cfg, identity),
        )
    summary["model"] = str(out / "model.pt")
    summary["rank"] = rank
    summary["param_sum"] = float(sum(p.detach().double().sum() for p in model.parameters()))
    if world > 1:
        torch.distributed.barrier()
    return summary


def _run_stage(
    stage: Stage, net, model, optimizer, loader, start, cfg, rank, device, done, out, identity
) -> dict:
    first = last = None  # the modes of the modules were set by RiskWorld.set_trainable
    bar = tqdm(
        total=cfg.steps,
        initial=start,
        desc=f"train {stage.name}",
        unit="step",
        disable=not (cfg.progress and rank == 0),
    )
    with open(out / "metrics.jsonl", "a") if rank == 0 else contextlib.nullcontext() as log:
        for step, batch in enumerate(loader, start=start):
            t0 = time.perf_counter()
            inputs = batch.to(device).data
            with autocast(device, cfg.precision):
                result = net(inputs, until=stage.until)
            loss, parts = stage.loss(as_float32(result), inputs, model.config)
            optimizer.zero_grad(set_to_none=True)
            loss.backward()
            optimizer.step()
            value = float(loss.detach())
            first = value if first is None else first
            last = value
            if rank == 0:
                log.write(
                    json.dumps(
                        {
                            "stage": stage.name,
                            "step": step + 1,
                            "loss": value,
                            **parts,
                            "seconds": round(time.perf_counter() - t0, 4),
                        }
                    )
                    + "\n"
                )
                log.flush()
            bar.update(1)
            if (step + 1) % cfg.ckpt_every == 0 and step + 1 < cfg.steps:
                _save(
                    out,
                    model,
                    optimizer,
                    stage.name,
                    step + 1,
                    {**done, stage.name: step + 1},
                    cfg,
                    identity,
                    rank,
                )
    bar.close()
    return {"steps": cfg.steps, "first_loss": first, "last_loss": last}


def _payload(
    model, stage: str, step: int, done: dict[str, int], cfg: TrainConfig, identity
) -> dict[str, Any]:
    """What ``model.pt`` holds; the resumable ``checkpoint.pt`` adds the optimizer and RNG state."""
    return {
        "model": model.state_dict(),
        "config": config_to_dict(model.config),
        "stage": stage,
        "step": step,
        "done": dict(done),
        "train": dataclasses.asdict(cfg),
        "cache": identity,
    }


def _save(out, model, optimizer, stage, step, done, cfg, identity, rank) -> None:
    if rank != 0:
        return
    save_checkpoint(
        out / "checkpoint.pt",
        {
            **_payload(model, stage, step, done, cfg, identity),
            "optimizer": optimizer.state_dict(),
            "rng": torch.get_rng_state(),
        },
    )
