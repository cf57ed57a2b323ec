"""The reproduction benchmark (``make repro``): does the method reproduce the paper's orderings?

One profile (`PROFILES`) fixes a synthetic town, a cache spec, a model size, a training schedule
and the training seeds. `run_repro` writes the town, builds its cache, scores the reference planners
of ``riskprep baselines`` on its val split, then per seed trains every stage twice
(`riskworld_model.train`): the model with the shared evidence encoder (`riskworld_model.evidence`)
and the ablation with random evidence (``evidence = "random"``, the reading before issue 25), and
evaluates the val split with the ablations (`riskworld_model.evaluate`), writing every row's
predictions under ``OUT/seed-<s>[-random-evidence]/preds``. The rows are then rescored from those
files (`riskprep.metrics.step_scores`), per seed and pooled over the seeds, with paired bootstrap
95 % CIs over samples of Full minus CSR, No-Transport and Full with random evidence, and the paper's
orderings are checked (`CHECKS`). Every CR comes with the count of colliding steps it rests on. The
PRI diagnostics (`riskworld_model.diagnostics.pri_diagnostics`) of the Full, No-Transport and
random-evidence passes and the forecast table (`riskworld_model.forecast`) are given per seed and
pooled over the seeds (the passes of every seed concatenated).

Nothing is tuned on the val split: the method constants (eta, tau_j, beta, the deltas, the objective
weights) are the defaults of `riskworld_model.config.RiskWorldConfig`, the loss weights those of
`riskworld_model.losses.CalibrationWeights`; where a default was chosen by measurement, that
measurement was made on a development town of another seed (docs/model.md, "The method's effect");
the val split only scores.

``repro.json``: ``{"profile", "settings", "seeds": {"<seed>": S}, "pooled": S, "checks"}`` with
``S = {"rows": {"bcs": R, "csr": R, "no_transport": R, "full": R, "full_random_evidence": R},
"risk_features": {"normal": R, "zero": R, "shuffle": R}, "diagnostics": {"full": D,
"no_transport": D, "random_evidence": D}, "forecast": F, ...}``, ``R = {"L2": {"1s", "2s", "3s",
"avg"}, "CR": {...}, "colliding_steps": {"1s", "2s", "3s"}, "n_samples"}`` (CR in %, as ``riskprep
eval-plan --json``), D a `pri_diagnostics` dict and F a `riskworld_model.forecast.forecast_table`
(``model``, ``no_transport``, ``persistence``, ``constant_velocity`` at ``1s`` / ``2s`` /
``3s``); pooled adds ``"ci"`` and ``"baselines"`` (name -> R).
"""

from __future__ import annotations

import json
import time
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np

from riskprep.metrics import HORIZONS, horizon_values, load_eval_set, step_scores
from riskprep.predictions import read_predictions
from riskprep.store.reader import RiskCache

ROWS = ("bcs", "csr", "no_transport", "full", "full_random_evidence")
"""Table III's selections, by name: predictions files of the shared-evidence run, and
``full_random_evidence``, the ``full.parquet`` of the random-evidence run."""
RANDOM_EVIDENCE = "full_random_evidence"
FEATURE_ROWS = {"normal": "full", "zero": "full_zero", "shuffle": "full_shuffle"}
"""Table II's rows -> predictions-file name."""
CI_PAIRS = (("full", "csr"), ("full", "no_transport"), ("full", RANDOM_EVIDENCE))
DIAGNOSTIC_PASSES = ("full", "no_transport", "random_evidence")
"""The passes whose PRI diagnostics the report gives (``random_evidence``: the full pass of the
random-evidence run)."""
BOOTSTRAP_DRAWS = 2000
LEVELS = ("1s", "2s", "3s", "avg")


