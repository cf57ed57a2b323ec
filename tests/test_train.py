"""Staged training: every stage's loss falls on a fixed batch, each stage trains exactly the
parameters of its row in the stage table, nothing CSR reads trains after the scorer stage, a
resumed run equals an uninterrupted one, DDP under torchrun keeps the ranks in step."""

from __future__ import annotations

import json
import os
import socket
import subprocess
import sys

import numpy as np
import pytest
import torch
from conftest import ROOT

from riskprep.store.reader import RiskCache
from riskprep.versions import CONTENT_VERSION, EXTRACTOR_VERSION
from riskworld_model.checkpoint import load_model, read_checkpoint
from riskworld_model.config import RiskWorldConfig
from riskworld_model.data import RiskCacheDataset, collate
from riskworld_model.model import RiskWorld
from riskworld_model.stages import INPUTS, PRI_BCE_EVOLUTION, STAGES, stage_table
from riskworld_model.train import (
    PRECISION_TOLERANCE,
    StepBatches,
    TrainConfig,
    as_float32,
    autocast,
    holdout_scenes,
    train,
)


def _fixed_batch(cache, stage, n=8):
    ds = RiskCacheDataset(cache, fields=INPUTS + stage.reads, split="train")
    return collate([ds[i] for i in range(n)]).to("cpu").data


def _model(cache) -> RiskWorld:
    torch.manual_seed(0)
    return RiskWorld(RiskWorldConfig.from_spec(RiskCache(cache).spec, "tiny"))


@pytest.mark.parametrize(
    "stage", [*STAGES.values(), PRI_BCE_EVOLUTION], ids=[*STAGES, "evolution_pri_bce"]
)
def test_each_stage_lowers_its_loss_and_trains_exactly_its_row(stage, toy_cache):
    model = _model(toy_cache)
    model.set_trainable(stage.prefixes(model))
    before = {k: v.detach().clone() for k, v in model.named_parameters()}
    optimizer = torch.optim.AdamW([p for p in model.parameters() if p.requires_grad], lr=3e-3)
    batch = _fixed_batch(toy_cache, stage)
    losses = []
    for _ in range(6):
        loss, parts = stage.loss(model(batch, until=stage.until), batch, model.config)
        optimizer.zero_grad()
        loss.backward()
        optimizer.step()
        losses.append(float(loss.detach()))
        assert all(np.isfinite(v) for v in parts.values())
    assert losses[-1] < losses[0], losses
    changed = {n for n, p in model.named_parameters() if not torch.equal(p.detach(), before[n])}
    listed = {n for n, _ in model.named_parameters() if n.startswith(stage.prefixes(model))}
    # no frozen parameter moved, no listed one was left without a gradient
    assert listed and changed == listed


def test_nothing_csr_reads_trains_after_the_scorer_stage(toy_cache, tmp_path):
    model = _model(toy_cache)
    batch = _fixed_batch(toy_cache, STAGES["scorer"])
    with torch.no_grad():
        before = model(batch, until="scores")["csr_logits"]
    # what CSR reads, by value (its gradient stops at the BCS embedding and the current state):
    # the parameters of every top-level module whose perturbation moves c^C
    reads = set()
    for module, _ in model.named_children():
        params = [(n, p) for n, p in model.named_parameters() if n.startswith(f"{module}.")]
        saved = [p.detach().clone() for _, p in params]
        with torch.no_grad():
            for _, p in params:
                p.add_(0.1 * torch.randn_like(p))
            moved = not torch.equal(model(batch, until="scores")["csr_logits"], before)
            for (_, p), old in zip(params, saved, strict=True):
                p.copy_(old)
        reads |= {n for n, _ in params} if moved else set()
    modules = {n.split(".")[0] for n in reads}
    # CSR reads the BCS embedding, the predicted O_0 and S_0 and the shared evidence E^C (fusion
    # is the identity without visual features)
    assert modules == {"risk_expert", "current", "bcs", "csr", "evidence"}, modules
    order = list(STAGES)
    for pri_bce in (False, True):
        table = stage_table(pri_bce)
        up_to = tuple(
            p for s in order[: order.index("scorer") + 1] for p in table[s].prefixes(model)
        )
        assert all(n.startswith(up_to) for n in reads)
        for later in order[order.index("scorer") + 1 :]:
            assert not [n for n in reads if n.startswith(table[later].prefixes(model))], later
    # the same, end to end through train(): CSR's parameters after the scorer stage are those of
    # model.pt
    common = dict(
        cache=toy_cache,
        out=str(tmp_path / "run"),
        steps=1,
        batch=4,
        workers=0,
        progress=False,
        resume=True,
        pri_bce=True,
    )
    for stage in order[: order.index("scorer") + 1]:
        train(TrainConfig(stage=stage, **common))
    scored = read_checkpoint(tmp_path / "run" / "model.pt")["model"]
    train(TrainConfig(**common))  # the remaining stages
    final = read_checkpoint(tmp_path / "run" / "model.pt")
    assert final["done"] == {s: 1 for s in order}
    assert all(torch.equal(final["model"][n], scored[n]) for n in reads)
    # later stages did train
    assert not all(torch.equal(final["model"][n], scored[n]) for n in final["model"])


