"""Checkpoint evaluation on the toy cache: deterministic rows, the oracle and CSR rows against
values computed by hand, the AUPRC helper against sklearn, the history shuffle, the report files,
the CLI."""

from __future__ import annotations

import json
from functools import partial

import numpy as np
import pytest
import torch
from sklearn.metrics import average_precision_score

from riskprep.metrics import load_eval_set, score
from riskprep.store.reader import RiskCache
from riskworld_model.bench import JITTER_M, SCALING_KS, repeat_candidates
from riskworld_model.checkpoint import config_to_dict, load_model, save_checkpoint
from riskworld_model.cli import main
from riskworld_model.config import RiskWorldConfig
from riskworld_model.data import RiskCacheDataset
from riskworld_model.diagnostics import RankedCells, pri_diagnostics, temporal_order
from riskworld_model.evaluate import BASELINE_ROWS, EvalRequest, evaluate_checkpoint
from riskworld_model.inference import (
    Inference,
    ShuffleError,
    cross_scene_donors,
    derangements,
    permute_history,
    run_inference,
)
from riskworld_model.model import RiskWorld
from riskworld_model.report import format_report
from riskworld_model.stages import DIAGNOSTIC_FIELDS, EVAL_FIELDS

# one worker runs the module: `full` is built once
pytestmark = pytest.mark.xdist_group("model_eval")


@pytest.fixture(scope="module", autouse=True)
def short_timings():
    """Fewer timed forward passes in every evaluation of this module (FPS over 4 samples, the
    K-scaling medians of 2 calls): no test here checks a timing, only the rows that report them."""
    import riskworld_model.bench as bench
    import riskworld_model.evaluate as evaluate

    # evaluate_checkpoint looks both up in the evaluate module, which imports them from bench
    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(evaluate, "measure_fps", partial(bench.measure_fps, n=4, warmup=1))
        mp.setattr(
            evaluate,
            "measure_scalability",
            partial(bench.measure_scalability, iters=2, warmup=1),
        )
        yield


@pytest.fixture(scope="module")
def ckpt(toy_cache, tmp_path_factory) -> str:
    """An untrained, seeded tiny model saved as a checkpoint, with strong incoming-risk corrections
    (a large beta and a positive bridge bias) so that PRI replaces some anchors."""
    torch.manual_seed(0)
    config = RiskWorldConfig.from_spec(RiskCache(toy_cache).spec, "tiny", bridge_scale=10.0)
    model = RiskWorld(config)
    with torch.no_grad():
        model.intervention.bridge.head.bias.fill_(6.0)
    path = tmp_path_factory.mktemp("eval_ckpt") / "model.pt"
    save_checkpoint(
        path,
        {
            "model": model.state_dict(),
            "config": config_to_dict(config),
            "stage": "none",
            "step": 0,
            "done": {},
            "train": {},
            "cache": {},
        },
    )
    return str(path)


@pytest.fixture(scope="module")
def full(toy_cache, ckpt, tmp_path_factory):
    """The report with ablations and files, and its folder."""
    out = tmp_path_factory.mktemp("eval_out")
    return evaluate_checkpoint(
        EvalRequest(toy_cache, ckpt, out=str(out), write_preds=str(out / "preds"))
    ), out


@pytest.fixture(scope="module")
def plain(toy_cache, ckpt) -> dict:
    """The report without ablations."""
    return evaluate_checkpoint(EvalRequest(toy_cache, ckpt, ablations=False))


def _untimed(report: dict) -> dict:
    main_row = {k: v for k, v in report["main"].items() if k != "fps"}
    return {
        **{k: v for k, v in report.items() if k not in ("main", "scalability", "command")},
        "main": main_row,
    }


