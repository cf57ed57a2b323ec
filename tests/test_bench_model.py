"""The `riskworld bench` subcommand and pipelines/bench_model.py (a short run on CPU)."""

from __future__ import annotations

import json
import runpy
import sys
from pathlib import Path

import pytest

from riskprep.spec import load_spec
from riskworld_model.cli import main
from riskworld_model.config import RiskWorldConfig
from riskworld_model.model import RiskWorld, parameter_counts

ROOT = Path(__file__).resolve().parents[1]
MINI = ROOT / "cache_specs" / "mini.toml"


@pytest.mark.slow
def test_bench_json_lines(capsys):
    rc = main(
        [
            "bench",
            "--spec",
            str(MINI),
            "--iters",
            "1",
            "--warmup",
            "0",
            "--ks",
            "1,3",
            "--precisions",
            "fp32,bf16",
        ]
    )
    assert rc == 0
    lines = [json.loads(line) for line in capsys.readouterr().out.splitlines()]
    params = {(d["size"], d["module"]): d["params"] for d in lines if d["bench"] == "model_params"}
    net = RiskWorld(RiskWorldConfig.from_spec(load_spec(MINI), "tiny"))
    tiny = parameter_counts(net)
    assert {m: params[("tiny", m)] for m in tiny} == tiny
    # against torch's own count: every parameter belongs to exactly one listed module
    assert params[("tiny", "total")] == sum(p.numel() for p in net.parameters())
    assert params[("tiny", "total")] == sum(
        v for (size, m), v in params.items() if size == "tiny" and m != "total"
    )
    assert params[("paper", "total")] > 10 * tiny["total"]
    latency = [d for d in lines if d["bench"] == "model_latency"]
    assert sorted((d["precision"], d["K"]) for d in latency) == [
        ("bf16", 1),
        ("bf16", 3),
        ("fp32", 1),
        ("fp32", 3),
    ]
    assert all(
        d["forward_ms"] > 0 and d["world_ms"] > 0 and d["device"] == "cpu" and d["device_name"]
        for d in latency
    )
    scaling = [d for d in lines if d["bench"] == "model_k_scaling"]
    assert len(scaling) == 2 and all(d["K"] == [1, 3] and d["target"] == 1.05 for d in scaling)
    assert all(
        s["forward_ratio"]
        == pytest.approx(
            next(
                d["forward_ms"] for d in latency if d["precision"] == s["precision"] and d["K"] == 3
            )
            / next(
                d["forward_ms"] for d in latency if d["precision"] == s["precision"] and d["K"] == 1
            ),
            rel=1e-2,
        )
        for s in scaling
    )
    assert all(s["ok"] == (s["forward_ratio"] <= s["target"]) for s in scaling)


def test_bench_help_and_errors(capsys):
    with pytest.raises(SystemExit) as exc:
        main(["bench", "--help"])
    assert exc.value.code == 0 and "--device" in capsys.readouterr().out
    with pytest.raises(SystemExit):
        main(["bench", "--ks", "0,2"])
    assert (
        main(
            [
                "bench",
                "--spec",
                str(MINI),
                "--precisions",
                "fp8",
                "--iters",
                "1",
                "--warmup",
                "0",
                "--ks",
                "1",
            ]
        )
        == 1
    )


def test_pipeline_script_help(monkeypatch, capsys):
    script = ROOT / "pipelines" / "bench_model.py"
    monkeypatch.setattr(sys, "argv", [str(script), "--help"])
    monkeypatch.setattr(sys, "path", list(sys.path))  # the script prepends the repository
    with pytest.raises(SystemExit) as done:  # as `python pipelines/bench_model.py --help`
        runpy.run_path(str(script), run_name="__main__")
    assert done.value.code == 0 and "candidate" in capsys.readouterr().out


@pytest.mark.slow
def test_bench_frontend_counts_the_camera_encoder_and_times_images_to_selection(capsys):
    from riskworld_model.camera import parameter_counts as camera_counts

    rc = main(
        ["bench", "--spec", str(MINI), "--frontend", "--iters", "1", "--warmup", "0"]
        + ["--precisions", "fp32", "--size", "tiny"]
    )
    assert rc == 0
    lines = [json.loads(line) for line in capsys.readouterr().out.splitlines()]
    params = {(d["size"], d["module"]): d["params"] for d in lines if d["bench"] == "model_params"}
    net = RiskWorld(RiskWorldConfig.from_spec(load_spec(MINI), "tiny", visual="camera"))
    assert params[("tiny", "total")] == sum(p.numel() for p in net.parameters())
    assert params[("tiny", "camera")] == sum(camera_counts(net.camera).values())
    # torchvision's published totals less the classifier
    assert params[("tiny", "camera.backbone")] == 11_689_512 - 513_000
    assert params[("paper", "camera.backbone")] == 25_557_032 - 2_049_000
    (fps,) = [d for d in lines if d["bench"] == "model_fps"]
    assert fps["frontend"] and fps["camera_size"] == [352, 128] and fps["K"] == 12
    assert fps["fps"] == pytest.approx(1e3 / fps["forward_ms"], rel=1e-2)
    assert not [d for d in lines if d["bench"] == "model_k_scaling"]  # without the frontend only
