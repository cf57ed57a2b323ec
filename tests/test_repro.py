"""The reproduction benchmark's arithmetic: rescoring from predictions files, pooling over seeds,
the paired bootstrap over samples and the ordering checks, against hand-computed values."""

from __future__ import annotations

import copy

import numpy as np
import pytest

from riskprep.metrics import load_eval_set
from riskprep.predictions import write_predictions
from riskprep.store.reader import RiskCache
from riskworld_model.repro import (
    CHECKS,
    PROFILES,
    check_orderings,
    confidence_intervals,
    paired_bootstrap_ci,
    rescore,
    summarize,
)


def test_rescoring_the_gt_and_a_shifted_gt(toy_cache, tmp_path):
    es = load_eval_set(RiskCache(toy_cache), "val")
    write_predictions(tmp_path / "gt.parquet", dict(zip(es.tokens.tolist(), es.gt, strict=True)))
    write_predictions(
        tmp_path / "right.parquet", dict(zip(es.tokens.tolist(), es.gt + [1.0, 0.0], strict=True))
    )
    scores = rescore(toy_cache, {n: tmp_path / f"{n}.parquet" for n in ("gt", "right")}, "vad")
    full = int(es.mask.all(1).sum())
    for name, l2 in (("gt", 0.0), ("right", 1.0)):
        assert scores[name][0].shape == scores[name][1].shape == (full, 3)
        assert scores[name][2].shape == (full, 6) and scores[name][2].dtype == bool
        np.testing.assert_allclose(scores[name][0], l2, atol=1e-12)
    assert (scores["gt"][1] == 0).all() and not scores["gt"][2].any()  # the GT never collides


def _seed(rng, n=50):
    """Random per-sample scores of every row, the collision shares made from per-step flags."""
    names = ("bcs", "csr", "no_transport", "full", "full_random_evidence", "full_zero")
    out = {}
    for k in (*names, "full_shuffle"):
        steps = rng.uniform(size=(n, 6)) < 0.05
        col = np.stack([steps[:, :h].mean(1) for h in (2, 4, 6)], axis=1)
        out[k] = (rng.uniform(0, 3, (n, 3)), col, steps)
    return out


def test_pooled_rows_are_the_means_of_the_seed_rows():
    rng = np.random.default_rng(0)
    seeds = [_seed(rng), _seed(rng)]
    pooled, one, two = summarize(seeds), summarize(seeds[:1]), summarize(seeds[1:])
    for table in ("rows", "risk_features"):
        for name, row in pooled[table].items():
            assert row["n_samples"] == 100 and one[table][name]["n_samples"] == 50
            for metric in ("L2", "CR"):
                for h in ("1s", "2s", "3s", "avg"):
                    assert row[metric][h] == pytest.approx(
                        (one[table][name][metric][h] + two[table][name][metric][h]) / 2
                    )
    col, steps = seeds[0]["full"][1], seeds[0]["full"][2]
    assert one["rows"]["full"]["CR"]["3s"] == pytest.approx(100 * col[:, 2].mean())
    # the colliding steps a CR rests on: the flagged steps up to each horizon, summed over seeds
    assert one["rows"]["full"]["colliding_steps"] == {
        "1s": int(steps[:, :2].sum()),
        "2s": int(steps[:, :4].sum()),
        "3s": int(steps.sum()),
    }
    assert pooled["rows"]["full"]["colliding_steps"]["3s"] == int(
        seeds[0]["full"][2].sum() + seeds[1]["full"][2].sum()
    )
    assert one["risk_features"]["zero"]["L2"]["avg"] == pytest.approx(
        seeds[0]["full_zero"][0].mean()
    )


