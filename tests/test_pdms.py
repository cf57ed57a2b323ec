"""The NAVSIM-style PDM score (`riskprep.metrics.pdms`) on hand-made scenes: one ego, a few boxes
and a road strip, each expected value worked out by hand from the definitions; then its sanity on
the synthetic town and the real reference mini dataroot, and its errors.

Planning frame: x to the right, y forward; the ego's rectangle is 4.084 x 1.85 m, its centre
0.5 m ahead of the waypoint, so its front edge is 2.542 m ahead of it."""

from __future__ import annotations

import math

import numpy as np
import pytest
import shapely

from riskprep.metrics import PredictionError, agent_tracks, ego_motion, evaluate_many
from riskprep.metrics.pdms import (
    PdmsSet,
    comfortable,
    corners,
    footprints,
    load_pdms_set,
    rectangles_meet,
    reference_progress,
    sample_pdms,
)
from riskprep.store.reader import RiskCache

T = 0.5 * np.arange(1, 7)
FRONT = 0.5 + 4.084 / 2  # the ego's front edge ahead of the waypoint, m
GRID = (-20.0, 60.0, 0.5)  # x_min, y_max, resolution: x -20 .. 20, y -20 .. 60
VEHICLE, STATIC = 0.0, 0.5  # NC of an at-fault contact by class group


def _history(v: float) -> np.ndarray:
    """``ego_hist`` of an ego driving along +y at ``v`` m/s up to the origin."""
    t = 0.5 * np.arange(-3, 1)
    n = len(t)
    return np.stack([np.zeros(n), v * t, np.zeros(n), np.ones(n), np.zeros(n), np.full(n, v)], -1)


def _path(y, x=None) -> np.ndarray:
    """(6, 2) waypoints at 0.5 .. 3 s of functions of time."""
    return np.stack([np.zeros(6) if x is None else x(T), y(T)], -1)


def _raster(inside) -> np.ndarray:
    """(160, 80) bool raster of ``GRID`` true where ``inside(x, y)`` holds at the cell centre."""
    x_min, y_max, res = GRID
    cols, rows = np.meshgrid(np.arange(80), np.arange(160))
    return inside(x_min + (cols + 0.5) * res, y_max - (rows + 0.5) * res)


ROAD = _raster(lambda x, y: np.abs(x) < 6.0)  # a 12 m road along y
LANE = _raster(lambda x, y: np.abs(x) < 1.75)  # the ego's 3.5 m lane on it


def _set(
    objects=(),
    speed: float = 10.0,
    gt=None,
    drivable=ROAD,
    lanes=LANE,
) -> PdmsSet:
    """One sample. objects: (fault, {keyframe: (x, y, yaw)}, length, width) per box."""
    n = max(len(objects), 1)
    boxes, mask = np.zeros((1, n, 7, 6)), np.zeros((1, n, 7), bool)
    fault = np.full((1, n), np.nan)
    for k, (nc, track, length, width) in enumerate(objects):
        fault[0, k] = nc
        for t, (x, y, yaw) in track.items():
            boxes[0, k, t] = (x, y, yaw, length, width, 1)
            mask[0, k, t] = True
    gt = _path(lambda t: speed * t) if gt is None else gt
    return PdmsSet(
        tokens=np.array(["s0"]),
        full=np.ones(1, bool),
        gt=gt[None],
        oracle=gt[None],
        history=_history(speed)[None],
        past_known=np.ones(1, bool),
        boxes=boxes,
        box_mask=mask,
        fault=fault,
        drivable=None if drivable is None else drivable[None],
        lanes=None if lanes is None else lanes[None],
        dividers=None,
        grid=GRID,
    )


def _still(x: float, y: float, yaw: float = math.pi / 2) -> dict:
    return {t: (x, y, yaw) for t in range(7)}


def _moving(x0: float, y0: float, vx: float, vy: float) -> dict:
    yaw = math.atan2(vy, vx)
    return {t: (x0 + vx * 0.5 * t, y0 + vy * 0.5 * t, yaw) for t in range(7)}