@pytest.mark.slow
def test_evaluation_is_deterministic(toy_cache, ckpt, plain, full):
    a = plain
    b = evaluate_checkpoint(EvalRequest(toy_cache, ckpt, ablations=False))
    assert _untimed(a) == _untimed(b)
    assert _untimed(a)["main"] == _untimed(full[0])["main"]
    assert _untimed(a)["references"] == _untimed(full[0])["references"]
    normal = full[0]["risk_features"][0]
    assert (normal["L2"], normal["CR"]) == (a["main"]["L2"], a["main"]["CR"])


@pytest.mark.slow
def test_oracle_row_equals_the_cand_err_minimum(toy_cache, full):
    cache = RiskCache(toy_cache, ("cand_err", "candidates", "ego_fut", "ego_fut_mask"))
    rows = [cache[int(r)] for r in cache.select(split="val", full_future=True)]
    err = np.stack([r["cand_err"] for r in rows]).astype(np.float64)  # (N, K, 3)
    best = err[:, :, 2].argmin(1)
    oracle = full[0]["references"]["oracle"]
    assert oracle["n_samples"] == len(rows) == 14
    for j, h in enumerate(("1s", "2s", "3s")):
        assert oracle["L2"][h] == pytest.approx(err[np.arange(len(rows)), best, j].mean(), abs=1e-5)
    # the same from the candidates and the GT path: mean over the 6 steps of the waypoint distance
    by_hand = np.mean(
        [
            np.linalg.norm(r["candidates"][k, :, :2] - r["ego_fut"][:, :2], axis=-1).mean()
            for r, k in zip(rows, best, strict=True)
        ]
    )
    assert oracle["L2"]["3s"] == pytest.approx(by_hand, rel=1e-6)
    assert (
        oracle["L2"]["3s"]
        <= full[0]["references"]["bcs"]["L2"]["3s"]
        <= full[0]["main"]["L2"]["3s"] + 1e-9
    )


@pytest.mark.slow
def test_csr_selects_the_anchor_and_its_row_scores_the_anchors(toy_cache, ckpt, full):
    model, _ = load_model(ckpt)
    ds = RiskCacheDataset(toy_cache, EVAL_FIELDS + DIAGNOSTIC_FIELDS, split="val")
    csr, full_pass = (run_inference(model, ds, 8, "cpu", v) for v in ("csr", "full"))
    assert (full_pass.selected != full_pass.anchor).any()  # PRI replaces: CSR differs from Full
    np.testing.assert_array_equal(csr.selected, csr.anchor)
    np.testing.assert_array_equal(csr.anchor, full_pass.anchor)
    es = load_eval_set(RiskCache(toy_cache), "val")
    expected = score(es, full_pass.paths(full_pass.anchor), "vad")
    row = next(r for r in full[0]["variants"] if r["variant"] == "csr")
    assert (row["L2"], row["CR"], row["replaced"]) == (expected["L2"], expected["CR"], 0.0)


def test_average_precision_matches_sklearn_with_ties_and_weights():
    labels = np.array([1, 0, 1, 1, 0, 0, 1, 0], bool)
    scores = np.array([0.9, 0.8, 0.8, 0.3, 0.3, 0.1, 0.05, 0.05])
    sample = np.array([0, 0, 1, 1, 2, 2, 2, 0])
    ranked = RankedCells.rank(labels, scores, sample)
    assert ranked.average_precision() == pytest.approx(
        average_precision_score(labels, scores), abs=1e-12
    )
    counts = np.array([2, 0, 3])
    assert ranked.average_precision(counts) == pytest.approx(
        average_precision_score(labels, scores, sample_weight=counts[sample]), abs=1e-12
    )
    # by hand: thresholds 0.9 (P 1, R 1/2), 0.5 (P 1/2, R 1/2), 0.1 (P 2/3, R 1)
    assert RankedCells.rank(
        np.array([1, 0, 1], bool), np.array([0.9, 0.5, 0.1]), np.zeros(3, int)
    ).average_precision() == pytest.approx(0.5 + 0.5 * 2 / 3)
    assert np.isnan(
        RankedCells.rank(np.zeros(3, bool), np.arange(3.0), np.zeros(3, int)).average_precision()
    )