@dataclass(frozen=True)
class Profile:
    """A reproduction setting.

    Attributes:
        name: ``cpu`` or ``gpu``.
        scenes, density, blocks, town_seed: the synthetic town (`riskprep.synthetic.SynthConfig`).
        spec: cache spec, relative to the repository root.
        size: named model size (`riskworld_model.config.SIZES`).
        steps: (stage, optimizer steps) in training order.
        lr: AdamW learning rate. batch: global batch size.
        seeds: training seeds (weights and batch order).
        holdout_every: every k-th train scene calibrates the bridge only
            (`riskworld_model.train.TrainConfig.holdout_every`; 0: off).
        workers: cache-build and DataLoader workers.
        protocol: planning-metric protocol of every row.
        val_fraction: share of the town's scenes in the val split.
        calibration_lr: AdamW learning rate of the calibration stage (the paper's 1e-4).
    """

    name: str
    scenes: int
    density: float
    blocks: tuple[int, int]
    town_seed: int
    spec: str
    size: str
    steps: tuple[tuple[str, int], ...]
    lr: float
    batch: int
    seeds: tuple[int, ...]
    holdout_every: int = 4
    workers: int = 2
    protocol: str = "vad"
    val_fraction: float = 0.25
    calibration_lr: float = 1e-4


PROFILES: dict[str, Profile] = {
    # 72 scenes at nuScenes-like density (about 40 annotated actors within 50 m, a cut-in per
    # scene): 36 train scenes (27 fit the network, 9 calibrate the bridge) and 36 val scenes over
    # every plan (turns, queues, jaywalkers, cut-ins): 1,224 val samples with a complete future,
    # so that one colliding step of one sample moves CR by 0.014 points per seed (Full - CSR in
    # the paper: 0.03); two models per seed (shared and random evidence).
    "cpu": Profile(
        "cpu",
        scenes=72,
        val_fraction=0.5,
        density=1.0,
        blocks=(2, 2),
        town_seed=0,
        spec="cache_specs/mini.toml",
        size="tiny",
        # calibration at the paper's 1e-4 needs ten times the 400 steps it had at 1e-3: measured
        # on a development town (seed 1), 400 steps at 1e-4 leave the bridge's gain at its
        # initialization, 4,000 at 1e-4 and 400 at 1e-3 reach the same bridge (docs/model.md)
        steps=(("expert", 300), ("scorer", 600), ("evolution", 400), ("calibration", 4000)),
        lr=1e-3,
        batch=16,
        seeds=(0, 1, 2),
    ),
    # the paper's input scale and model size, a larger town and a longer schedule (a GPU's work)
    "gpu": Profile(
        "gpu",
        scenes=80,
        density=1.0,
        blocks=(3, 3),
        town_seed=0,
        spec="cache_specs/nuscenes_drf.toml",
        size="paper",
        steps=(("expert", 3000), ("scorer", 4000), ("evolution", 3000), ("calibration", 4000)),
        lr=3e-4,
        batch=16,
        seeds=(0, 1, 2),
        workers=8,
    ),
}


def _summary(l2: np.ndarray, col: np.ndarray, steps: np.ndarray) -> dict[str, Any]:
    """R of per-sample (..., n, 3) L2 (m) and collision shares and (..., n, 6) per-step collision
    flags, pooled over every leading axis; ``colliding_steps`` counts the flagged steps up to each
    horizon (what each CR rests on)."""
    l2, col, steps = l2.reshape(-1, 3), col.reshape(-1, 3), steps.reshape(-1, steps.shape[-1])
    row = {
        "L2": {h: float(l2[:, i].mean()) for i, h in enumerate(HORIZONS)},
        "CR": {h: float(100.0 * col[:, i].mean()) for i, h in enumerate(HORIZONS)},
    }
    for metric in row.values():
        metric["avg"] = float(np.mean([metric[h] for h in HORIZONS]))
    colliding = {h: int(steps[:, :k].sum()) for h, k in HORIZONS.items()}
    return {**row, "colliding_steps": colliding, "n_samples": int(l2.shape[0])}