def test_paired_bootstrap_by_hand():
    a = np.zeros((2, 40, 4))
    a[:, :10] = 1.0  # a collides on a quarter of the samples, b never: +25 points
    b = np.zeros_like(a)
    ci = paired_bootstrap_ci(a, b, draws=500, seed=1)
    assert ci["3s"]["difference"] == pytest.approx(25.0)
    lo, hi = ci["3s"]["ci95"]
    assert 5 < lo < 25 < hi < 45  # binomial spread of a 1/4 share over 40 samples (sd 6.8 points)
    same = paired_bootstrap_ci(a + 0.5, a, draws=50, seed=1)  # a constant difference has no spread
    assert same["avg"] == {
        "difference": pytest.approx(50.0),
        "ci95": [pytest.approx(50.0), pytest.approx(50.0)],
    }
    assert paired_bootstrap_ci(a, b, draws=500, seed=1) == ci  # seeded
    # the pairing: a difference that cancels within each sample has no spread although a and b vary
    varied = np.random.default_rng(0).uniform(size=(3, 40, 4))
    assert paired_bootstrap_ci(varied, varied, draws=50)["3s"]["ci95"] == [0.0, 0.0]


def test_confidence_intervals_use_the_seed_mean_of_each_sample():
    rng = np.random.default_rng(2)
    seeds = [_seed(rng), _seed(rng)]
    ci = confidence_intervals(seeds)
    full = np.stack([s["full"][1] for s in seeds])
    csr = np.stack([s["csr"][1] for s in seeds])
    assert ci["full_minus_csr"]["3s"]["difference"] == pytest.approx(
        100 * (full - csr)[..., 2].mean()
    )
    assert ci["full_minus_csr"]["avg"]["difference"] == pytest.approx(100 * (full - csr).mean())
    assert set(ci) == {
        "full_minus_csr",
        "full_minus_no_transport",
        "full_minus_full_random_evidence",
    }


def test_ordering_checks_follow_the_numbers():
    rng = np.random.default_rng(3)
    seeds = [_seed(rng), _seed(rng)]
    per_seed = {str(i): summarize([s]) for i, s in enumerate(seeds)}
    pooled = {**summarize(seeds), "ci": confidence_intervals(seeds)}
    checks = check_orderings(per_seed, pooled)
    assert list(checks) == [name for name, _ in CHECKS]
    better = copy.deepcopy(pooled)
    better["risk_features"]["zero"]["CR"]["avg"] = (
        pooled["risk_features"]["normal"]["CR"]["avg"] + 1
    )
    better["rows"]["full"]["CR"]["avg"] = (
        min(pooled["rows"][n]["CR"]["avg"] for n in ("no_transport", "full_random_evidence")) - 1
    )
    better["ci"]["full_minus_csr"]["3s"]["ci95"] = [-2.0, -0.5]
    shown = check_orderings(per_seed, better)
    assert (
        shown["zeroed_features_hurt"]
        and shown["full_beats_no_transport_avg"]
        and shown["full_minus_csr_3s_ci_below_0"]
        and shown["trained_evidence_beats_random"]
    )
    tied = copy.deepcopy(better)
    tied["rows"]["no_transport"]["CR"]["avg"] = tied["rows"]["csr"]["CR"]["avg"]
    assert check_orderings(per_seed, tied)["no_transport_within_csr"]  # a tie is within
    tied["rows"]["no_transport"]["CR"]["avg"] += 0.01
    assert not check_orderings(per_seed, tied)["no_transport_within_csr"]
    worse = copy.deepcopy(better)
    worse["ci"]["full_minus_csr"]["3s"]["ci95"] = [-2.0, 0.1]
    assert not check_orderings(per_seed, worse)["full_minus_csr_3s_ci_below_0"]
    # a tie is no improvement
    per_seed["1"]["rows"]["full"]["CR"]["3s"] = per_seed["1"]["rows"]["csr"]["CR"]["3s"]
    assert not check_orderings(per_seed, better)["full_beats_csr_3s_every_seed"]


def test_profiles_train_every_stage_in_order():
    from riskworld_model.stages import STAGES

    for profile in PROFILES.values():
        assert [name for name, _ in profile.steps] == list(STAGES)
        assert len(profile.seeds) == 3