def _inference(
    pred_last: np.ndarray, gt_first: np.ndarray, gt_last: np.ndarray, k: int = 1, **pri
) -> Inference:
    """An `Inference` of N samples and ``k`` candidates over 6 steps: zeros but for ``pri``."""
    n = len(pred_last)
    zeros, flags = np.zeros(n, np.int64), np.zeros(n, bool)
    steps = np.zeros((n, k, 6), np.float32)
    fields = dict(
        forecast=np.zeros((n, 3, 2, 2), np.float16),
        occ0=np.zeros((n, 2, 2), np.float16),
        triggered=flags,
        eligible=np.zeros((n, k), bool),
        constraints=np.zeros((n, k, 4), bool),
        p_csr=steps,
        p_future=steps,
        correction=steps,
        gain=steps,
        contrast=steps,
        rho_future=steps,
        rho_persistence=steps,
        risk_csr=np.zeros((n, k, 4), np.float32),
        risk_future=np.zeros((n, k, 4), np.float32),
        labelled=steps > 0,
        collides=steps > 0,
        anchor_kind=np.zeros((n, 6), np.uint8),
    )
    fields |= dict(selected=zeros, anchor=zeros, bcs_choice=zeros, oracle=zeros)
    return Inference(
        rows=np.arange(n),
        candidates=np.zeros((n, k, 6, 3), np.float32),
        pred_last=pred_last,
        gt_first=gt_first,
        gt_last=gt_last,
        **{**fields, **pri},
    )


