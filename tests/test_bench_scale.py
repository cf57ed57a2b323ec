"""The scale benchmark's own arithmetic and measurement: the log-log growth slopes by hand, and
the peak-memory watcher against a child process that holds a known amount of memory."""

from __future__ import annotations

import math
import sys

import pytest


@pytest.fixture
def bench_scale(monkeypatch):
    from conftest import ROOT

    monkeypatch.syspath_prepend(str(ROOT / "pipelines"))
    import bench_scale

    return bench_scale


def test_growth_slopes_are_the_log_log_slope_between_the_ends(bench_scale):
    base = dict.fromkeys(bench_scale.COSTS, 1.0)
    small = {**base, "samples": 100, "build_s": 10.0, "cache_bytes": 1e6, "worker_peak_rss_mb": 300}
    middle = {**small, "samples": 400}
    large = {**base, "samples": 1000, "build_s": 100.0, "cache_bytes": 1e8}
    large["worker_peak_rss_mb"] = 300
    got = bench_scale.growth([large, small, middle])
    assert got["samples"] == [100, 1000]
    assert got["slopes"]["build_s"] == pytest.approx(1.0)  # 10x the samples, 10x the time
    assert got["slopes"]["cache_bytes"] == pytest.approx(2.0)  # quadratic
    assert got["slopes"]["worker_peak_rss_mb"] == 0.0  # flat
    assert got["slopes"]["synth_s"] == 0.0


def test_watched_reports_the_peak_memory_of_a_child_process(bench_scale):
    code = (
        "b = bytearray(300 * 2**20); b[::4096] = b'x' * len(b[::4096]); import time; time.sleep(1)"
    )
    seconds, peak, children = bench_scale.watched([sys.executable, "-c", code])
    assert seconds >= 1.0
    assert 300 <= peak < 300 + 200  # the 300 MB it touched, plus the interpreter
    assert children == 0.0  # it started none
    assert math.isfinite(seconds)