def _score(ps: PdmsSet, plan: np.ndarray) -> dict:
    return sample_pdms(ps, 0, plan, float(reference_progress(ps, np.array([0]))[0]))


CRUISE = _path(lambda t: 10.0 * t)  # 10 m/s straight ahead, as the history


# ------------------------------------------------------------------------------------ geometry


def test_rectangles_meet_agrees_with_shapely():
    rng = np.random.default_rng(0)
    a = np.column_stack(
        [rng.uniform(-3, 3, (4000, 2)), rng.uniform(-4, 4, 4000), rng.uniform(0.5, 5, (4000, 2))]
    )
    b = np.column_stack(
        [rng.uniform(-3, 3, (4000, 2)), rng.uniform(-4, 4, 4000), rng.uniform(0.5, 5, (4000, 2))]
    )
    ours = rectangles_meet(a, b)
    ref = shapely.intersects(shapely.polygons(corners(a)), shapely.polygons(corners(b)))
    assert 0.2 < ours.mean() < 0.8  # both outcomes are exercised
    np.testing.assert_array_equal(ours, ref)


def test_corners_of_a_rectangle_along_y():
    rect = np.array([1.0, 2.0, math.pi / 2, 4.0, 2.0])
    np.testing.assert_allclose(corners(rect), [[0, 4], [2, 4], [2, 0], [0, 0]], atol=1e-12)


def test_agents_are_interpolated_between_keyframes_and_absent_outside_them():
    boxes = np.zeros((1, 7, 5))
    boxes[0, 0] = (0.0, 0.0, math.radians(170), 4, 2)
    boxes[0, 1] = (1.0, 2.0, math.radians(-170), 4, 2)
    mask = np.zeros((1, 7), bool)
    mask[0, :2] = True
    tr = agent_tracks(boxes, mask)
    # 0.2 s is 0.4 of the way: the centre linearly, the yaw the short way across +-180 deg
    np.testing.assert_allclose(tr.boxes[0, 2, :2], [0.4, 0.8])
    assert math.degrees(tr.boxes[0, 2, 2]) == pytest.approx(178.0)
    assert tr.speed[0, 2] == pytest.approx(math.hypot(1, 2) / 0.5)
    np.testing.assert_array_equal(tr.present[0], np.arange(31) <= 5)  # up to keyframe 1 (0.5 s)


def test_ego_footprint_and_motion_of_a_steady_cruise():
    ego = ego_motion(CRUISE, _history(10.0))
    np.testing.assert_allclose(ego.speed, 10.0, atol=1e-9)
    np.testing.assert_allclose(ego.heading, math.pi / 2, atol=1e-9)
    for name in ("lon_accel", "lat_accel", "jerk", "lon_jerk", "yaw_rate", "yaw_accel"):
        np.testing.assert_allclose(getattr(ego, name), 0.0, atol=1e-8)
    rect = footprints(ego)
    np.testing.assert_allclose(rect[10], [0.0, 10.0 + 0.5, math.pi / 2, 4.084, 1.85], atol=1e-9)
    assert comfortable(ego) == 1.0


# ----------------------------------------------------------------------------------------- NC


def test_driving_through_a_parked_car_is_nc_0_and_through_a_barrier_nc_half():
    car = _set([(VEHICLE, _still(0.0, 15.0), 4.5, 1.9)])
    barrier = _set([(STATIC, _still(0.0, 15.0), 0.5, 2.0)])
    assert _score(car, CRUISE)["nc"] == 0.0
    assert _score(barrier, CRUISE)["nc"] == 0.5
    # and PDMS = NC x DAC x (...): nothing left for the car, half for the barrier
    assert _score(car, CRUISE)["pdms"] == 0.0
    s = _score(barrier, CRUISE)
    assert s["pdms"] == pytest.approx(0.5 * (5 * s["ep"] + 5 * s["ttc"] + 2 * s["c"]) / 12)
    # the same car 3 m to the right, off the ego's path: no contact
    assert _score(_set([(VEHICLE, _still(3.0, 15.0), 4.5, 1.9)]), CRUISE)["nc"] == 1.0