def test_pri_diagnostics_by_hand():
    """Four samples, two candidates (the anchor is candidate 0 but in sample 3), six steps."""
    empty = np.zeros((4, 2, 2))
    anchor = np.array([0, 0, 0, 1])
    labelled = np.zeros((4, 2, 6), bool)
    labelled[..., :4] = True  # the last two steps have no label
    collides = np.zeros((4, 2, 6), bool)
    collides[1, 0, 3] = collides[2, 0, 2] = collides[2, 0, 3] = True  # anchors of samples 1, 2
    collides[3, 0, 1] = True  # candidate 0 of sample 3: not its anchor
    kind = np.zeros((4, 6), np.uint8)
    kind[1, 3], kind[2, 2], kind[2, 3] = 1, 2, 1  # sample 1 incoming, sample 2 persistent first
    rho_f = np.tile(np.arange(6, dtype=np.float32) / 10, (4, 2, 1))  # 0.0 .. 0.5 by step
    rho_c = np.full((4, 2, 6), 0.2, np.float32)
    risk_c = np.zeros((4, 2, 4), np.float32)
    risk_f = risk_c.copy()
    risk_f[0, 0, 3], risk_f[1, 0, 1], risk_f[3, 1, 0] = 0.01, 0.03, 0.005
    risk_f[3, 0, 0] = 0.9  # not the anchor of sample 3: not counted
    correction = np.zeros((4, 2, 6), np.float32)
    correction[0, 0, 2], correction[1, 0, 3], correction[2, 0, 2] = 0.5, 1.0, 0.25
    p_csr = np.where(collides, 0.6, 0.2).astype(np.float32)
    p_csr[0, 1, 0] = 0.7  # a free step p^C ranks above every collision; p^F below them
    p_future = np.where(collides, 0.8, 0.1).astype(np.float32)
    constraints = np.zeros((4, 2, 4), bool)
    constraints[1, 1] = [True, True, False, True]  # sample 1: the error-mean row fails
    constraints[2, 1] = True  # sample 2: candidate 1 eligible
    constraints[2, 0] = True  # the anchor's own rows never count
    d = pri_diagnostics(
        _inference(
            empty,
            empty > 0,
            empty > 0,
            k=2,
            anchor=anchor,
            selected=np.array([0, 0, 1, 1]),
            triggered=np.array([0, 1, 1, 0], bool),
            eligible=np.array([[0, 1], [0, 0], [0, 1], [0, 0]], bool),
            constraints=constraints,
            correction=correction,
            contrast=np.full((4, 2, 6), 0.5, np.float32),
            gain=np.full((4, 2, 6), 0.25, np.float32),
            p_csr=p_csr,
            p_future=p_future,
            rho_future=rho_f,
            rho_persistence=rho_c,
            risk_csr=risk_c,
            risk_future=risk_f,
            labelled=labelled,
            collides=collides,
            anchor_kind=kind,
        ),
        margin=0.02,
        vad={
            "scored": np.array([1, 1, 1, 0], bool),
            "anchor": np.array([0, 1, 1, 0], bool),
            "selected": np.array([0, 1, 0, 0], bool),
        },
    )
    assert d["n_samples"] == 4 and d["margin"] == 0.02
    assert (d["triggered"], d["alternative"], d["replaced"], d["anchor_corrected"]) == (
        0.5,
        0.5,
        0.25,
        0.75,
    )
    assert d["anchor_increase_mean"] == pytest.approx((0.01 + 0.03 + 0 + 0.005) / 4)
    assert d["anchor_increase_max"] == pytest.approx(0.03)
    assert d["anchor_collides"] == 0.5 and d["triggered_when_colliding"] == 1.0  # samples 1 and 2
    assert d["rho"]["colliding"] == {
        "steps": 3,
        "future": pytest.approx((0.3 + 0.2 + 0.3) / 3),
        "persistence": pytest.approx(0.2),
    }
    # free labelled anchor steps: 4 per sample over steps 0..3, minus the three colliding ones
    assert d["rho"]["free"]["steps"] == 13
    assert d["rho"]["free"]["future"] == pytest.approx((4 * (0 + 0.1 + 0.2 + 0.3) - 0.8) / 13)
    # over the 32 labelled candidate steps: b > 0 on 3 of them
    assert d["distributions"]["correction"]["positive"] == pytest.approx(3 / 32)
    assert d["distributions"]["correction"]["max"] == pytest.approx(1.0)
    assert d["distributions"]["gain"]["p50"] == pytest.approx(0.25)
    # 4 colliding of 32: p^F separates them, p^C ranks one free step above them
    rk = d["ranking"]
    assert (rk["steps"], rk["colliding"]) == (32, 4)
    assert rk["p_future"] == {"auroc": 1.0, "auprc": 1.0}
    assert rk["p_csr"]["auroc"] == pytest.approx(1 - 4 / (4 * 28))
    assert rk["p_csr"]["auprc"] == pytest.approx(
        average_precision_score(collides[labelled], p_csr[labelled])
    )
    # sample 2 replaced: its anchor collides, its replacement (candidate 1) does not
    assert d["replaced_anchors"] == {
        "n": 1,
        "anchor_collides": 1,
        "replacement_collides": 0,
        "vad": {"scored": 1, "anchor_collides": 1, "replacement_collides": 0},
    }
    kinds = d["colliding_anchors"]
    assert kinds["incoming"] == {
        "n": 1,
        "corrected": 1,
        "triggered": 1,
        "eligible": 0,
        "replaced": 0,
        "replaced_safer": 0,
    }
    assert kinds["persistent"] == {
        "n": 1,
        "corrected": 1,
        "triggered": 1,
        "eligible": 1,
        "replaced": 1,
        "replaced_safer": 1,
    }
    assert kinds["unresolved"]["n"] == 0 and kinds["all"]["n"] == 2
    assert d["constraints"] == {
        "n_triggered": 2,
        "no_riskier": 2,
        "strictly_safer": 2,
        "mean_error": 1,
        "prefix_errors": 2,
        "risk_rows": 2,
        "error_rows": 1,
        "all": 1,
    }


