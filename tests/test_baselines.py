"""Reference planners (riskprep.baselines): hand-computed kinematics, the metrics of each baseline
on the toy cache and the synthetic town, determinism, the console script."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest

from riskprep.baselines import (
    BASELINES,
    constant_velocity_paths,
    ctrv_paths,
    go_straight_paths,
    run_baselines,
)
from riskprep.errors import InputError
from riskprep.metrics import evaluate_predictions
from riskprep.predictions import read_predictions
from riskprep.store.reader import RiskCache

SPECS = Path(__file__).resolve().parents[1] / "cache_specs"
T = 0.5 * np.arange(1, 7)  # future keyframe times (s)


# ----------------------------------------------------------------------------- hand-built cases


def circle(v: float, omega: float, t: np.ndarray) -> np.ndarray:
    """(len(t), 2) positions on the circle driven at speed v and yaw rate omega through the origin
    at t = 0 heading +y (yaw pi/2, CCW from +x): x' = v cos(pi/2 + omega t) = -v sin(omega t) and
    y' = v sin(pi/2 + omega t) = v cos(omega t) integrate to x = (v / omega) (cos(omega t) - 1),
    y = (v / omega) sin(omega t) (centre (-v / omega, 0): left of the ego for omega > 0)."""
    r = v / omega
    return np.stack([r * (np.cos(omega * t) - 1), r * np.sin(omega * t)], axis=-1)


def history(pos, yaw, t_h: int = 4, dt: float = 0.5) -> np.ndarray:
    """(1, t_h, 6) ego_hist as the cache builds it: poses at -(t_h-1) dt .. 0, cos/sin of the
    heading, velocity = difference to the previous keyframe's pose / dt."""
    t = -dt * np.arange(t_h - 1, -1, -1, dtype=np.float64)
    xy, prev = pos(t), pos(t - dt)
    h = np.column_stack([xy, np.cos(yaw(t)), np.sin(yaw(t)), (xy - prev) / dt])
    return h[None]


def test_straight_drive_at_10_m_s():
    h = history(lambda t: np.stack([0 * t, 10 * t], -1), lambda t: np.full_like(t, math.pi / 2))
    np.testing.assert_allclose(h[0, :, :2], [[0, -15], [0, -10], [0, -5], [0, 0]], atol=1e-12)
    expected = np.stack([np.zeros(6), 10 * T], -1)  # (0, 5 k)
    for f in (go_straight_paths, constant_velocity_paths, ctrv_paths):
        np.testing.assert_allclose(f(h)[0], expected, atol=1e-12)


def test_oblique_velocity_go_straight_keeps_the_speed_along_y():
    # moving along (3, 4) m/s: go_straight drives 5 m/s along +y, constant_velocity keeps (3, 4)
    h = history(lambda t: np.stack([3 * t, 4 * t], -1), lambda t: np.full_like(t, math.atan2(4, 3)))
    np.testing.assert_allclose(go_straight_paths(h)[0], np.stack([0 * T, 5 * T], -1), atol=1e-12)
    np.testing.assert_allclose(
        constant_velocity_paths(h)[0], np.stack([3 * T, 4 * T], -1), atol=1e-12
    )
    np.testing.assert_allclose(ctrv_paths(h)[0], np.stack([3 * T, 4 * T], -1), atol=1e-12)


@pytest.mark.parametrize(
    "v, omega, yaw_offset",
    [
        (8.0, 0.3, 0.0),  # left turn
        (8.0, -0.3, 0.0),  # right turn
        (3.0, 0.9, 0.0),  # tight turn (27 deg per keyframe)
        (8.0, 0.3, 0.2),  # a point that does not move along the heading (lidar sideslip)
    ],
)
def test_ctrv_reproduces_the_circle(v, omega, yaw_offset):
    h = history(lambda t: circle(v, omega, t), lambda t: math.pi / 2 + yaw_offset + omega * t)
    truth = circle(v, omega, T)
    np.testing.assert_allclose(ctrv_paths(h)[0], truth, atol=1e-6)
    # constant_velocity holds the last chord velocity (p(0) - p(-0.5)) / 0.5 and go_straight its
    # length along +y: hand values, both off the circle
    chord = (circle(v, omega, np.zeros(1)) - circle(v, omega, np.array([-0.5])))[0] / 0.5
    np.testing.assert_allclose(constant_velocity_paths(h)[0], chord * T[:, None], atol=1e-12)
    np.testing.assert_allclose(
        go_straight_paths(h)[0], np.stack([0 * T, np.hypot(*chord) * T], -1), atol=1e-12
    )
    assert np.abs(constant_velocity_paths(h)[0] - truth).max() > 0.5
    assert h[0, -1, 0] == 0 and h[0, -1, 1] == 0


