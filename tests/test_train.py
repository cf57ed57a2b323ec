"""Staged training: every stage's loss falls on a fixed batch, only the right modules train,
a resumed run equals an uninterrupted one, DDP under torchrun keeps the ranks in step."""

from __future__ import annotations

import json
import os
import socket
import subprocess
import sys

import numpy as np
import pytest
import torch

from riskprep.store import RiskCache
from riskworld_model.checkpoint import load_model, read_checkpoint
from riskworld_model.config import RiskWorldConfig
from riskworld_model.data import RiskCacheDataset, collate
from riskworld_model.losses import STAGE_LOSSES
from riskworld_model.model import STAGES, RiskWorld
from riskworld_model.train import INPUTS, STAGE_MODULES, STAGE_ORDER, TARGETS, StepBatches, TrainConfig, train

from conftest import ROOT


def _fixed_batch(cache, stage, n=8):
    ds = RiskCacheDataset(cache, fields=INPUTS + TARGETS[stage], split="train")
    return collate([ds[i] for i in range(n)]).to("cpu").data


@pytest.mark.parametrize("stage", STAGE_ORDER)
def test_a_few_steps_lower_the_loss_of_every_stage(stage, toy_cache):
    torch.manual_seed(0)
    model = RiskWorld(RiskWorldConfig.from_spec(RiskCache(toy_cache).spec, "tiny"))
    model.set_trainable(*STAGE_MODULES[stage])
    before = {k: v.detach().clone() for k, v in model.named_parameters()}
    optimizer = torch.optim.AdamW([p for p in model.parameters() if p.requires_grad], lr=3e-3)
    batch = _fixed_batch(toy_cache, stage)
    losses = []
    for _ in range(12):
        loss, parts = STAGE_LOSSES[stage](model(batch), batch, model.config)
        optimizer.zero_grad()
        loss.backward()
        optimizer.step()
        losses.append(float(loss.detach()))
        assert all(np.isfinite(v) for v in parts.values())
    assert losses[-1] < losses[0], losses
    prefixes = tuple(p for s in STAGE_MODULES[stage] for p in STAGES[s])
    for name, param in model.named_parameters():
        changed = not torch.equal(param.detach(), before[name])
        if not name.startswith(prefixes):
            assert not changed, f"{stage} changed frozen {name}"
    assert any(not torch.equal(p.detach(), before[n]) for n, p in model.named_parameters() if n.startswith(prefixes))


def test_batches_do_not_depend_on_ranks_or_interruptions():
    whole = list(StepBatches(50, 8, seed=3, stage=1, start=0, stop=6, rank=0, world=1))
    split = [list(StepBatches(50, 8, 3, 1, 0, 6, r, 2)) for r in (0, 1)]
    for step in range(6):
        assert sorted(split[0][step] + split[1][step]) == sorted(whole[step])
    assert list(StepBatches(50, 8, 3, 1, 4, 6, 0, 1)) == whole[4:]
    weights = np.r_[np.full(5, 0.5 / 5), np.full(45, 0.5 / 45)]  # the first 5 samples are events
    drawn = np.concatenate(list(StepBatches(50, 16, 0, 3, 0, 200, 0, 1, weights)))
    assert 0.45 < np.mean(drawn < 5) < 0.55  # event-balanced: half of the batch in expectation


def _state(path):
    return read_checkpoint(path)["model"]


def test_resume_continues_the_same_run(toy_cache, tmp_path):
    common = dict(cache=toy_cache, stage="scorer", batch=4, workers=0, ckpt_every=2, progress=False)
    whole = train(TrainConfig(out=str(tmp_path / "whole"), steps=4, **common))
    train(TrainConfig(out=str(tmp_path / "split"), steps=2, **common))  # stops after 2 steps
    assert read_checkpoint(tmp_path / "split" / "checkpoint.pt")["done"] == {"scorer": 2}
    resumed = train(TrainConfig(out=str(tmp_path / "split"), steps=4, resume=True, **common))
    a, b = _state(tmp_path / "whole" / "model.pt"), _state(tmp_path / "split" / "model.pt")
    assert a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a)
    assert resumed["param_sum"] == whole["param_sum"]
    lines = [json.loads(l) for l in (tmp_path / "split" / "metrics.jsonl").read_text().splitlines()]
    assert [l["step"] for l in lines] == [1, 2, 3, 4] and all(l["stage"] == "scorer" for l in lines)
    model, meta = load_model(tmp_path / "whole" / "model.pt")
    assert meta["done"] == {"scorer": 4} and not model.training
    again = train(TrainConfig(out=str(tmp_path / "split"), steps=4, resume=True, **common))
    assert again["stages"] == {}  # nothing left to do


def test_ddp_two_cpu_processes_on_gloo(toy_cache, tmp_path):
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    env = {**os.environ, "OMP_NUM_THREADS": "1", "PYTHONPATH": str(ROOT)}
    cmd = [sys.executable, "-m", "torch.distributed.run", "--nproc_per_node", "2", "--master_addr", "127.0.0.1",
           "--master_port", str(port), "-m", "riskworld_model.cli", "train", "--cache", toy_cache, "--stage", "scorer",
           "--steps", "3", "--batch", "4", "--workers", "0", "--out", str(tmp_path / "ddp"), "--no-progress"]
    out = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=240)
    assert out.returncode == 0, out.stderr[-2000:]
    summaries = [json.loads(l) for l in out.stdout.splitlines() if l.startswith("{")]
    assert sorted(s["rank"] for s in summaries) == [0, 1]
    assert summaries[0]["param_sum"] == summaries[1]["param_sum"]  # gradients were all-reduced
    lines = (tmp_path / "ddp" / "metrics.jsonl").read_text().splitlines()
    assert len(lines) == 3  # rank 0 logs
    model, meta = load_model(tmp_path / "ddp" / "model.pt")
    assert meta["done"] == {"scorer": 3}
