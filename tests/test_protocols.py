"""Protocols as named choices (`riskprep.metrics.ProtocolChoice`): for every axis a hand-built case
where only that choice changes the result, with the values computed by hand; the curb rate on
synthetic drivable masks; ``eval-plan`` over several planners and protocols (markdown, JSON,
per-sample table) and the privileged inputs of the cache manifest."""

from __future__ import annotations

import dataclasses
import json
import math
import typing
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest

from riskprep.errors import InputError, PredictionError
from riskprep.metrics import (
    ALIASES,
    PROTOCOL_CHOICES,
    PROTOCOLS,
    EvalSet,
    Evaluation,
    Protocol,
    ProtocolChoice,
    curb_flags,
    evaluate_many,
    format_privileged,
    load_eval_set,
    offroad_cells,
    score,
)
from riskprep.predictions import write_predictions
from riskprep.schema import PRIVILEGED_INPUTS

STRAIGHT = np.stack([np.zeros(6), 2.0 * np.arange(1, 7)], -1)  # 4 m/s along +y
LEFT4 = STRAIGHT + [-4.0, 0.0]
AXES = ("aggregation", "obstacles", "collision", "gt_collision_mask", "samples")


def _sample(objects, gt, mask, n_slots=8):
    boxes = np.zeros((n_slots, 7, 6))
    box_mask = np.zeros((n_slots, 7), bool)
    names = np.full(n_slots, "", dtype=object)
    for k, (cat, pts, track, length, width) in enumerate(objects):
        names[k] = cat
        for t, (x, y, yaw) in track.items():
            boxes[k, t] = (x, y, yaw, length, width, pts)
            box_mask[k, t] = True
    return np.asarray(gt, float), np.asarray(mask, bool), boxes, box_mask, names


def _set(*samples):
    """An EvalSet of samples given as (objects, gt, mask): objects (category, lidar points,
    {t: (x, y, yaw)}, length, width)."""
    parts = [_sample(*s) for s in samples]
    gt, mask, boxes, box_mask, names = (np.stack(x) for x in zip(*parts, strict=True))
    tokens = np.array([f"s{k}" for k in range(len(samples))])
    return EvalSet(tokens, gt, mask, boxes, box_mask, names)


def _one(objects, gt=LEFT4, mask=(1,) * 6):
    return _set((objects, gt, mask))


def _still(x, y, yaw=math.pi / 2, steps=range(7)):
    return {t: (x, y, yaw) for t in steps}


CAR = ("vehicle.car", 5, _still(0.0, 10.0), 4.0, 2.0)  # x in [-1, 1], y in [8, 12]


def _cr(es, pred, protocol):
    return score(es, pred, protocol)["CR"]


# ------------------------------------------------------------------------------------ the registry


def test_aliases_are_the_published_combinations():
    assert PROTOCOL_CHOICES["vad"] == ProtocolChoice(
        "mean_up_to_t", "current_boxes_propagated_vad", "raster_vad", True, "complete_future"
    )
    assert PROTOCOL_CHOICES["sparsedrive"] == ProtocolChoice(
        "mean_up_to_t", "future_boxes_with_points", "polygon", True, "complete_future"
    )
    assert PROTOCOL_CHOICES["uniad"] == ProtocolChoice(
        "value_at_t", "future_vehicle_boxes", "raster_uniad", True, "all_gt_masked"
    )
    assert PROTOCOL_CHOICES["vad"].name == "vadraster_current_mean_masked_complete"
    assert tuple(PROTOCOL_CHOICES) == tuple(PROTOCOLS) == typing.get_args(Protocol)
    # every other name is the name of what it computes, and no combination is registered twice
    for name, choice in PROTOCOL_CHOICES.items():
        assert name in ALIASES or name == choice.name
    assert len(set(PROTOCOL_CHOICES.values())) == len(PROTOCOL_CHOICES)