def _with_avg(x: np.ndarray) -> np.ndarray:
    """(..., 3) per-horizon values -> (..., 4) with their mean appended (the ``avg`` level)."""
    return np.concatenate([x, x.mean(-1, keepdims=True)], axis=-1)


def paired_bootstrap_ci(
    a: np.ndarray, b: np.ndarray, draws: int = BOOTSTRAP_DRAWS, seed: int = 0
) -> dict[str, Any]:
    """Paired bootstrap over samples of mean(a - b), pooled over seeds.

    Args:
        a, b: (S, n, 4) per-seed, per-sample collision shares at 1 / 2 / 3 s and their mean.

    Returns:
        per level: the difference in percentage points, the 2.5 / 97.5 percentiles of ``draws``
        resamples of the n samples (the same resample for every seed and for a and b).
    """
    diff = 100.0 * (a - b).mean(axis=0)  # (n, 4): the seed mean of each sample's difference
    rng = np.random.default_rng(seed)
    n = diff.shape[0]
    boot = np.stack([diff[rng.integers(0, n, n)].mean(axis=0) for _ in range(draws)])  # (draws, 4)
    lo, hi = np.percentile(boot, [2.5, 97.5], axis=0)
    return {
        level: {"difference": float(diff[:, i].mean()), "ci95": [float(lo[i]), float(hi[i])]}
        for i, level in enumerate(LEVELS)
    } | {"draws": draws, "seed": seed, "n_samples": n}


Scores = dict[str, tuple[np.ndarray, np.ndarray, np.ndarray]]
"""name -> (n, 3) L2 (m), (n, 3) collision shares per sample, (n, 6) bool per-step collisions."""


def rescore(cache: str, preds: dict[str, Path], protocol: str) -> Scores:
    """`Scores` of the predictions files ``preds`` (name -> file) on the val split."""
    es = load_eval_set(RiskCache(cache), "val")
    out = {}
    for name, path in preds.items():
        predictions = read_predictions(path)
        s = step_scores(es, np.stack([predictions[t] for t in es.tokens]), protocol)
        out[name] = (horizon_values(s.l2, protocol), horizon_values(s.col, protocol), s.col)
    return out


def _row(scores: list[Scores], name: str) -> dict[str, Any]:
    return _summary(*(np.stack([s[name][i] for s in scores]) for i in range(3)))


def summarize(scores: list[Scores]) -> dict[str, Any]:
    """Table III and Table II rows of per-seed rescored predictions (pooled when several seeds)."""
    return {
        "rows": {name: _row(scores, name) for name in ROWS},
        "risk_features": {rf: _row(scores, name) for rf, name in FEATURE_ROWS.items()},
    }


def confidence_intervals(scores: list[Scores]) -> dict[str, Any]:
    """`paired_bootstrap_ci` of the collision rates of each pair in `CI_PAIRS`."""
    col = {name: _with_avg(np.stack([s[name][1] for s in scores])) for name in ROWS}
    return {f"{a}_minus_{b}": paired_bootstrap_ci(col[a], col[b]) for a, b in CI_PAIRS}


CHECKS: tuple[tuple[str, str], ...] = (
    (
        "csr_refines_bcs",
        "CSR anchor CR avg <= BCS choice CR avg and CSR L2 avg <= BCS L2 avg + 0.05 m (pooled)",
    ),
    ("full_beats_csr_3s_every_seed", "Full CR 3 s < CSR CR 3 s in every seed"),
    (
        "full_minus_csr_3s_ci_below_0",
        "pooled paired-bootstrap 95 % CI of Full - CSR CR 3 s entirely below 0",
    ),
    ("full_beats_no_transport_avg", "Full CR avg < No-Transport CR avg (pooled)"),
    ("no_transport_within_csr", "No-Transport CR avg <= CSR CR avg (pooled)"),
    (
        "trained_evidence_beats_random",
        "Full CR avg with the trained (shared) evidence < with random evidence (pooled)",
    ),
    ("zeroed_features_hurt", "Table II: CR avg with zeroed features > normal (pooled)"),
    ("shuffled_features_hurt", "Table II: CR avg with shuffled features > normal (pooled)"),
    ("full_keeps_csr_l2", "Full L2 avg within 0.05 m of CSR's (pooled)"),
)
"""The orderings of the issue (paper Tables II and III), by name and statement."""