def test_an_ego_rear_ended_is_not_at_fault():
    # a car 7 m behind at 16 m/s reaches the ego (10 m/s) from behind: bearing 180 deg
    chaser = _set([(VEHICLE, _moving(0.0, -7.0, 0.0, 16.0), 4.5, 1.9)])
    ego = ego_motion(CRUISE, _history(10.0))
    tr = agent_tracks(chaser.boxes[0], chaser.box_mask[0])
    assert (rectangles_meet(footprints(ego)[None], tr.boxes) & tr.present).any()  # they meet
    assert _score(chaser, CRUISE)["nc"] == 1.0


def test_a_lateral_contact_counts_only_when_the_ego_leaves_its_lane():
    # a car alongside on the left (x = -2.2, the ego's speed) drifts right into the ego's side
    side = {t: (-2.2 + 0.25 * t, 0.5 + 5.0 * t, math.pi / 2) for t in range(7)}
    in_lane = _set([(VEHICLE, side, 3.6, 1.8)])
    assert _score(in_lane, CRUISE)["nc"] == 1.0  # the ego keeps its lane: the other's fault
    # the same contact with the ego across a lane boundary (a lane 1.5 m wide): at fault
    narrow = _set([(VEHICLE, side, 3.6, 1.8)], lanes=_raster(lambda x, y: np.abs(x) < 0.75))
    assert _score(narrow, CRUISE)["nc"] == 0.0


# ---------------------------------------------------------------------------------------- DAC


def test_a_plan_off_the_road_gets_dac_0():
    ps = _set()
    assert _score(ps, CRUISE)["dac"] == 1.0
    # veering right to x = 9 m at 3 s: the right corners leave the 12 m road (|x| < 6)
    veer = _path(lambda t: 10.0 * t, lambda t: t**2)
    s = _score(ps, veer)
    assert s["dac"] == 0.0 and s["pdms"] == 0.0 and s["ep"] == 0.0
    # a road with a carpark beside it (one drivable raster): the same plan stays on it
    wide = _set(drivable=_raster(lambda x, y: np.abs(x) < 12.0))
    assert _score(wide, veer)["dac"] == 1.0


# ---------------------------------------------------------------------------------------- TTC


def test_braking_short_of_a_parked_car_is_safe_but_not_within_the_ttc_bound():
    # braking at 5 m/s^2 from 10 m/s stops 10 m on, the front at 12.54 m; a car whose rear is at
    # 13.04 m is never met, but the ego projected at its speed for 0.9 s reaches ~14.7 m
    brake = _path(lambda t: np.where(t < 2, 10 * t - 2.5 * t**2, 10.0))
    near = _set([(VEHICLE, _still(0.0, FRONT + 10.5 + 2.25), 4.5, 1.9)])
    s = _score(near, brake)
    assert s["nc"] == 1.0 and s["ttc"] == 0.0
    # 5 m further on, the projections fall short: TTC 1
    far = _set([(VEHICLE, _still(0.0, FRONT + 15.5 + 2.25), 4.5, 1.9)])
    assert _score(far, brake)["ttc"] == 1.0
    # a car beside the path, not ahead of it, is no TTC violation
    beside = _set([(VEHICLE, _still(2.8, 14.0), 4.5, 1.9)])
    assert _score(beside, brake)["ttc"] == 1.0


# ------------------------------------------------------------------------------------------ C


def test_a_10_m_s2_brake_gets_c_0_and_a_steady_cruise_c_1():
    brake = _path(lambda t: np.where(t < 1, 10 * t - 5 * t**2, 5.0))
    ego = ego_motion(brake, _history(10.0))
    assert ego.lon_accel.min() < -4.05 and comfortable(ego) == 0.0
    assert ego.lon_accel[5] == pytest.approx(-10.0, abs=1.5)  # mid-braking
    assert _score(_set(), brake)["c"] == 0.0
    assert _score(_set(), CRUISE)["c"] == 1.0


