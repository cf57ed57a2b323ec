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


def test_source_options_default_to_both_and_the_reference_dataroot(bench_common, monkeypatch):
    from reference_data import NUSCENES_MINI

    p = _parser(bench_common)
    args = p.parse_args([])
    assert args.source == "both" and args.version == "v1.0-mini"
    assert args.dataroot == NUSCENES_MINI.find() == bench_common.REAL_DATAROOT
    # the synthetic source alone does not look at --dataroot
    args = p.parse_args(["--source", "synthetic", "--dataroot", "/no/such/folder"])
    assert bench_common.chosen_sources(p, args) == ("synthetic",)
    # where the environment names a copy, it is the default
    monkeypatch.setenv(NUSCENES_MINI.env, "/some/mini")
    assert NUSCENES_MINI.find() == Path("/some/mini")


def test_without_a_real_dataroot_both_skips_it_and_real_is_a_usage_error(bench_common, capsys):
    from reference_data import NUSCENES_MINI

    p = _parser(bench_common)
    args = p.parse_args([])
    args.dataroot = None  # none given, none found
    capsys.readouterr()
    assert bench_common.chosen_sources(p, args) == ("synthetic",)
    [line] = [json.loads(t) for t in capsys.readouterr().out.splitlines()]
    assert line == {"bench": "bench_x", "source": "real", "skipped": NUSCENES_MINI.missing}
    assert NUSCENES_MINI.env in line["skipped"] and "shared/data" in line["skipped"]
    args.source = "real"
    with pytest.raises(SystemExit) as done:
        bench_common.chosen_sources(p, args)
    assert done.value.code == 2 and NUSCENES_MINI.missing in capsys.readouterr().err


def test_a_real_dataroot_is_chosen_with_both(bench_common, real_mini):
    p = _parser(bench_common)
    args = p.parse_args(["--dataroot", str(real_mini)])
    assert bench_common.chosen_sources(p, args) == ("synthetic", "real")
    args = p.parse_args(["--source", "real", "--dataroot", str(real_mini)])
    assert bench_common.chosen_sources(p, args) == ("real",)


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
        assert line["dataroot"] == real_mini.resolve().name
    assert "recorded, not rendered" in lines[0]["skipped"]
    # the camera keyframe images the dataroot's tables name, and how many of them are absent
    table = {t: json.loads((real_mini / "v1.0-mini" / f"{t}.json").read_text()) for t in TABLES}
    cameras = {s["token"] for s in table["sensor"] if s["modality"] == "camera"}
    calibrations = {c["token"] for c in table["calibrated_sensor"] if c["sensor_token"] in cameras}
    files = [
        sd["filename"]
        for sd in table["sample_data"]
        if sd["is_key_frame"] and sd["calibrated_sensor_token"] in calibrations
    ]
    absent = sum(not (real_mini / f).is_file() for f in files)
    if not files:  # the reference dataroot: no camera sensor at all
        assert "no camera images" in lines[1]["skipped"]
    elif absent:  # a metadata-only download
        assert lines[1]["skipped"] == (
            f"camera images missing: {absent} of the {len(files)} files its tables name"
        )
    else:  # a download with its images: the cache and loader are timed
        assert "skipped" not in lines[1] and "skipped" not in lines[2]
    assert lines[1].get("skipped") == lines[2].get("skipped")


TABLES = ("sensor", "calibrated_sensor", "sample_data")