def check_orderings(seeds: dict[str, dict[str, Any]], pooled: dict[str, Any]) -> dict[str, bool]:
    """Every `CHECKS` entry -> whether the measurement shows it."""
    rows, rf = pooled["rows"], pooled["risk_features"]

    def cr(name: str) -> float:
        return rows[name]["CR"]["avg"]

    return {
        "csr_refines_bcs": cr("csr") <= cr("bcs")
        and rows["csr"]["L2"]["avg"] <= rows["bcs"]["L2"]["avg"] + 0.05,
        "full_beats_csr_3s_every_seed": all(
            s["rows"]["full"]["CR"]["3s"] < s["rows"]["csr"]["CR"]["3s"] for s in seeds.values()
        ),
        "full_minus_csr_3s_ci_below_0": pooled["ci"]["full_minus_csr"]["3s"]["ci95"][1] < 0,
        "full_beats_no_transport_avg": cr("full") < cr("no_transport"),
        "no_transport_within_csr": cr("no_transport") <= cr("csr"),
        "trained_evidence_beats_random": cr("full") < cr(RANDOM_EVIDENCE),
        "zeroed_features_hurt": rf["zero"]["CR"]["avg"] > rf["normal"]["CR"]["avg"],
        "shuffled_features_hurt": rf["shuffle"]["CR"]["avg"] > rf["normal"]["CR"]["avg"],
        "full_keeps_csr_l2": abs(rows["full"]["L2"]["avg"] - rows["csr"]["L2"]["avg"]) <= 0.05,
    }


def _prepare(profile: Profile, out: Path, root: Path) -> str:
    """Write the town and build its cache (resumed when present); returns the cache path."""
    from riskprep.build import BuildRequest, build_cache
    from riskprep.synthetic import SynthConfig, write_dataroot

    dataroot = out / "synth"
    config = SynthConfig(
        scenes=profile.scenes,
        seed=profile.town_seed,
        density=profile.density,
        blocks=profile.blocks,
        val_fraction=profile.val_fraction,
    )
    if not (dataroot / config.version / "scene.json").exists():
        write_dataroot(dataroot, config, progress=True)
    summary = build_cache(
        BuildRequest(
            spec_path=root / profile.spec,
            dataroot=dataroot,
            version=config.version,
            out=str(out),
            workers=profile.workers,
        )
    )
    return summary.cache


def _seed_dir(seed: int, pri_bce: bool, evidence: str = "shared") -> str:
    """The folder of one seed's run, report and predictions (the town and cache are shared)."""
    return (
        f"seed-{seed}"
        + ("-random-evidence" if evidence == "random" else "")
        + ("-pri-bce" if pri_bce else "")
    )


def _train_and_eval(
    profile: Profile, cache: str, seed: int, out: Path, device: str, pri_bce: bool, evidence: str
):
    """Train every stage of one seed (resumable) and evaluate it with the ablations and
    predictions; returns the `riskworld_model.evaluate.Evaluation`."""
    from riskworld_model.evaluate import EvalRequest, evaluate
    from riskworld_model.train import TrainConfig, train

    run = out / _seed_dir(seed, pri_bce, evidence)
    for stage, steps in profile.steps:
        train(
            TrainConfig(
                cache=cache,
                out=str(run / "run"),
                stage=stage,
                steps=steps,
                batch=profile.batch,
                lr=profile.lr,
                calibration_lr=profile.calibration_lr,
                size=profile.size,
                seed=seed,
                workers=profile.workers,
                device=device,
                resume=True,
                pri_bce=pri_bce,
                holdout_every=profile.holdout_every,
                evidence=evidence,
            )
        )
    return evaluate(
        EvalRequest(
            cache=cache,
            ckpt=str(run / "run" / "model.pt"),
            protocol=profile.protocol,
            experiments=False,
            device=device,
            seed=seed,
            out=str(run / "report"),
            write_preds=str(run / "preds"),
        )
    )