def test_every_axis_has_a_pair_differing_in_that_choice_only():
    hints = typing.get_type_hints(ProtocolChoice)
    choices = list(PROTOCOL_CHOICES.values())
    for axis in AXES:
        values = (True, False) if axis == "gt_collision_mask" else typing.get_args(hints[axis])
        assert {getattr(c, axis) for c in choices} == set(values), axis
        others = [a for a in AXES if a != axis]
        assert any(
            getattr(a, axis) != getattr(b, axis)
            and all(getattr(a, o) == getattr(b, o) for o in others)
            for a in choices
            for b in choices
        ), axis


def test_a_choice_outside_its_set_is_refused():
    with pytest.raises(InputError, match=r"ProtocolChoice\.collision must be one of raster_vad"):
        dataclasses.replace(PROTOCOL_CHOICES["vad"], collision="bitmap")
    with pytest.raises(InputError, match="gt_collision_mask must be a bool"):
        dataclasses.replace(PROTOCOL_CHOICES["vad"], gt_collision_mask=1)
    with pytest.raises(InputError, match="protocol must be one of vad, sparsedrive, uniad"):
        score(_one([]), LEFT4[None], "stp3")


# ------------------------------------------------------------------------------- one axis at a time


def test_aggregation_mean_up_to_t_versus_value_at_t():
    es = _one([CAR])
    # L2 profile 1, 2, ..., 6 m: the means up to 1 / 2 / 3 s are 1.5, 2.5, 3.5; the values 2, 4, 6
    pred = (LEFT4 + np.stack([np.zeros(6), np.arange(1.0, 7.0)], -1))[None]
    mean, at = score(es, pred, "vad"), score(es, pred, "vadraster_current_at_masked_complete")
    assert mean["L2"] == pytest.approx({"1s": 1.5, "2s": 2.5, "3s": 3.5, "avg": 2.5})
    assert at["L2"] == pytest.approx({"1s": 2.0, "2s": 4.0, "3s": 6.0, "avg": 4.0})
    # the straight path meets the car at steps 3..6 (rows 96-2y..103-2y vs 76..84 at y = 6..12)
    assert _cr(es, STRAIGHT[None], "vad") == pytest.approx(
        {"1s": 0.0, "2s": 50.0, "3s": 400 / 6, "avg": (50 + 400 / 6) / 3}
    )
    assert _cr(es, STRAIGHT[None], "vadraster_current_at_masked_complete") == pytest.approx(
        {"1s": 0.0, "2s": 100.0, "3s": 100.0, "avg": 200 / 3}
    )


def test_obstacles_current_vad_classes_versus_every_future_box_with_points():
    # a barrier: not among VAD's classes; the same raster hits it at steps 3..6 when every
    # future box with lidar points is an obstacle
    es = _one([("movable_object.barrier", 5, _still(0.0, 10.0), 4.0, 2.0)])
    assert _cr(es, STRAIGHT[None], "vad")["avg"] == 0.0
    assert _cr(es, STRAIGHT[None], "vadraster_lidar_mean_masked_complete") == pytest.approx(
        {"1s": 0.0, "2s": 50.0, "3s": 400 / 6, "avg": (50 + 400 / 6) / 3}
    )


def test_collision_raster_versus_polygon():
    # The prediction along x = -2.5: its rectangle spans x in [-3.425, -1.575], its 32 raster
    # cells the columns int(-5 + 98..101) = 93..96. Boxes 1 m wide over y in [9.5, 10.5] (met
    # along y at y = 8, 10, 12: steps 4..6 in both representations). GT far right (x = 4).
    path, gt = STRAIGHT + [-2.5, 0.0], STRAIGHT + [4.0, 0.0]
    # right edge x = -3.5: 0.075 m clear of the rectangle, but its corner column
    # round((-3.5 + 50) / 0.5) = 93 is a footprint column: raster only
    left = _one([("vehicle.car", 5, _still(-4.0, 10.0, 0.0), 1.0, 1.0)], gt=gt)
    # left edge x = -1.6: 0.025 m inside the rectangle, its column round(96.8) = 97 is not: polygon
    right = _one([("vehicle.car", 5, _still(-1.1, 10.0, 0.0), 1.0, 1.0)], gt=gt)
    hit = {"1s": 0.0, "2s": 25.0, "3s": 50.0, "avg": 25.0}
    assert _cr(left, path[None], "vad") == pytest.approx(hit)
    assert _cr(left, path[None], "polygon_current_mean_masked_complete")["avg"] == 0.0
    assert _cr(right, path[None], "vad")["avg"] == 0.0
    assert _cr(right, path[None], "polygon_current_mean_masked_complete") == pytest.approx(hit)
    # the same on SparseDrive's obstacles: sparsedrive vs VAD's raster
    assert _cr(left, path[None], "sparsedrive")["avg"] == 0.0
    assert _cr(left, path[None], "vadraster_lidar_mean_masked_complete") == pytest.approx(hit)