def test_batches_do_not_depend_on_ranks_or_interruptions():
    pool = np.arange(50)
    whole = list(StepBatches(pool, 8, seed=3, stage=1, start=0, stop=6, rank=0, world=1))
    split = [list(StepBatches(pool, 8, 3, 1, 0, 6, r, 2)) for r in (0, 1)]
    for step in range(6):
        assert sorted(split[0][step] + split[1][step]) == sorted(whole[step])
    assert list(StepBatches(pool, 8, 3, 1, 4, 6, 0, 1)) == whole[4:]
    weights = np.r_[np.full(5, 0.5 / 5), np.full(45, 0.5 / 45)]  # the first 5 samples are events
    drawn = np.concatenate(list(StepBatches(pool, 16, 0, 3, 0, 200, 0, 1, weights)))
    assert 0.45 < np.mean(drawn < 5) < 0.55  # event-balanced: half of the batch in expectation
    odd = np.arange(1, 50, 2)  # a pool draws from its members only, by the same generator
    assert list(StepBatches(odd, 8, 3, 1, 0, 6, 0, 1))[2] == [
        int(odd[i]) for i in np.random.default_rng([3, 1, 2]).choice(25, 8, replace=False)
    ]


def test_holdout_scenes_every_kth_in_order_of_appearance():
    # appearance: s3 s1 s7 s2 s9
    scenes = np.array(["s3", "s3", "s1", "s1", "s1", "s7", "s2", "s2", "s9"])
    np.testing.assert_array_equal(holdout_scenes(scenes, 2), [1, 1, 0, 0, 0, 1, 0, 0, 1])
    np.testing.assert_array_equal(holdout_scenes(scenes, 3), [1, 1, 0, 0, 0, 0, 1, 1, 0])
    assert not holdout_scenes(scenes, 0).any()
    with pytest.raises(ValueError, match="holdout_every"):
        holdout_scenes(scenes, -1)


def test_with_a_holdout_only_calibration_sees_the_held_out_scenes(toy_cache, tmp_path, monkeypatch):
    import riskworld_model.train as train_module

    calls: list[set] = []  # the scenes of the batches each stage draws, in stage order
    cache = RiskCache(toy_cache)
    original = train_module.DataLoader

    def recording(dataset, batch_sampler, **kwargs):
        calls.append({cache.columns["scene"][dataset.rows[i]] for b in batch_sampler for i in b})
        return original(dataset, batch_sampler=batch_sampler, **kwargs)

    monkeypatch.setattr(train_module, "DataLoader", recording)
    # train scenes in order: train-0 (held out), train-1, train-2
    train(
        TrainConfig(
            cache=toy_cache,
            out=str(tmp_path / "run"),
            steps=1,
            batch=4,
            workers=0,
            progress=False,
            holdout_every=3,
        )
    )
    seen = dict(zip(STAGES, calls, strict=True))
    assert seen["calibration"] == {"scene-train-0"}
    for stage in ("expert", "scorer", "evolution"):
        assert seen[stage] <= {"scene-train-1", "scene-train-2"}, stage


def _state(path):
    return read_checkpoint(path)["model"]


@pytest.mark.parametrize("stage", list(STAGES.values()), ids=list(STAGES))
def test_bf16_autocast_changes_each_stage_loss_within_the_stated_tolerance(stage, toy_cache):
    model = _model(toy_cache)
    model.set_trainable(stage.prefixes(model))
    batch = _fixed_batch(toy_cache, stage)
    device = torch.device("cpu")
    losses, grads = {}, {}
    for precision in ("fp32", "bf16"):
        model.zero_grad(set_to_none=True)
        with autocast(device, precision):
            out = model(batch, until=stage.until)
        loss, _ = stage.loss(as_float32(out), batch, model.config)
        loss.backward()
        losses[precision] = float(loss.detach())
        grads[precision] = torch.cat(
            [p.grad.flatten() for p in model.parameters() if p.grad is not None]
        )
        assert loss.dtype == torch.float32
    # autocast is active (bf16 rounding moves the loss) and within the tolerance
    assert losses["bf16"] != losses["fp32"]
    assert abs(losses["bf16"] - losses["fp32"]) <= PRECISION_TOLERANCE * abs(losses["fp32"])
    cosine = torch.nn.functional.cosine_similarity(grads["bf16"], grads["fp32"], dim=0)
    assert cosine > 0.95, float(cosine)
    assert all(p.dtype == torch.float32 for p in model.parameters())