def _baselines(cache: str, out: Path, protocol: str) -> dict[str, Any]:
    """Table I's context: the reference planners of ``riskprep baselines`` on the val split (one
    set, ``ego_mlp`` with seed 0), rescored like the rows."""
    from riskprep.baselines import run_baselines
    from riskworld_model.evaluate import BASELINE_ROWS

    run_baselines(cache, out, split="val", names=BASELINE_ROWS, progress=False)
    scores = rescore(cache, {n: out / f"{n}.parquet" for n in BASELINE_ROWS}, protocol)
    return {name: _row([scores], name) for name in BASELINE_ROWS}


def _concat(runs: list) -> Any:
    """The frozen dataclasses ``runs`` (one per seed) as one, every field concatenated."""
    first = runs[0]
    return type(first)(
        **{f: np.concatenate([getattr(r, f) for r in runs]) for f in first.__dataclass_fields__}
    )


def _diagnostics(evaluations: list[tuple[Any, Any]]) -> dict[str, Any]:
    """`DIAGNOSTIC_PASSES` -> pri_diagnostics of the passes of every (shared, random) evaluation
    pair concatenated, and the forecast table of the shared runs' passes."""
    from riskworld_model.diagnostics import pri_diagnostics
    from riskworld_model.evaluate import model_forecasts
    from riskworld_model.forecast import forecast_table

    sources = {
        "full": [(e.passes["full"], e.vad["full"]) for e, _ in evaluations],
        "no_transport": [(e.passes["no_transport"], e.vad["no_transport"]) for e, _ in evaluations],
        "random_evidence": [(r.passes["full"], r.vad["full"]) for _, r in evaluations],
    }
    margin = evaluations[0][0].report["pri"]["full"]["margin"]
    diagnostics = {
        name: pri_diagnostics(
            _concat([p for p, _ in pairs]),
            margin,
            {k: np.concatenate([v[k] for _, v in pairs]) for k in pairs[0][1]},
        )
        for name, pairs in sources.items()
    }
    passes = {
        name: _concat([e.passes[name] for e, _ in evaluations]) for name in ("full", "no_transport")
    }
    forecast = forecast_table(
        _concat([e.references for e, _ in evaluations]),
        model_forecasts(passes),
        passes["full"].occ0,
    )
    return {"diagnostics": diagnostics, "forecast": forecast}