def test_gt_collision_mask_on_and_off_where_the_gt_collides():
    # A car at x in [-5, -3], y in [6, 10] stands on the GT (x = -4) at steps 2..5; the straight
    # prediction meets the parked car at steps 3..6: masked only step 6 counts, unmasked 3..6.
    es = _one([CAR, ("vehicle.car", 5, _still(-4.0, 8.0), 4.0, 2.0)])
    assert _cr(es, STRAIGHT[None], "vad") == pytest.approx(
        {"1s": 0.0, "2s": 0.0, "3s": 100 / 6, "avg": 100 / 18}
    )
    assert _cr(es, STRAIGHT[None], "vadraster_current_mean_unmasked_complete") == pytest.approx(
        {"1s": 0.0, "2s": 50.0, "3s": 400 / 6, "avg": (50 + 400 / 6) / 3}
    )
    # polygons: the GT rectangle (x in [-4.925, -3.075], y in [y - 1.542, y + 2.542]) meets
    # [6, 10] at y = 4..10 (steps 2..5): masked only step 6 counts again
    assert _cr(es, STRAIGHT[None], "sparsedrive")["3s"] == pytest.approx(100 / 6)
    assert _cr(es, STRAIGHT[None], "polygon_lidar_mean_unmasked_complete")["3s"] == pytest.approx(
        400 / 6
    )
    # the GT scored as a prediction collides wherever it meets a box once unmasked
    assert _cr(es, es.gt, "vadraster_current_mean_unmasked_complete")["3s"] > 0
    assert _cr(es, es.gt, "vad")["3s"] == 0.0


def test_samples_complete_future_versus_all_gt_masked():
    # A: complete, 1 m ahead of the GT, nothing around. B: future ends after step 4, the straight
    # prediction 4 m right of its GT, the car on its path.
    a = ([], LEFT4, (1,) * 6)
    b = ([CAR], LEFT4, (1, 1, 1, 1, 0, 0))
    es = _set(a, b)
    pred = np.stack([LEFT4 + [0.0, 1.0], STRAIGHT])
    # UniAD: steps 2 / 4 / 6 over both samples; B's L2 4, 4, 0 (masked); B meets the car on
    # UniAD's raster at step 4 (rows 2y+97..2y+104 vs 116..124 at y = 8), step 6 is masked
    un = score(es, pred, "uniad")
    assert un["n_samples"] == 2
    assert un["L2"] == pytest.approx({"1s": 2.5, "2s": 2.5, "3s": 0.5, "avg": 11 / 6})
    assert un["CR"] == pytest.approx({"1s": 0.0, "2s": 50.0, "3s": 0.0, "avg": 50 / 3})
    complete = score(es, pred, "uniadraster_vehicles_at_masked_complete")
    assert complete["n_samples"] == 1
    assert complete["L2"] == pytest.approx({"1s": 1.0, "2s": 1.0, "3s": 1.0, "avg": 1.0})
    assert complete["CR"]["avg"] == 0.0
    # SparseDrive over both samples: B's per-step L2 4, 4, 4, 4, 0, 0 -> means 4, 4, 16/6; its
    # rectangle meets the car at y in [5.458, 13.542]: steps 3, 4 (5, 6 masked) -> 0, 1/2, 2/6
    sd = score(es, pred, "sparsedrive")
    assert sd["n_samples"] == 1 and sd["CR"]["avg"] == 0.0
    everyone = score(es, pred, "polygon_lidar_mean_masked_all")
    assert everyone["n_samples"] == 2
    assert everyone["L2"] == pytest.approx(
        {"1s": 2.5, "2s": 2.5, "3s": (1 + 16 / 6) / 2, "avg": (5 + (1 + 16 / 6) / 2) / 3}
    )
    assert everyone["CR"] == pytest.approx(
        {"1s": 0.0, "2s": 25.0, "3s": 100 / 6, "avg": (25 + 100 / 6) / 3}
    )