def test_a_tight_turn_breaks_the_yaw_rate_bound():
    # a quarter circle of radius 5 m in 3 s at 2.6 m/s: yaw rate pi/6 = 0.52 rad/s (within 0.95);
    # the same in 1.5 s then standing: 1.05 rad/s (over)
    def arc(duration):
        a = np.clip(T / duration, 0, 1) * math.pi / 2
        return np.stack([5 - 5 * np.cos(a), 5 * np.sin(a)], -1)

    slow = ego_motion(arc(3.0), _history(5 * math.pi / 2 / 3.0))
    fast = ego_motion(arc(1.5), _history(5 * math.pi / 2 / 1.5))
    assert np.abs(slow.yaw_rate[5:25]).max() == pytest.approx(math.pi / 6, abs=0.08)
    assert np.abs(fast.yaw_rate).max() > 0.95 and comfortable(fast) == 0.0


# ----------------------------------------------------------------------------------------- EP


def test_ep_is_progress_over_the_best_reference_with_the_5_m_floor():
    slow_gt = _set(speed=5.0, gt=_path(lambda t: 10.0 * t))  # the GT accelerates to 10 m/s
    half = _path(lambda t: 5.0 * t)  # the ego keeps 5 m/s: 15 m of the GT's 30 m
    s = _score(slow_gt, half)
    assert (s["nc"], s["dac"], s["ttc"], s["c"]) == (1.0, 1.0, 1.0, 1.0)
    assert s["ep"] == pytest.approx(0.5, abs=1e-3)
    assert s["pdms"] == pytest.approx((5 * 0.5 + 5 + 2) / 12, abs=1e-3)
    # beyond the GT: the plan is the best reference itself
    assert _score(_set(speed=5.0, gt=half), _path(lambda t: 6.0 * t))["ep"] == 1.0
    # going backwards makes no progress
    assert _score(slow_gt, _path(lambda t: -0.5 * t))["ep"] == 0.0
    # every reference below 5 m: EP 1 whatever the plan's progress
    crawl = _set(speed=1.0, gt=_path(lambda t: 1.2 * t))
    assert _score(crawl, _path(lambda t: 0.4 * t))["ep"] == 1.0


def test_the_route_follows_the_gt_then_extends_straight():
    # the GT turns left to head along -x; a plan that stops at the GT's end gets EP 1, one that
    # goes on 5 m straight along the extension more progress than the GT: EP 1 and the GT 30/35
    a = T / 3.0 * math.pi / 2
    turn = np.stack([-20 + 20 * np.cos(a), 20 * np.sin(a)], -1)  # radius 20, 31.4 m of arc
    ps = _set(speed=10.5, gt=turn, drivable=None, lanes=None)
    beyond = np.r_[turn[:5], turn[5:] + [-5.0, 0.0]]
    assert _score(ps, turn)["ep"] == pytest.approx(1.0)
    assert _score(ps, beyond)["ep"] == pytest.approx(1.0)


# ---------------------------------------------------------------------------------- the caches


def _planners(cache: str, names: tuple[str, ...], split: str = "val") -> dict[str, dict]:
    from riskprep.baselines import baseline_context, baseline_paths

    ctx = baseline_context(RiskCache(cache), split, train_split=None)
    tokens = ctx.cache.columns["token"][ctx.rows]
    return {n: dict(zip(tokens, baseline_paths(ctx, n), strict=True)) for n in names}


NAMES = ("gt", "oracle_candidate", "go_straight", "constant_velocity")