def run_repro(
    profile: Profile,
    out: Path,
    report: Path,
    root: Path,
    device: str = "cpu",
    pri_bce: bool = False,
) -> dict[str, Any]:
    """The whole benchmark (see the module docstring); writes ``report/repro.md`` and
    ``report/repro.json``."""
    t0 = time.perf_counter()
    cache = _prepare(profile, out, root)
    baselines = _baselines(cache, out / "baselines", profile.protocol)
    names = tuple(dict.fromkeys((*ROWS[:-1], *FEATURE_ROWS.values())))
    per_seed, evaluations, scores = {}, [], []
    for seed in profile.seeds:
        pair = tuple(
            _train_and_eval(profile, cache, seed, out, device, pri_bce, evidence)
            for evidence in ("shared", "random")
        )
        evaluations.append(pair)
        preds = out / _seed_dir(seed, pri_bce) / "preds"
        random_preds = out / _seed_dir(seed, pri_bce, "random") / "preds"
        scores.append(
            rescore(
                cache,
                {
                    **{n: preds / f"{n}.parquet" for n in names},
                    RANDOM_EVIDENCE: random_preds / "full.parquet",
                },
                profile.protocol,
            )
        )
        shared, random = pair
        per_seed[str(seed)] = {
            **summarize(scores[-1:]),
            **_diagnostics([pair]),
            "replaced": {
                **{r["variant"]: r["replaced"] for r in shared.report["variants"]},
                RANDOM_EVIDENCE: random.report["main"]["replaced"],
            },
        }
    pooled = {
        **summarize(scores),
        **_diagnostics(evaluations),
        "ci": confidence_intervals(scores),
        "baselines": baselines,
    }
    result = {
        "profile": profile.name,
        "settings": {
            **asdict(profile),
            "device": device,
            "pri_bce": pri_bce,
            "cache": cache,
            "out": str(out),
            "constants": "RiskWorldConfig and CalibrationWeights defaults, not tuned on the val "
            "split",
        },
        "seeds": per_seed,
        "pooled": pooled,
        "seconds": round(time.perf_counter() - t0, 1),
    }
    result["checks"] = check_orderings(per_seed, pooled)
    report.mkdir(parents=True, exist_ok=True)
    (report / "repro.json").write_text(json.dumps(result, indent=2) + "\n")
    (report / "repro.md").write_text(format_repro(result))
    return result


def _cells(r: dict[str, Any]) -> list[str]:
    return (
        [f"{r['L2'][h]:.3f}" for h in LEVELS]
        + [f"{r['CR'][h]:.3f}" for h in LEVELS]
        + [str(r["colliding_steps"]["3s"]), str(r["n_samples"])]
    )


def _table(rows: dict[str, dict[str, Any]], label: str) -> str:
    header = (
        [label]
        + [f"L2 {h}" for h in LEVELS]
        + [f"CR {h}" for h in LEVELS]
        + ["colliding steps (3 s)", "n"]
    )
    lines = [f"| {' | '.join(header)} |", f"|{'|'.join('---' for _ in header)}|"]
    return "\n".join(lines + [f"| {name} | {' | '.join(_cells(r))} |" for name, r in rows.items()])


def _markdown(title: str, header: list[str], rows: list[list[str]], note: str) -> str:
    lines = [f"| {' | '.join(header)} |", f"|{'|'.join('---' for _ in header)}|"]
    lines += [f"| {' | '.join(r)} |" for r in rows]
    return f"### {title}\n\n" + "\n".join(lines) + (f"\n\n{note}" if note else "")