def test_a_bf16_run_trains_every_stage_and_logs_its_precision(toy_cache, tmp_path):
    common = dict(cache=toy_cache, batch=4, workers=0, steps=3, progress=False)
    run = train(TrainConfig(out=str(tmp_path / "bf16"), precision="bf16", **common))
    assert list(run["stages"]) == list(STAGES)
    assert all(np.isfinite(r["last_loss"]) for r in run["stages"].values())
    _, meta = load_model(tmp_path / "bf16" / "model.pt")
    assert meta["train"]["precision"] == "bf16"
    with pytest.raises(Exception, match="--precision must be one of fp32, bf16"):
        train(TrainConfig(out=str(tmp_path / "x"), precision="fp16", **common))


def test_resume_continues_the_same_run(toy_cache, tmp_path):
    common = dict(cache=toy_cache, stage="scorer", batch=4, workers=0, ckpt_every=2, progress=False)
    whole = train(TrainConfig(out=str(tmp_path / "whole"), steps=4, **common))
    train(TrainConfig(out=str(tmp_path / "split"), steps=2, **common))  # stops after 2 steps
    assert read_checkpoint(tmp_path / "split" / "checkpoint.pt")["done"] == {"scorer": 2}
    resumed = train(TrainConfig(out=str(tmp_path / "split"), steps=4, resume=True, **common))
    a, b = _state(tmp_path / "whole" / "model.pt"), _state(tmp_path / "split" / "model.pt")
    assert a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a)
    assert resumed["param_sum"] == whole["param_sum"]
    lines = [json.loads(x) for x in (tmp_path / "split" / "metrics.jsonl").read_text().splitlines()]
    assert [r["step"] for r in lines] == [1, 2, 3, 4] and all(r["stage"] == "scorer" for r in lines)
    model, meta = load_model(tmp_path / "whole" / "model.pt")
    assert meta["done"] == {"scorer": 4} and not model.training
    # the checkpoint names the cache it trained on, content version included
    cache = RiskCache(toy_cache)
    assert meta["cache"] == {
        "manifest_hash12": cache.manifest["hash12"],
        "codebook": cache.manifest["codebook"]["hash"],
        "content_version": CONTENT_VERSION,
        "extractor_version": EXTRACTOR_VERSION,
    }
    again = train(TrainConfig(out=str(tmp_path / "split"), steps=4, resume=True, **common))
    assert again["stages"] == {}  # nothing left to do


@pytest.mark.ddp
@pytest.mark.parametrize("visual", ["none", "camera"])
def test_ddp_two_cpu_processes_on_gloo(visual, request, tmp_path):
    if visual == "camera":  # the camera model: images from the synthetic town's dataroot
        root, cache = request.getfixturevalue("camera_cache")
        extra = ["--visual", "camera", "--camera-root", str(root), "--camera-size", "192x64"]
    else:
        cache, extra = request.getfixturevalue("toy_cache"), []
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    env = {**os.environ, "OMP_NUM_THREADS": "1", "PYTHONPATH": str(ROOT)}
    cmd = [
        sys.executable,
        "-m",
        "torch.distributed.run",
        "--nproc_per_node",
        "2",
        "--master_addr",
        "127.0.0.1",
        "--master_port",
        str(port),
        "-m",
        "riskworld_model.cli",
        "train",
        "--cache",
        cache,
        "--stage",
        "scorer",
        "--steps",
        "3",
        "--batch",
        "4",
        "--workers",
        "0",
        "--out",
        str(tmp_path / "ddp"),
        "--no-progress",
        *extra,
    ]
    out = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=240)
    assert out.returncode == 0, out.stderr[-2000:]
    summaries = [json.loads(x) for x in out.stdout.splitlines() if x.startswith("{")]
    assert sorted(s["rank"] for s in summaries) == [0, 1]
    assert summaries[0]["param_sum"] == summaries[1]["param_sum"]  # gradients were all-reduced
    lines = (tmp_path / "ddp" / "metrics.jsonl").read_text().splitlines()
    assert len(lines) == 3  # rank 0 logs
    model, meta = load_model(tmp_path / "ddp" / "model.pt")
    assert meta["done"] == {"scorer": 3}