def test_temporal_order_scores_incoming_cells_only():
    rng = np.random.default_rng(3)
    first = rng.random((6, 4, 4)) < 0.3
    last = rng.random((6, 4, 4)) < 0.4
    # separates the incoming positives
    good = np.where(last, 0.7, 0.2) + 0.1 * rng.random((6, 4, 4))
    bad = rng.random((6, 4, 4))
    keep = np.array([0, 2, 3, 5])
    t = temporal_order(
        _inference(good, first, last), _inference(bad, first, last), keep, seed=1, draws=200
    )
    incoming = ~first[keep]
    assert t["n_cells"] == incoming.sum() and t["n_positive"] == last[keep][incoming].sum()
    assert t["chronological"] == pytest.approx(
        average_precision_score(last[keep][incoming], good[keep][incoming])
    )
    assert t["chronological"] == pytest.approx(1.0)
    assert t["shuffled"] == pytest.approx(
        average_precision_score(last[keep][incoming], bad[keep][incoming])
    )
    assert t["difference"] == pytest.approx(t["chronological"] - t["shuffled"])
    assert 0.0 <= t["ci95"][0] <= t["ci95"][1]
    assert (
        temporal_order(
            _inference(good, first, last), _inference(bad, first, last), keep, seed=1, draws=200
        )
        == t
    )


def test_history_shuffle_keeps_the_current_frame_and_moves_all_inputs_alike():
    order = derangements(50, 3, seed=0)
    assert (np.sort(order, 1) == np.arange(3)).all() and not (order == np.arange(3)).any()
    np.testing.assert_array_equal(order, derangements(50, 3, seed=0))
    frame = torch.arange(4.0)  # the value of every input is its history frame index
    inputs = {
        "risk_hist": frame.view(1, 4, 1, 1, 1).expand(2, 4, 2, 3, 3),
        "ego_hist": frame.view(1, 4, 1).expand(2, 4, 6),
        "actors": frame.view(1, 1, 4, 1).expand(2, 5, 4, 11),
        "actors_mask": frame.view(1, 1, 4).expand(2, 5, 4),
        "command": torch.tensor([0, 2]),
    }
    perm = torch.tensor([[1, 2, 0], [2, 0, 1]])
    out = permute_history(inputs, perm)
    for b in range(2):
        expected = torch.tensor([*perm[b].tolist(), 3.0])
        assert torch.equal(out["risk_hist"][b, :, 0, 0, 0], expected)
        assert torch.equal(out["ego_hist"][b, :, 0], expected)
        assert torch.equal(out["actors"][b, 4, :, 0], expected)
        assert torch.equal(out["actors_mask"][b, 0], expected)
    assert out["command"] is inputs["command"]


def test_repeated_candidates_are_shifted_copies():
    cands = torch.randn(1, 12, 6, 3)
    out = repeat_candidates(cands, 24)
    assert torch.equal(out[:, :12], cands) and torch.equal(
        repeat_candidates(cands, 6), cands[:, :6]
    )
    assert torch.allclose(out[:, 12:, :, 0], cands[..., 0] + JITTER_M)
    assert torch.equal(out[:, 12:, :, 1:], cands[..., 1:])