def test_ctrv_below_the_yaw_rate_threshold_is_constant_velocity():
    h = history(lambda t: circle(8.0, 5e-4, t), lambda t: math.pi / 2 + 5e-4 * t)
    np.testing.assert_array_equal(ctrv_paths(h), constant_velocity_paths(h))
    # just above the threshold it follows the arc
    h = history(lambda t: circle(8.0, 2e-3, t), lambda t: math.pi / 2 + 2e-3 * t)
    np.testing.assert_allclose(ctrv_paths(h)[0], circle(8.0, 2e-3, T), atol=1e-6)


def test_ctrv_wraps_the_heading_difference():
    # heading crossing +-pi between the last two frames: a small turn, not a 2 pi spin
    v, omega = 6.0, 0.2

    def yaw(t):
        return math.pi + 0.05 + omega * t

    def pos(t):  # the circle rotated so that the heading at t = 0 is pi + 0.05
        p = circle(v, omega, t)
        a = yaw(0.0) - math.pi / 2
        return p @ np.array([[math.cos(a), math.sin(a)], [-math.sin(a), math.cos(a)]])

    h = history(pos, yaw)
    assert np.arctan2(h[0, -1, 3], h[0, -1, 2]) < 0 < np.arctan2(h[0, -2, 3], h[0, -2, 2])
    np.testing.assert_allclose(ctrv_paths(h)[0], pos(T), atol=1e-6)


# ---------------------------------------------------------------------------------- toy cache


@pytest.fixture(scope="module")
def toy_run(toy_cache, tmp_path_factory) -> tuple[dict, Path]:
    out = tmp_path_factory.mktemp("baselines")
    return run_baselines(toy_cache, out, progress=False), out


def _vad(cache: str, file: str, split: str = "val") -> dict:
    return evaluate_predictions(cache, file, "vad", split)


def test_toy_files_cover_the_split_and_gt_scores_zero(toy_cache, toy_run):
    summary, out = toy_run
    cache = RiskCache(toy_cache, fields=("ego_hist",))
    val = set(cache.columns["token"][cache.select(split="val")].tolist())
    assert len(val) == 24 and summary["n_samples"] == 24
    assert sorted(p.name for p in out.iterdir()) == sorted(f"{n}.parquet" for n in BASELINES)
    for name, entry in summary["baselines"].items():
        assert set(read_predictions(entry["file"])) == val, name
        assert entry["n"] == 24
    privileged = {n for n, e in summary["baselines"].items() if e["privileged"]}
    assert privileged == {"gt", "oracle_candidate"}
    r = _vad(toy_cache, summary["baselines"]["gt"]["file"])
    assert r["n_samples"] > 0
    assert all(r["L2"][k] == 0.0 and r["CR"][k] == 0.0 for k in ("1s", "2s", "3s", "avg")), r


def test_toy_oracle_candidate_has_the_lowest_l2(toy_cache, toy_run):
    summary, _ = toy_run
    l2 = {n: _vad(toy_cache, e["file"])["L2"]["avg"] for n, e in summary["baselines"].items()}
    others = {n: v for n, v in l2.items() if n not in ("gt", "oracle_candidate")}
    assert l2["oracle_candidate"] < min(others.values()), l2


def test_toy_ego_mlp_is_deterministic_and_beats_go_straight(toy_cache, toy_run, tmp_path):
    summary, out = toy_run
    again = run_baselines(toy_cache, tmp_path, names=["ego_mlp"], progress=False)
    assert list(again["baselines"]) == ["ego_mlp"]
    assert (tmp_path / "ego_mlp.parquet").read_bytes() == (out / "ego_mlp.parquet").read_bytes()
    mlp = _vad(toy_cache, summary["baselines"]["ego_mlp"]["file"])["L2"]["avg"]
    straight = _vad(toy_cache, summary["baselines"]["go_straight"]["file"])["L2"]["avg"]
    assert mlp < straight, (mlp, straight)
    # another seed: another network; the command flag: a privileged input, said so
    other = run_baselines(toy_cache, tmp_path / "s1", names=["ego_mlp"], seed=1, progress=False)
    assert (tmp_path / "s1" / "ego_mlp.parquet").read_bytes() != (
        out / "ego_mlp.parquet"
    ).read_bytes()
    assert other["baselines"]["ego_mlp"]["privileged"] is False
    cmd = run_baselines(
        toy_cache, tmp_path / "c", names=["ego_mlp"], use_command=True, progress=False
    )
    assert cmd["baselines"]["ego_mlp"]["privileged"] is True
    assert any("command" in i for i in cmd["baselines"]["ego_mlp"]["inputs"])


