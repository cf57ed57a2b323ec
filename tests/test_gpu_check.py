"""`riskworld gpu-check` on a CPU (its tiny plan): every figure it promises is there, and each is
what its inputs say (rates recomputed from wall times and the run's metrics.jsonl, ratios from the
latencies, the loader verdict from the two rates)."""

from __future__ import annotations

import json
import statistics

import pytest

from riskworld_model.bench import SCALING_KS
from riskworld_model.gpu_check import PLANS, WARM_STEPS
from riskworld_model.stages import STAGES
from riskworld_model.train import PRECISIONS


@pytest.mark.slow
def test_gpu_check_on_cpu_writes_every_figure_consistently(tmp_path, capsys):
    from riskworld_model.cli import main

    out = tmp_path / "check"
    capsys.readouterr()
    assert main(["gpu-check", "--out", str(out), "--device", "cpu"]) == 0
    printed = [json.loads(x) for x in capsys.readouterr().out.splitlines()]
    assert printed == [json.loads(x) for x in (out / "gpu.jsonl").read_text().splitlines()]
    by = {}
    for line in printed:
        by.setdefault(line["bench"], []).append(line)
    plan = PLANS["cpu"]
    machine = by["gpu_check_machine"][0]
    assert machine["device"] == "cpu" and machine["plan"]["size"] == plan.size == "tiny"

    latency = {
        (x["precision"], x["K"]): x["forward_ms"] for x in by["model_latency"] if not x["frontend"]
    }
    assert set(latency) == {(p, k) for p in PRECISIONS for k in SCALING_KS}
    for scaling in by["model_k_scaling"]:
        p = scaling["precision"]
        ratio = latency[(p, max(SCALING_KS))] / latency[(p, min(SCALING_KS))]
        assert scaling["forward_ratio"] == pytest.approx(ratio, rel=1e-3)
    for fps in by["model_fps"]:
        assert fps["frontend"] and fps["fps"] == pytest.approx(1e3 / fps["forward_ms"], rel=1e-3)
    assert {x["size"] for x in by["model_params"]} >= {"tiny", "paper"}
    assert any(x["module"] == "camera.backbone" for x in by["model_params"])

    trains = by["gpu_check_train"]
    assert [(x["precision"], x["stage"]) for x in trains] == [
        (p, s) for p in PRECISIONS for s in STAGES
    ]
    for x in trains:
        assert x["samples_per_s"] == pytest.approx(x["steps"] * x["batch"] / x["wall_s"], rel=1e-2)
        lines = [
            json.loads(r)
            for r in (out / f"train-{x['precision']}" / "metrics.jsonl").read_text().splitlines()
        ]
        steps = [r["seconds"] for r in lines if r["stage"] == x["stage"]]
        assert len(steps) == plan.steps  # each stage ran its steps once
        median = statistics.median(steps[WARM_STEPS:])
        assert x["steady_samples_per_s"] == pytest.approx(x["batch"] / median, rel=1e-2)
        assert x["peak_memory_mb"] > 0
    loader = by["gpu_check_loader"][0]
    fastest = max(x["steady_samples_per_s"] for x in trains)
    assert loader["fastest_steady_train_samples_per_s"] == fastest
    assert loader["loader_bound"] == (loader["samples_per_s"] < fastest)
    assert loader["samples"] >= plan.loader_batches * plan.batch
    ddp = by["gpu_check_ddp"][0]
    assert ddp["backend"] == "gloo" and ddp["world_size"] == 1 and ddp["ok"] is True