@pytest.mark.slow
@pytest.mark.parametrize("source", ["synthetic", pytest.param("real", marks=pytest.mark.real_data)])
def test_gt_scores_at_least_0_95_and_the_kinematic_baselines_below_the_oracle(
    source, synth_cache, request
):
    cache = synth_cache if source == "synthetic" else request.getfixturevalue("real_cache")
    split = "val" if source == "synthetic" else "all"  # the reference holds mini_train only
    plans = _planners(cache, NAMES, split)
    ev = evaluate_many(
        cache, [plans[n] for n in NAMES], ["pdms"], split=None if split == "all" else split
    )
    got = {n: r["PDMS"] for n, r in zip(NAMES, ev.results, strict=True)}
    assert got["gt"]["pdms"] >= 0.95
    assert got["gt"]["nc"] == 1.0 and got["gt"]["ttc"] >= 0.99
    for name in ("go_straight", "constant_velocity"):
        assert got[name]["pdms"] < got["oracle_candidate"]["pdms"]
    n_full = int(load_pdms_set(RiskCache(cache), None if split == "all" else split).full.sum())
    assert all(r["n_samples"] == n_full for r in ev.results)


@pytest.mark.slow
def test_bad_predictions_get_the_named_errors_of_the_other_protocols(synth_cache):
    plans = _planners(synth_cache, ("gt",))["gt"]
    token = sorted(plans)[0]
    short = {t: p for t, p in plans.items() if t != token}
    with pytest.raises(PredictionError, match=f"no prediction for 1 of the .*{token}"):
        evaluate_many(synth_cache, [short], ["pdms"])
    bad = dict(plans) | {token: np.full((6, 2), np.nan)}
    with pytest.raises(PredictionError, match=token):
        evaluate_many(synth_cache, [bad], ["pdms"])


@pytest.mark.slow
def test_eval_plan_vad_and_pdms_one_row_per_planner_json_and_per_sample(
    synth_cache, tmp_path, capsys
):
    import json

    import pyarrow.parquet as pq

    from riskprep.cli import main
    from riskprep.predictions import write_predictions

    plans = _planners(synth_cache, ("gt", "go_straight"))
    files = [write_predictions(tmp_path / f"{n}.parquet", p) for n, p in plans.items()]
    base = ["eval-plan", "--cache", synth_cache, "--pred"]
    base += [*map(str, files), "--protocol", "vad", "pdms"]
    out = tmp_path / "per_sample.parquet"

    def run(*extra: str) -> str:
        capsys.readouterr()
        assert main([*base, *extra]) == 0
        return capsys.readouterr().out

    lines = run("--markdown", "--per-sample", str(out)).splitlines()
    assert lines[0].endswith("| n | PDMS | NC | DAC | TTC | C | EP |")
    rows = [x.split(" | ") for x in lines[2:4]]
    assert [r[0] for r in rows] == ["| gt", "| go_straight"] and all(r[1] == "vad" for r in rows)
    ev = evaluate_many(synth_cache, [plans["gt"], plans["go_straight"]], ["pdms"])
    for row, r in zip(rows, ev.results, strict=True):
        assert float(row[-6]) == pytest.approx(r["PDMS"]["pdms"], abs=5e-4)
        assert float(row[-1].rstrip(" |")) == pytest.approx(r["PDMS"]["ep"], abs=5e-4)
    listed = json.loads(run("--json"))
    pdms = [r for r in listed if r["protocol"] == "pdms"]
    assert [r["planner"] for r in pdms] == ["gt", "go_straight"]
    assert pdms[0]["PDMS"] == pytest.approx(ev.results[0]["PDMS"])
    table = pq.read_table(out).to_pydict()
    sel = [i for i, p in enumerate(table["protocol"]) if p == "pdms"]
    assert len(sel) == 2 * ev.results[0]["n_samples"]
    gt_rows = [i for i in sel if table["planner"][i] == "gt"]
    assert np.mean([table["pdms"][i] for i in gt_rows]) == pytest.approx(
        ev.results[0]["PDMS"]["pdms"]
    )
    assert all(table["l2_1s"][i] is None for i in sel)


def test_docs_list_every_deviation_from_navsim():
    from pathlib import Path

    from riskprep.metrics import DEVIATIONS

    page = (Path(__file__).resolve().parents[1] / "docs" / "metrics.md").read_text()
    for name, text in DEVIATIONS:
        assert f"| {name} | {text} |" in page, name