# ------------------------------------------------------------------------------------------ curb

GRID = (-16.0, 20.0, 0.5)  # x_min, y_max, res


def _centres(h: int, w: int, grid=GRID) -> tuple[np.ndarray, np.ndarray]:
    """Metric x, y of every cell centre of an (h, w) raster (row 0 at y_max)."""
    x_min, y_max, res = grid
    return np.meshgrid(x_min + (np.arange(w) + 0.5) * res, y_max - (np.arange(h) + 0.5) * res)


def test_curb_straight_path_off_the_end_of_the_road():
    # drivable below y = 10; the rectangle reaches y + 0.5 + 2.042: off from y = 8 (step 4) on
    x, y = _centres(64, 64)
    offroad = (y >= 10.0)[None]
    flags = curb_flags(STRAIGHT[None], offroad, GRID)
    np.testing.assert_array_equal(flags[0], [0, 0, 0, 1, 1, 1])
    # the same without drivable_area but with a road_edge line across y = 10: crossed from y = 8
    # (front at 10.54) to y = 12 (rear at 10.46), by the cells of the row spanning (10, 10.5]
    edge = (np.abs(y - 10.25) < 0.01)[None]
    np.testing.assert_array_equal(curb_flags(STRAIGHT[None], edge, GRID)[0], [0, 0, 0, 1, 1, 1])


def test_curb_turning_path_leaves_the_road_sideways():
    # drivable for x < 5; the path turns right: (0, 2), (0, 4), (1, 6) keep the rotated rectangle
    # within x < 3.6 (at (1, 6) the heading is atan2(3, 4): the front-right corner is at
    # 1 + 0.8 (0.5 + 2.042) + 0.6 * 0.925 = 3.59); (4, 7) reaches 6.6, then 9 and 14 are off
    grid = (-16.0, 20.0, 0.5)
    x, y = _centres(64, 96, grid)
    turn = np.array([[0.0, 2.0], [0.0, 4.0], [1.0, 6.0], [4.0, 7.0], [9.0, 7.0], [14.0, 7.0]])
    flags = curb_flags(turn[None], (x >= 5.0)[None], grid)
    np.testing.assert_array_equal(flags[0], [0, 0, 0, 1, 1, 1])
    # mirrored (a left turn off a road that ends at x = -5)
    flags = curb_flags((turn * [-1.0, 1.0])[None], (x <= -5.0)[None], grid)
    np.testing.assert_array_equal(flags[0], [0, 0, 0, 1, 1, 1])


def test_curb_outside_the_raster_is_unknown_and_never_counts():
    offroad = np.ones((1, 64, 64), bool)  # nothing drivable at all
    far = STRAIGHT + [0.0, 100.0]
    assert not curb_flags(far[None], offroad, GRID).any()
    assert curb_flags(STRAIGHT[None], offroad, GRID).all()


def test_offroad_cells_from_named_layers():
    layers = np.zeros((1, 3, 2, 2), np.uint8)
    layers[0, 0] = [[1, 1], [0, 1]]  # drivable_area
    layers[0, 2] = [[1, 0], [0, 0]]  # road_edge
    both = ["drivable_area", "lane", "road_edge"]
    np.testing.assert_array_equal(offroad_cells(layers, both)[0], [[0, 0], [1, 0]])
    np.testing.assert_array_equal(offroad_cells(layers, both, road_edge=True)[0], [[1, 0], [1, 0]])
    edge_only = ["lane", "walkway", "road_edge"]
    np.testing.assert_array_equal(offroad_cells(layers, edge_only)[0], [[1, 0], [0, 0]])
    assert offroad_cells(layers, ["lane", "walkway", "stop_line"]) is None