def format_repro(result: dict[str, Any]) -> str:
    """repro.md: settings, Table I's context, pooled and per-seed Tables III and II, the CIs, the
    PRI diagnostics and the forecast table, the checks."""
    from riskworld_model.report import forecast_table_rows, pri_table

    s, pooled = result["settings"], result["pooled"]
    steps = ", ".join(f"{name} {n}" for name, n in s["steps"])
    parts = [
        f"# RiskWorld reproduction benchmark, profile {result['profile']}",
        f"- town: {s['scenes']} synthetic scenes ({100 * s['val_fraction']:.0f} % val), density "
        f"{s['density']}, blocks {s['blocks'][0]}x{s['blocks'][1]}, "
        f"seed {s['town_seed']}; spec {s['spec']}; cache {s['cache']}\n"
        f"- model {s['size']}, steps per stage: {steps}; lr {s['lr']} (calibration "
        f"{s['calibration_lr']}), batch {s['batch']}, seeds "
        f"{', '.join(map(str, s['seeds']))}; "
        f"p^F BCE in the evolution stage: {'on' if s['pri_bce'] else 'off'}; "
        + (
            f"bridge calibrated on every {s['holdout_every']}th train scene, "
            "held out of the other stages; "
            if s["holdout_every"]
            else "every stage on the whole train split; "
        )
        + f"device {s['device']}\n"
        f"- protocol {s['protocol']} on the val split; L2 in m, CR in %; colliding steps: the "
        "(sample, step) collisions up to 3 s the 3 s CR rests on, summed over the seeds; "
        "every row rescored from the predictions "
        f"files under {s['out']}/seed-*/preds\n- constants: {s['constants']}\n"
        f"- wall time {result['seconds']:.0f} s",
        "## Table I in context: the trained planner beside the reference planners, pooled\n\n"
        + _table(
            {
                "RiskWorld (full)": pooled["rows"]["full"],
                "CSR anchor": pooled["rows"]["csr"],
                **pooled["baselines"],
            },
            "planner",
        )
        + "\n\nthe reference planners of `riskprep baselines` on the same val split "
        "(one set; their colliding steps and n are of that one set)",
        "## Table III, pooled over seeds\n\n"
        + _table(pooled["rows"], "selection")
        + "\n\nfull_random_evidence: Full of a model trained with `evidence = random` (the "
        "evidence encoder keeps its seeded initialization, CSR does not read it). PRI replaced "
        "the CSR anchor on "
        + ", ".join(f"{100 * r['replaced']['full']:.1f} %" for r in result["seeds"].values())
        + " of the val samples (seeds "
        + ", ".join(result["seeds"])
        + "); with random evidence on "
        + ", ".join(
            f"{100 * r['replaced'][RANDOM_EVIDENCE]:.1f} %" for r in result["seeds"].values()
        ),
        "## Table II (variant full), pooled over seeds\n\n"
        + _table(pooled["risk_features"], "risk features"),
    ]
    ci_lines = ["| difference (pp) | level | estimate | 95 % CI |", "|---|---|---|---|"]
    for pair, ci in pooled["ci"].items():
        ci_lines += [
            f"| {pair.replace('_minus_', ' - ')} | {level} | {ci[level]['difference']:+.3f} | "
            f"[{ci[level]['ci95'][0]:+.3f}, {ci[level]['ci95'][1]:+.3f}] |"
            for level in ("3s", "avg")
        ]
    first = next(iter(pooled["ci"].values()))
    parts.append(
        "## Paired bootstrap over samples, pooled over seeds\n\n"
        + "\n".join(ci_lines)
        + f"\n\n{first['draws']} draws of the {first['n_samples']} val samples "
        "(the same draw for every seed and both rows); "
        "collision-rate differences in percentage points"
    )
    parts.append(
        "## Diagnostics, pooled over seeds\n\n"
        + "\n\n".join(_markdown(*pri_table(name, d)) for name, d in pooled["diagnostics"].items())
        + "\n\n"
        + _markdown(*forecast_table_rows(pooled["forecast"]))
    )
    for seed, r in result["seeds"].items():
        pri = r["diagnostics"]["full"]
        incoming = pri["colliding_anchors"]["incoming"]
        parts.append(
            f"## Seed {seed}\n\n"
            + _table(r["rows"], "selection")
            + "\n\n"
            + _table(r["risk_features"], "risk features")
            + "\n\n"
            f"PRI replaced the anchor on {100 * r['replaced']['full']:.1f} % of samples; "
            f"trigger fired on {100 * pri['triggered']:.1f} %, "
            f"an alternative was eligible on {100 * pri['alternative']:.1f} %; "
            f"the anchor collides (GT labels) on {100 * pri['anchor_collides']:.1f} %; "
            f"{incoming['n']} val samples have an incoming-risk collision of the CSR anchor "
            f"(PRI replaced {incoming['replaced']}, {incoming['replaced_safer']} by a safer "
            "candidate)"
        )
    checks = [f"- [{'x' if result['checks'][name] else ' '}] {text}" for name, text in CHECKS]
    parts.append("## The paper's orderings\n\n" + "\n".join(checks))
    return "\n\n".join(parts) + "\n"
