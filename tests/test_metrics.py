"""Planning metrics on hand-built cases whose values are computed by hand from each protocol's
rules."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest

from riskprep.metrics import (
    EvalSet,
    PredictionError,
    evaluate_predictions,
    footprint_cells,
    score,
    sparsedrive_headings,
)
from riskprep.predictions import read_predictions, write_predictions

STRAIGHT = np.stack([np.zeros(6), 2.0 * np.arange(1, 7)], -1)  # 4 m/s along +y
LEFT4 = STRAIGHT + [-4.0, 0.0]


def _set(objects, gt=LEFT4, mask=None, n_slots=8):
    """One sample. objects: list of (category, lidar_pts, {t: (x, y, yaw)}, length, width)."""
    boxes = np.zeros((1, n_slots, 7, 6))
    box_mask = np.zeros((1, n_slots, 7), bool)
    names = np.full((1, n_slots), "", dtype=object)
    for k, (cat, pts, track, length, width) in enumerate(objects):
        names[0, k] = cat
        for t, (x, y, yaw) in track.items():
            boxes[0, k, t] = (x, y, yaw, length, width, pts)
            box_mask[0, k, t] = True
    mask = np.ones((1, 6), bool) if mask is None else np.asarray(mask, bool)[None]
    return EvalSet(np.array(["s0"]), np.asarray(gt, float)[None], mask, boxes, box_mask, names)


def _still(x, y, yaw=math.pi / 2, steps=range(7)):
    return {t: (x, y, yaw) for t in steps}


def test_footprint_is_the_32_cells_of_vad():
    r, c = footprint_cells()
    assert len(r) == 32 and (r.min(), r.max(), c.min(), c.max()) == (97, 104, 98, 101)


def test_known_collision_by_hand():
    # A parked car over x in [-1, 1], y in [8, 12]: VAD fills rows round((50-y)/0.5) = 76..84,
    # cols 98..102. The straight footprint at y covers rows 96-2y..103-2y, cols 98..101: it hits
    # at y = 6, 8, 10, 12.
    es = _set([("vehicle.car", 5, _still(0.0, 10.0), 4.0, 2.0)])
    pred = STRAIGHT[None]
    r = score(es, pred, "vad")
    assert r["n_samples"] == 1
    assert (
        r["CR"]["1s"] == 0.0
        and r["CR"]["2s"] == pytest.approx(50.0)
        and r["CR"]["3s"] == pytest.approx(400 / 6)
    )
    assert r["L2"] == pytest.approx({"1s": 4.0, "2s": 4.0, "3s": 4.0, "avg": 4.0})
    # polygons: footprint centre y + 0.5, half length 2.042 -> overlaps [8, 12] for
    # y in [5.458, 13.542]
    sd = score(es, pred, "sparsedrive")
    assert sd["CR"]["2s"] == pytest.approx(50.0) and sd["CR"]["3s"] == pytest.approx(400 / 6)
    # UniAD: the value at steps 2 / 4 / 6 (y = 4, 8, 12): row int(2y + r) spans 2y+97..2y+104
    # vs 116..124
    un = score(es, pred, "uniad")
    assert un["CR"] == pytest.approx({"1s": 0.0, "2s": 100.0, "3s": 100.0, "avg": 200 / 3})
    for protocol in ("vad", "sparsedrive", "uniad"):
        zero = score(es, es.gt.copy(), protocol)
        assert zero["CR"]["avg"] == 0.0 and zero["L2"]["avg"] == 0.0
        ahead = score(es, es.gt + [0.0, 1.0], protocol)  # every waypoint 1 m ahead: L2 exactly 1 m
        assert ahead["L2"] == pytest.approx({"1s": 1.0, "2s": 1.0, "3s": 1.0, "avg": 1.0})


def test_a_step_where_the_gt_collides_is_not_counted():
    # A car at x in [-5, -3], y in [6, 10] fills rows 80..88, cols 90..94. The GT footprint at
    # x = -4 (cols 90..93, rows 96-2y..103-2y) meets it at y = 4, 6, 8, 10 (steps 2..5); the
    # straight prediction meets the parked car at steps 3..6, so only step 6 counts.
    gt_hit = ("vehicle.car", 5, _still(-4.0, 8.0), 4.0, 2.0)
    es = _set([("vehicle.car", 5, _still(0.0, 10.0), 4.0, 2.0), gt_hit])
    r = score(es, STRAIGHT[None], "vad")
    assert r["CR"] == pytest.approx({"1s": 0.0, "2s": 0.0, "3s": 100 / 6, "avg": 100 / 18})
    only_early = _set(
        [
            ("vehicle.car", 5, _still(0.0, 10.0), 4.0, 2.0),
            (
                "vehicle.car",
                5,
                {0: (-4.0, 25.0, math.pi / 2), 3: (-4.0, 8.0, math.pi / 2)},
                4.0,
                2.0,
            ),
        ]
    )
    r = score(only_early, STRAIGHT[None], "vad")
    # the GT meets that car only at step 3: 4, 5, 6 count
    assert r["CR"]["3s"] == pytest.approx(100 * 3 / 6)


def test_boundary_cells_clip_to_the_grid_border():
    # VAD clamps footprint cells that leave the grid to its border instead of dropping them, so
    # a prediction far ahead "hits" whatever occupies row 0 (y = 50); an object filling row 1
    # does not.
    far = np.stack([np.zeros(6), np.full(6, 120.0)], -1)
    # rows round((50-y)/0.5) ~ 39..41
    top = _set([("vehicle.car", 5, _still(0.0, 29.9, 0.0), 2.0, 1.0)])
    assert score(top, far[None], "vad")["CR"]["avg"] == 0.0
    border = _set([("vehicle.car", 5, _still(0.0, 29.9, 0.0), 2.0, 1.0)], gt=LEFT4)
    # moved to the top edge after t = 0 (its t = 0 box passes the range filter)
    border.boxes[0, 0, 1:, 1] = 49.9
    assert score(border, far[None], "vad")["CR"]["1s"] == 100.0
    # Round half to even (numpy, as VAD): a box whose left edge is x = -1.75 has its corner at
    # column round((x + 50) / 0.5) = round(96.5) = 96 (half-up would give 97). A prediction along
    # x = -2.5 covers columns int(-5 + c) = 93..96, so it hits under VAD's rounding; 1 cm further
    # right (96.52 -> 97) it misses. The box spans y in [9.5, 10.5] (rows 79..81), met at
    # y = 8, 10, 12.
    path = STRAIGHT + [-2.5, 0.0]
    for left, hits in ((-1.75, True), (-1.74, False)):
        box = _set([("vehicle.car", 5, _still(left + 0.5, 10.0, 0.0), 1.0, 1.0)])
        cr = score(box, path[None], "vad")["CR"]
        assert (cr["3s"] == pytest.approx(100 * 3 / 6)) if hits else (cr["avg"] == 0.0), (left, cr)


def test_the_three_protocols_disagree_where_their_rules_differ():
    pred = STRAIGHT[None]
    cases = {
        # a barrier: VAD and UniAD ignore static classes, SparseDrive counts every box
        "barrier": (_set([("movable_object.barrier", 5, _still(0.0, 10.0), 4.0, 2.0)]), (0, 1, 0)),
        # a pedestrian: UniAD is vehicle-only
        "pedestrian": (
            _set([("human.pedestrian.adult", 5, _still(0.0, 10.0), 4.0, 2.0)]),
            (1, 1, 0),
        ),
        # no lidar points: VAD and SparseDrive drop it, UniAD keeps it
        "no_points": (_set([("vehicle.car", 0, _still(0.0, 10.0), 4.0, 2.0)]), (0, 0, 1)),
        # a car that appears after t = 0: VAD only propagates current boxes
        "appears": (
            _set([("vehicle.car", 5, _still(0.0, 10.0, steps=range(2, 7)), 4.0, 2.0)]),
            (0, 1, 1),
        ),
        # a current box outside VAD's +-15 x +-30 m range filter that later stands on the path
        "out_of_range": (
            _set(
                [
                    (
                        "vehicle.car",
                        5,
                        {0: (0.0, 35.0, math.pi / 2), **_still(0.0, 10.0, steps=range(1, 7))},
                        4.0,
                        2.0,
                    )
                ]
            ),
            (0, 1, 1),
        ),
    }
    for name, (es, expected) in cases.items():
        got = tuple(
            int(score(es, pred, p)["CR"]["avg"] > 0) for p in ("vad", "sparsedrive", "uniad")
        )
        assert got == expected, name


def test_sparsedrive_heading_rule():
    np.testing.assert_allclose(sparsedrive_headings(STRAIGHT), math.pi / 2)
    still = np.tile([[0.1, 0.1]], (6, 1))
    # moves < 0.5 m: heading +y
    np.testing.assert_allclose(sparsedrive_headings(still), math.pi / 2)
    turn = np.stack([np.arange(1, 7) * 1.0, np.zeros(6)], -1)
    np.testing.assert_allclose(sparsedrive_headings(turn), 0.0, atol=1e-12)


def test_uniad_counts_every_sample_and_masks_missing_steps():
    es = _set([("vehicle.car", 5, _still(0.0, 10.0), 4.0, 2.0)], mask=[1, 1, 1, 1, 0, 0])
    pred = STRAIGHT[None] + [[0.0, 0.0]]
    un = score(es, pred, "uniad")
    assert un["n_samples"] == 1
    assert un["L2"]["3s"] == 0.0 and un["L2"]["1s"] == pytest.approx(4.0)  # step 6 is masked
    assert un["CR"]["3s"] == 0.0 and un["CR"]["2s"] == 100.0  # the masked step never counts
    vad = score(es, pred, "vad")
    assert vad["n_samples"] == 0  # VAD and SparseDrive count only samples with a complete future


def test_predictions_file_round_trip_and_errors(tmp_path):
    path = write_predictions(tmp_path / "p.parquet", {"a": STRAIGHT, "b": LEFT4})
    back = read_predictions(path)
    np.testing.assert_array_equal(back["a"], STRAIGHT)
    assert set(back) == {"a", "b"}
    np.testing.assert_array_equal(back["b"], LEFT4)
    import pyarrow as pa
    import pyarrow.parquet as pq

    pq.write_table(
        pa.table({"sample_token": ["a"], "traj": [[1.0] * 11]}), tmp_path / "bad.parquet"
    )
    with pytest.raises(
        PredictionError, match=r"1 sample\(s\) where traj is not 12 numbers: a \(11\)"
    ):
        read_predictions(tmp_path / "bad.parquet")


def _train_keyframes(nusc) -> tuple[int, int]:
    """(keyframes, keyframes with 6 later keyframes in their scene) of the dataroot's mini_train
    scenes, counted from the devkit tables."""
    from nuscenes.utils.splits import create_splits_scenes

    train = set(create_splits_scenes(verbose=False)["mini_train"])
    n = n_full = 0
    for sample in nusc.sample:
        if nusc.get("scene", sample["scene_token"])["name"] not in train:
            continue
        ahead, record = 0, sample
        while record["next"] and ahead < 6:
            record, ahead = nusc.get("sample", record["next"]), ahead + 1
        n, n_full = n + 1, n_full + (ahead == 6)
    return n, n_full


def test_cli_scores_the_gt_of_a_cache_as_zero(tmp_path, capsys, real_mini, real_nusc):
    from riskprep.cli import main
    from riskprep.metrics import load_eval_set
    from riskprep.store.reader import RiskCache

    out = tmp_path / "out"
    assert (
        main(
            [
                "build",
                "--spec",
                "cache_specs/mini.toml",
                "--dataroot",
                str(real_mini),
                "--version",
                "v1.0-mini",
                "--out",
                str(out),
                "--splits",
                "train",
                "--no-progress",
                "--workers",
                "2",
            ]
        )
        == 0
    )
    cache = next(p for p in out.iterdir() if p.name.startswith("mini-"))
    es = load_eval_set(RiskCache(cache), split="train")
    write_predictions(tmp_path / "gt.parquet", dict(zip(es.tokens, es.gt, strict=True)))
    capsys.readouterr()

    def eval_plan_json(pred: Path) -> dict:
        argv = ["eval-plan", "--cache", str(cache), "--pred", str(pred), "--protocol", "vad"]
        assert main([*argv, "--split", "train", "--json"]) == 0
        return json.loads(capsys.readouterr().out)

    result = eval_plan_json(tmp_path / "gt.parquet")
    n, n_full = _train_keyframes(real_nusc)
    assert set(result) == {"protocol", "n_samples", "n_protocol", "n_ignored", "L2", "CR"}
    assert result["protocol"] == "vad" and result["n_samples"] == result["n_protocol"] == n_full
    # samples without a complete future: VAD does not score them
    assert result["n_ignored"] == n - n_full > 0
    assert (
        result["L2"] == {"1s": 0.0, "2s": 0.0, "3s": 0.0, "avg": 0.0} and result["CR"]["avg"] == 0.0
    )
    # 1 m to the right
    write_predictions(
        tmp_path / "right.parquet", dict(zip(es.tokens, es.gt + [1.0, 0.0], strict=True))
    )
    right = eval_plan_json(tmp_path / "right.parquet")
    assert right["L2"] == pytest.approx({"1s": 1.0, "2s": 1.0, "3s": 1.0, "avg": 1.0})
    full = es.mask.all(axis=1)
    short = {t: g for t, g in zip(es.tokens, es.gt, strict=True) if t != es.tokens[full][-1]}
    write_predictions(tmp_path / "short.parquet", short)
    with pytest.raises(
        PredictionError,
        match=f"no prediction for 1 of the {n_full} samples .*: {es.tokens[full][-1]} ",
    ):
        evaluate_predictions(str(cache), tmp_path / "short.parquet", "vad", split="train")