def test_score_reports_curb_aggregated_like_cr():
    x, y = _centres(64, 64)
    es = dataclasses.replace(
        _one([], gt=LEFT4 * [1.0, 0.25]), offroad=(y >= 10.0)[None], grid=GRID
    )  # the GT stays below y = 3: on the road
    r = score(es, STRAIGHT[None], "vad")  # off from step 4: 0, 1/4, 3/6
    assert r["curb"] == pytest.approx({"1s": 0.0, "2s": 25.0, "3s": 50.0, "avg": 25.0})
    assert r["curb_gt"] == {"1s": 0.0, "2s": 0.0, "3s": 0.0, "avg": 0.0}
    at = score(es, STRAIGHT[None], "vadraster_current_at_masked_complete")
    assert at["curb"] == pytest.approx({"1s": 0.0, "2s": 100.0, "3s": 100.0, "avg": 200 / 3})
    # a missing future step never leaves the road under all_gt_masked
    short = dataclasses.replace(es, mask=np.array([[1, 1, 1, 1, 0, 0]], bool))
    assert score(short, STRAIGHT[None], "uniad")["curb"]["3s"] == 0.0
    assert "curb" not in score(_one([]), STRAIGHT[None], "vad")  # no map layers, no curb


def test_privileged_line_names_the_manifest_entries():
    line = format_privileged([{"array": "command", "kind": "gt_future", "why": "the VAD rule"}])
    assert line == "Privileged inputs (cache manifest): `command` (gt_future: the VAD rule)."
    assert "not listed" in format_privileged(None)
    assert {p["array"] for p in PRIVILEGED_INPUTS} >= {"command", "candidates", "ego_hist"}
    assert Evaluation([], None, None).results == []


# ------------------------------------------------------------------------- the cache and the CLI


@pytest.fixture(scope="module")
def planners(toy_cache, tmp_path_factory):
    """Two predictions files for the toy cache's val split: the GT and the GT plus noise."""
    from riskprep.store.reader import RiskCache

    folder = tmp_path_factory.mktemp("planners")
    es = load_eval_set(RiskCache(toy_cache), "val")
    noisy = es.gt + np.random.default_rng(3).normal(0.0, 1.5, es.gt.shape)
    gt = write_predictions(folder / "gt.parquet", dict(zip(es.tokens, es.gt, strict=True)))
    noise = write_predictions(folder / "noisy.parquet", dict(zip(es.tokens, noisy, strict=True)))
    return es, gt, noise, folder


@pytest.mark.slow
def test_manifest_lists_the_privileged_inputs(toy_cache):
    manifest = json.loads((Path(toy_cache) / "manifest.json").read_text())
    assert manifest["privileged_inputs"] == [dict(p) for p in PRIVILEGED_INPUTS]
    assert all(p["array"] in manifest["arrays"] for p in manifest["privileged_inputs"])
    command = next(p for p in manifest["privileged_inputs"] if p["array"] == "command")
    assert command["kind"] == "gt_future" and "GT future" in command["why"]