@pytest.mark.slow
def test_report_files_and_tables(toy_cache, full, tmp_path):
    report, out = full
    assert json.loads((out / "report.json").read_text()) == json.loads(json.dumps(report))
    md = (out / "report.md").read_text()
    c = RiskCache(toy_cache).manifest
    m = report["main"]
    main_row = f"| full | normal | {m['params'] / 1e6:.3f} | {m['fps']:.1f} | {m['L2']['1s']:.3f} |"
    assert main_row in md
    assert c["hash12"] in md and c["codebook"]["hash"][:12] in md and "stage none, step 0" in md
    assert "Privileged inputs (cache manifest): `command` (gt_future" in md  # said out loud
    for row in (
        "| oracle |",
        "| bcs | no | no | - |",
        "| zero |",
        "| shuffle | n/a |",
        "| csr | yes | no | - |",
        "| no_transport | yes | yes | no |",
        "| full | yes | yes | yes |",
        "| chronological |",
        "| 24 |",
    ):
        assert row in md
    # the toy val split has one scene of 20 of its 24 samples: no cross-scene shuffle, said so
    assert "unavailable" in report["risk_features"][2] and "one holds 20" in md
    assert [r["K"] for r in report["scalability"]["rows"]] == list(SCALING_KS)
    assert [r["risk_features"] for r in report["risk_features"]] == ["normal", "zero", "shuffle"]
    assert report["temporal_order"]["n_samples"] == 14
    assert len(report["figures"]) == 3
    for name in report["figures"]:
        assert (out / name).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and f"]({name})" in md
    assert "Table III: does each stage help?" in format_report(report)
    full_row = next(r for r in report["variants"] if r["variant"] == "full")
    # the diagnostics agree with the selections, per pass
    pri = report["pri"]
    assert set(pri) == {"full", "no_transport"}
    assert pri["full"]["replaced"] == full_row["replaced"] > 0
    no_transport = next(r for r in report["variants"] if r["variant"] == "no_transport")
    assert pri["no_transport"]["replaced"] == no_transport["replaced"]
    assert pri["full"]["n_samples"] == report["cache"]["n_split_samples"]
    assert pri["full"]["replaced_anchors"]["n"] == round(full_row["replaced"] * 24)
    for title in ("PRI diagnostics (full pass)", "PRI diagnostics (no_transport pass)"):
        assert f"## {title}" in md
    assert "| trigger fires |" in md and "| colliding anchors, incoming |" in md
    # the forecast table: the model beside persistence and constant velocity, O_0 below it
    f = report["forecast"]
    assert {"model", "no_transport", "persistence", "constant_velocity"} <= set(f)
    assert set(f["model"]) == {"1s", "2s", "3s"} and 0 <= f["current"]["bce"]
    assert "| persistence |" in md and "| constant_velocity |" in md
    # the reference planners: the rows of `riskprep baselines` scored by `riskprep eval-plan`
    from riskprep.baselines import run_baselines
    from riskprep.metrics import evaluate_predictions

    assert list(report["baselines"]) == list(BASELINE_ROWS)
    run_baselines(
        toy_cache, tmp_path, split="val", names=["go_straight", "ego_mlp"], progress=False
    )
    for name in ("go_straight", "ego_mlp"):
        scored = evaluate_predictions(toy_cache, tmp_path / f"{name}.parquet", "vad")
        assert (report["baselines"][name]["L2"], report["baselines"][name]["CR"]) == (
            scored["L2"],
            scored["CR"],
        )
    assert "| go_straight |" in md and "| RiskWorld (main row) |" in md


@pytest.mark.slow
def test_cli_eval(toy_cache, ckpt, plain, capsys):
    with pytest.raises(SystemExit) as exc:
        main(["eval", "--help"])
    assert exc.value.code == 0 and "--no-ablations" in capsys.readouterr().out
    assert main(["eval", "--cache", toy_cache, "--ckpt", ckpt, "--no-ablations"]) == 0
    text = capsys.readouterr().out
    report = plain  # evaluate_checkpoint(EvalRequest(toy_cache, ckpt, ablations=False))
    lines = text.splitlines()
    row = lines[lines.index("Table I: planning (main row)") + 2].split()
    assert row[:2] == ["full", "normal"]
    assert row[4:12] == [
        f"{report['main'][m][h]:.3f}" for m in ("L2", "CR") for h in ("1s", "2s", "3s", "avg")
    ]
    assert "Table II" not in text
    assert main(["eval", "--cache", toy_cache, "--ckpt", ckpt + ".missing", "--no-ablations"]) == 1
    assert "no such checkpoint" in capsys.readouterr().err


