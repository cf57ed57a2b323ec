"""The data sources of the benchmark scripts (pipelines/bench_common.py): --source / --dataroot /
--version, the real source's canonical logs in the work folder, and the lines naming their source
(bench_cameras.py's skipped lines on a dataroot without camera images)."""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PIPELINES = ROOT / "pipelines"


@pytest.fixture
def bench_common(monkeypatch):
    """pipelines/ on sys.path, as when its scripts run (it is not a package)."""
    monkeypatch.syspath_prepend(str(PIPELINES))
    import bench_common

    return bench_common


def _parser(bench_common) -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="bench_x")
    bench_common.add_source_options(p)
    return p


def test_source_options_default_to_both_and_the_fixture(bench_common):
    p = _parser(bench_common)
    args = p.parse_args([])
    assert args.source == "both" and args.version == "v1.0-mini"
    assert args.dataroot == ROOT / "tests" / "data" / "nuscenes_mini_real"
    assert bench_common.chosen_sources(p, args) == ("synthetic", "real")
    assert bench_common.chosen_sources(p, p.parse_args(["--source", "real"])) == ("real",)
    # the synthetic source alone does not look at --dataroot
    args = p.parse_args(["--source", "synthetic", "--dataroot", "/no/such/folder"])
    assert bench_common.chosen_sources(p, args) == ("synthetic",)


def test_bad_dataroot_is_a_usage_error(bench_common, tmp_path, capsys):
    p = _parser(bench_common)
    with pytest.raises(SystemExit) as done:
        bench_common.chosen_sources(p, p.parse_args(["--dataroot", str(tmp_path)]))
    err = capsys.readouterr().err
    assert done.value.code == 2
    assert f"--dataroot {tmp_path} --version v1.0-mini: not a nuScenes dataroot" in err
    assert "version folder not found" in err

    from riskprep.sources.nuscenes import REQUIRED_TABLES

    (tmp_path / "v1.0-mini").mkdir()
    for table in REQUIRED_TABLES:
        (tmp_path / "v1.0-mini" / f"{table}.json").write_text("[]")
    with pytest.raises(SystemExit):
        bench_common.chosen_sources(p, p.parse_args(["--dataroot", str(tmp_path)]))
    assert "no maps/expansion folder" in capsys.readouterr().err

    # a script says so before any work
    script = PIPELINES / "bench_labels.py"
    done = subprocess.run(
        [sys.executable, str(script), "--source", "real", "--dataroot", str(tmp_path / "x")],
        capture_output=True,
        text=True,
    )
    assert done.returncode == 2 and "bench_labels.py: error: --dataroot" in done.stderr


def test_real_source_logs_in_the_work_folder_are_reused(bench_common, real_mini, tmp_path):
    p = _parser(bench_common)
    args = p.parse_args(["--source", "real", "--dataroot", str(real_mini)])
    names = bench_common.chosen_sources(p, args)

    # the parser has no town options: making the synthetic town would fail
    [(name, data)] = list(bench_common.data_sources(args, names, tmp_path))
    assert name == "real" and isinstance(data, bench_common.RealData)
    assert data.fields == {
        "source": "real",
        "dataroot": real_mini.resolve().name,
        "version": "v1.0-mini",
    }
    assert data.logs.parent == tmp_path / bench_common.REAL_LOGS

    from riskprep.sources import open_logs

    logs = open_logs(data.logs)
    samples = json.loads((real_mini / "v1.0-mini" / "sample.json").read_text())
    assert len(logs.sample_tokens) == len(samples)
    assert logs.meta["dataroot"] == str(real_mini.resolve())
    stamp = (data.logs / "logs.json").stat().st_mtime_ns
    # reused (the same dataroot and version), extracted afresh when not reusing
    assert bench_common.extract_logs(data, reuse=True) == (None, 0.0)
    assert (data.logs / "logs.json").stat().st_mtime_ns == stamp
    summary, seconds = bench_common.extract_logs(data)
    assert summary.counts["samples"] == len(samples) and seconds > 0
    # the synthetic town's lines name their source too
    assert bench_common.Town(tmp_path, "v", tmp_path, 0.0, None).fields == {"source": "synthetic"}


def test_bench_cameras_real_source_lines_say_why_skipped(real_mini, tmp_path):
    done = subprocess.run(
        [
            sys.executable,
            str(PIPELINES / "bench_cameras.py"),
            "--source",
            "real",
            "--dataroot",
            str(real_mini),
            "--workdir",
            str(tmp_path),
        ],
        capture_output=True,
        text=True,
    )
    assert done.returncode == 0, done.stderr
    lines = [json.loads(line) for line in done.stdout.splitlines()]
    assert [line["bench"] for line in lines] == ["camera_render", "camera_cache", "camera_loader"]
    for line in lines:
        assert line["source"] == "real" and line["version"] == "v1.0-mini"
        assert line["dataroot"] == real_mini.resolve().name and line["skipped"]
    # the fixture has no camera sensor, so its tables name no camera keyframe
    sensors = json.loads((real_mini / "v1.0-mini" / "sensor.json").read_text())
    assert all(s["modality"] != "camera" for s in sensors)
    assert "no camera images" in lines[1]["skipped"] and lines[1]["skipped"] == lines[2]["skipped"]