def test_toy_split_all_and_errors(toy_cache, tmp_path):
    s = run_baselines(toy_cache, tmp_path, split="all", names=["gt", "ctrv"], progress=False)
    assert s["n_samples"] == 84 and len(read_predictions(s["baselines"]["ctrv"]["file"])) == 84
    r = evaluate_predictions(toy_cache, s["baselines"]["gt"]["file"], "vad", None)
    assert r["L2"]["avg"] == 0.0
    with pytest.raises(InputError, match="'nope'.*known: go_straight"):
        run_baselines(toy_cache, tmp_path, names=["ctrv", "nope"])
    with pytest.raises(InputError, match="no samples in split 'test'"):
        run_baselines(toy_cache, tmp_path, split="test")
    with pytest.raises(InputError, match="no samples in train split 'mini_val'"):
        run_baselines(toy_cache, tmp_path, train_split="mini_val", names=["ego_mlp"])


def test_cli_writes_six_files_and_a_json_line(toy_cache, tmp_path, capsys):
    from riskprep.cli import main

    with pytest.raises(SystemExit) as exc:
        main(["baselines", "--help"])
    assert exc.value.code == 0
    assert "--train-split" in capsys.readouterr().out
    assert main(["baselines", "--cache", toy_cache, "--out", str(tmp_path / "d")]) == 0
    captured = capsys.readouterr()
    summary = json.loads(captured.out.strip().splitlines()[-1])
    assert len(list((tmp_path / "d").glob("*.parquet"))) == 6 == len(summary["baselines"])
    assert "baselines: ctrv: 24 samples" in captured.err
    assert main(["baselines", "--cache", toy_cache, "--out", str(tmp_path), "--names", "x"]) == 1
    assert "unknown baseline(s) 'x'" in capsys.readouterr().err


# ----------------------------------------------------------------------------- synthetic town


@pytest.mark.slow
def test_synth_turns_ctrv_beats_go_straight_which_beats_constant_velocity(synth_cache, tmp_path):
    """On the val samples whose GT turns by more than 20 deg over 3 s, CTRV is closest to the GT,
    and going straight is closer than holding the velocity: the last velocity is a pose
    difference, the chord of the last 0.5 s, so in a turn it points outside the turn (behind the
    heading by half the last heading change) and constant velocity drifts further from the arc
    than the heading (+y) does. Where the GT drives straight, the two are nearly equal."""
    summary = run_baselines(synth_cache, tmp_path, progress=False)
    cache = RiskCache(synth_cache)
    rows = cache.select(split="val")
    d = cache.read_rows(rows, ("ego_hist", "ego_fut", "ego_fut_mask"))
    full = d["ego_fut_mask"].all(axis=1).astype(bool)
    yaw_now = np.arctan2(d["ego_hist"][:, -1, 3], d["ego_hist"][:, -1, 2])
    change = (d["ego_fut"][:, 5, 2] - yaw_now + np.pi) % (2 * np.pi) - np.pi
    turning = full & (np.abs(change) > np.radians(20))
    straight = full & (np.abs(change) < np.radians(5))
    assert turning.sum() >= 5 and straight.sum() >= 20, (turning.sum(), straight.sum())
    tokens = cache.columns["token"][rows]

    def l2_avg(name: str, sel: np.ndarray) -> float:
        p = read_predictions(summary["baselines"][name]["file"])
        err = np.linalg.norm(np.stack([p[t] for t in tokens]) - d["ego_fut"][..., :2], axis=-1)
        return float(np.mean([err[sel, :k].mean() for k in (2, 4, 6)]))

    turn = {n: l2_avg(n, turning) for n in ("go_straight", "constant_velocity", "ctrv")}
    assert turn["ctrv"] < turn["go_straight"] < turn["constant_velocity"], turn
    # the chord explanation: where the ego is already turning (heading change > 2 deg over the
    # last 0.5 s), constant velocity ends up on the outside of the turn: x of the heading
    # change's sign (a left turn has a positive change and the GT a negative x)
    last = d["ego_hist"][:, -2:]
    recent = np.arctan2(last[:, 1, 3], last[:, 1, 2]) - np.arctan2(last[:, 0, 3], last[:, 0, 2])
    inside = turning & (np.abs(recent) > np.radians(2))
    cv = read_predictions(summary["baselines"]["constant_velocity"]["file"])
    x_end = np.array([cv[t][5, 0] for t in tokens[inside]])
    assert inside.sum() >= 3 and np.all(np.sign(x_end) == np.sign(change[inside])), x_end
    assert abs(l2_avg("go_straight", straight) - l2_avg("constant_velocity", straight)) < 0.1
    # the vad metrics of every baseline: gt zero, oracle below all others, ego_mlp below go_straight
    r = {
        n: evaluate_predictions(synth_cache, e["file"], "vad")
        for n, e in summary["baselines"].items()
    }
    assert r["gt"]["L2"]["avg"] == 0.0 and r["gt"]["CR"]["avg"] == 0.0
    l2 = {n: v["L2"]["avg"] for n, v in r.items()}
    assert l2["oracle_candidate"] < min(
        v for n, v in l2.items() if n not in ("gt", "oracle_candidate")
    )
    assert l2["ego_mlp"] < l2["go_straight"], l2