def test_cross_scene_donors_are_a_seeded_permutation_across_scenes():
    scenes = np.array(["a"] * 5 + ["b"] * 3 + ["c"] * 4 + ["d"] * 1 + ["e"] * 5)
    for seed in range(20):
        donors = cross_scene_donors(scenes, seed)
        # a permutation: every sample donates once
        assert sorted(donors.tolist()) == list(range(len(scenes)))
        assert (scenes[donors] != scenes).all()  # never a sample of its own scene
        np.testing.assert_array_equal(donors, cross_scene_donors(scenes, seed))
    assert len({tuple(cross_scene_donors(scenes, s)) for s in range(20)}) > 10  # the seed matters
    halves = np.array(["a", "a", "b", "b"])  # the tightest feasible case: each scene holds half
    assert (halves[cross_scene_donors(halves, 0)] != halves).all()
    with pytest.raises(ShuffleError, match="one holds 3"):
        cross_scene_donors(np.array(["a", "a", "a", "b", "c"]), 0)


@pytest.mark.slow
def test_shuffled_features_come_from_the_donor_positions(toy_cache, ckpt):
    model, _ = load_model(ckpt)
    # 44 samples of both splits in 3 scenes of 4, 20 and 20: shuffle-able, the last batch partial
    scenes = ["scene-still", "scene-train-0", "scene-straight"]
    ds = RiskCacheDataset(toy_cache, EVAL_FIELDS + DIAGNOSTIC_FIELDS, split=None, scenes=scenes)
    assert len(ds) == 44
    normal = run_inference(model, ds, 8, "cpu")
    own = run_inference(model, ds, 8, "cpu", risk_features="shuffle", donors=np.arange(len(ds)))
    # each batch got its own rows
    for field in ("selected", "anchor", "bcs_choice", "pred_last", "risk_future", "anchor_kind"):
        np.testing.assert_array_equal(getattr(own, field), getattr(normal, field), err_msg=field)
    donors = cross_scene_donors(RiskCache(toy_cache).columns["scene"][ds.rows], 0)
    shuffled = run_inference(model, ds, 8, "cpu", risk_features="shuffle", donors=donors)
    assert not np.array_equal(shuffled.pred_last, normal.pred_last)
    # the candidates stay the sample's own
    np.testing.assert_array_equal(shuffled.candidates, normal.candidates)


@pytest.mark.slow
def test_written_predictions_rescore_to_the_report_rows(toy_cache, full, capsys):
    from riskprep.cli import main as riskprep_main

    report, out = full
    rows = {
        "bcs": report["references"]["bcs"],
        "oracle": report["references"]["oracle"],
        **{r["variant"]: r for r in report["variants"]},
        **{
            f"full_{r['risk_features']}": r
            for r in report["risk_features"][1:]
            if "unavailable" not in r
        },
    }
    assert sorted(report["predictions"]["files"]) == sorted(f"{name}.parquet" for name in rows)
    for name, row in rows.items():
        assert (
            riskprep_main(
                [
                    "eval-plan",
                    "--cache",
                    toy_cache,
                    "--pred",
                    str(out / "preds" / f"{name}.parquet"),
                    "--protocol",
                    "vad",
                    "--json",
                ]
            )
            == 0
        )
        rescored = json.loads(capsys.readouterr().out)
        assert (rescored["L2"], rescored["CR"], rescored["n_samples"]) == (
            row["L2"],
            row["CR"],
            row["n_samples"],
        ), name


@pytest.mark.slow
def test_an_evaluation_opens_its_cache_once(toy_cache, ckpt, monkeypatch, tmp_path, capsys):
    """`riskworld eval` opens the cache once and hands views of it to inference, the metrics,
    the forecast references and the reference planners."""
    opened = []
    init = RiskCache.__init__

    def counted(self, path, *args, **kwargs):
        opened.append(str(path))
        init(self, path, *args, **kwargs)

    monkeypatch.setattr(RiskCache, "__init__", counted)
    argv = ["eval", "--cache", toy_cache, "--ckpt", ckpt, "--no-experiments"]
    assert main([*argv, "--out", str(tmp_path)]) == 0
    capsys.readouterr()
    report = json.loads((tmp_path / "report.json").read_text())
    assert "baselines" in report and "forecast" in report and "pri" in report  # all of it ran
    assert opened == [toy_cache]