@pytest.mark.slow
def test_eval_plan_many_planners_markdown_json_per_sample(toy_cache, planners, capsys):
    from riskprep.cli import main

    es, gt, noise, folder = planners
    base = ["eval-plan", "--cache", toy_cache, "--pred", str(gt), str(noise), "--protocol", "all"]
    out = folder / "per_sample.parquet"
    capsys.readouterr()
    assert main([*base, "--markdown", "--per-sample", str(out)]) == 0
    text = capsys.readouterr().out
    lines = text.strip().splitlines()
    rows = [x for x in lines if x.startswith("| ") and not x.startswith("| planner")]
    assert len(rows) == 2 * len(PROTOCOLS)
    assert lines[0].startswith("| planner | protocol | L2 1s |") and "| curb avg |" in lines[0]
    assert rows[0].startswith("| gt | vad | 0.000 | 0.000 | 0.000 | 0.000 | 0.000 |")
    assert lines[-1].startswith("Privileged inputs (cache manifest): `command` (gt_future:")
    assert "`ego_hist` (ego_status:" in lines[-1]

    assert main([*base, "--json"]) == 0
    results = json.loads(capsys.readouterr().out)
    assert [(r["planner"], r["protocol"]) for r in results] == [
        (p, q) for p in ("gt", "noisy") for q in PROTOCOLS
    ]
    for r in results:
        assert set(r) == {
            "planner",
            "protocol",
            "n_samples",
            "n_protocol",
            "n_ignored",
            "L2",
            "CR",
            "curb",
            "curb_gt",
        }
        assert r["curb_gt"]["avg"] == 0.0  # the toy map is one drivable square over the raster
        if r["planner"] == "gt":  # collides only where no GT mask hides it
            assert r["L2"]["avg"] == 0.0 and r["curb"]["avg"] == 0.0
            masked = PROTOCOL_CHOICES[r["protocol"]].gt_collision_mask
            assert (r["CR"]["avg"] == 0.0) == masked, r["protocol"]
    noisy = {r["protocol"]: r for r in results if r["planner"] == "noisy"}
    assert noisy["vad"]["CR"]["avg"] > 0
    # the aliases give what the single-file, single-protocol command gives
    for protocol in ALIASES:
        one = ["eval-plan", "--cache", toy_cache, "--pred", str(noise), "--protocol", protocol]
        assert main([*one, "--json"]) == 0
        legacy = json.loads(capsys.readouterr().out)
        assert set(legacy) == {"protocol", "n_samples", "n_protocol", "n_ignored", "L2", "CR"}
        assert (legacy["L2"], legacy["CR"]) == (noisy[protocol]["L2"], noisy[protocol]["CR"])

    table = pq.read_table(out)
    assert table.column_names[:4] == ["token", "scene", "protocol", "planner"]
    assert table.num_rows == sum(r["n_samples"] for r in results)
    df = table.to_pydict()
    full = es.mask.all(axis=1)
    for r in results:
        sel = [
            i
            for i in range(table.num_rows)
            if df["planner"][i] == r["planner"] and df["protocol"][i] == r["protocol"]
        ]
        assert len(sel) == r["n_samples"]
        for h in ("1s", "2s", "3s"):
            assert np.mean([df[f"l2_{h}"][i] for i in sel]) == pytest.approx(r["L2"][h])
        col = np.array([[df[f"col_{t}"][i] for t in range(1, 7)] for i in sel], float)
        choice = PROTOCOL_CHOICES[r["protocol"]]
        rate = (
            col[:, [1, 3, 5]]
            if choice.aggregation == "value_at_t"
            else np.stack([col[:, :k].mean(axis=1) for k in (2, 4, 6)], 1)
        )
        assert 100 * rate.mean(axis=0) == pytest.approx([r["CR"][h] for h in ("1s", "2s", "3s")])
        if choice.samples == "complete_future":
            assert {df["token"][i] for i in sel} == set(es.tokens[full])
    scenes = dict(zip(es.tokens, es.scenes, strict=True))
    assert all(scenes[t] == s for t, s in zip(df["token"], df["scene"], strict=True))
    assert table.schema.field("col_1").type == pa.bool_() == table.schema.field("curb_6").type


@pytest.mark.slow
def test_a_bad_file_among_several_is_named(toy_cache, planners, capsys):
    from riskprep.cli import main

    es, gt, noise, folder = planners
    bad = folder / "bad.parquet"
    bad.write_bytes(b"not parquet")
    with pytest.raises(PredictionError, match=f"{bad}: not a readable parquet file"):
        evaluate_many(toy_cache, [gt, bad], ["vad"])
    capsys.readouterr()
    args = ["eval-plan", "--cache", toy_cache, "--pred", str(gt), str(bad), "--markdown"]
    assert main(args) == 1
    out, err = capsys.readouterr()
    assert out == "" and str(bad) in err and err.count("\n") == 1
    # one file short of a sample: its path and the token are named
    short = write_predictions(
        folder / "short.parquet", dict(zip(es.tokens[1:], es.gt[1:], strict=True))
    )
    with pytest.raises(PredictionError, match=f"{short}: no prediction for 1 of .*{es.tokens[0]}"):
        evaluate_many(toy_cache, [gt, short], ["uniad"])
