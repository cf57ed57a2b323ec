"""The reproduction benchmark (``make repro``): does the method reproduce the paper's orderings?

One profile (`PROFILES`) fixes a synthetic town, a cache spec, a model size, a training schedule
and the training seeds. `run_repro` writes the town, builds its cache, then per seed trains every
stage (`riskworld_model.train`) and evaluates the val split with the ablations
(`riskworld_model.evaluate`), writing every row's predictions under ``OUT/seed-<s>/preds``. The
rows are then rescored from those files (`riskprep.metrics.sample_scores`), per seed and pooled
over the seeds, with paired bootstrap 95 % CIs over samples of Full minus CSR and Full minus
No-Transport collision rates, and the paper's orderings are checked (`CHECKS`).

Nothing is tuned: the method constants (eta, tau_j, beta, the deltas, the objective weights) are
the defaults of `riskworld_model.config.RiskWorldConfig`, the loss weights those of
`riskworld_model.losses.CalibrationWeights`; no split is used to choose them, the val split only
scores.

``repro.json``: ``{"profile", "settings", "seeds": {"<seed>": S}, "pooled": S, "checks"}`` with
``S = {"rows": {"bcs": R, "csr": R, "no_transport": R, "full": R}, "risk_features": {"normal": R,
"zero": R, "shuffle": R}, ...}`` and ``R = {"L2": {"1s", "2s", "3s", "avg"}, "CR": {...},
"n_samples"}`` (CR in %, as ``riskprep eval-plan --json``); pooled adds ``"ci"``.
"""

from __future__ import annotations

import json
import time
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np

from riskprep.metrics import HORIZONS, load_eval_set, sample_scores
from riskprep.predictions import read_predictions
from riskprep.store.reader import RiskCache

ROWS = ("bcs", "csr", "no_transport", "full")
"""Table III's selections, by predictions-file name."""
FEATURE_ROWS = {"normal": "full", "zero": "full_zero", "shuffle": "full_shuffle"}
"""Table II's rows -> predictions-file name."""
CI_PAIRS = (("full", "csr"), ("full", "no_transport"))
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


PROFILES: dict[str, Profile] = {
    # 48 scenes at nuScenes-like density (about 40 annotated actors within 50 m, a cut-in per
    # scene): 36 train scenes (27 fit the network, 9 calibrate the bridge) and 12 val scenes over
    # every plan (turns, queues, jaywalkers, cut-ins); about 45 minutes on 2 CPU cores in all.
    "cpu": Profile(
        "cpu",
        scenes=48,
        density=1.0,
        blocks=(2, 2),
        town_seed=0,
        spec="cache_specs/mini.toml",
        size="tiny",
        steps=(("expert", 300), ("scorer", 600), ("evolution", 400), ("calibration", 400)),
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


def _summary(l2: np.ndarray, col: np.ndarray) -> dict[str, Any]:
    """R of per-sample (..., n, 3) L2 (m) and collision shares, pooled over every leading axis."""
    l2, col = l2.reshape(-1, 3), col.reshape(-1, 3)
    row = {
        "L2": {h: float(l2[:, i].mean()) for i, h in enumerate(HORIZONS)},
        "CR": {h: float(100.0 * col[:, i].mean()) for i, h in enumerate(HORIZONS)},
    }
    for metric in row.values():
        metric["avg"] = float(np.mean([metric[h] for h in HORIZONS]))
    return {**row, "n_samples": int(l2.shape[0])}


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


def rescore(
    cache: str, preds: Path, names: tuple[str, ...], protocol: str
) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    """name -> (n, 3) L2 and collision shares per sample of ``preds/<name>.parquet`` on the val
    split."""
    es = load_eval_set(RiskCache(cache), "val")
    out = {}
    for name in names:
        predictions = read_predictions(preds / f"{name}.parquet")
        _, l2, col = sample_scores(es, np.stack([predictions[t] for t in es.tokens]), protocol)
        out[name] = (l2, col)
    return out


def summarize(scores: list[dict[str, tuple[np.ndarray, np.ndarray]]]) -> dict[str, Any]:
    """Table III and Table II rows of per-seed rescored predictions (pooled when several seeds)."""

    def row(name: str) -> dict[str, Any]:
        return _summary(
            np.stack([s[name][0] for s in scores]), np.stack([s[name][1] for s in scores])
        )

    return {
        "rows": {name: row(name) for name in ROWS},
        "risk_features": {rf: row(name) for rf, name in FEATURE_ROWS.items()},
    }


def confidence_intervals(scores: list[dict[str, tuple[np.ndarray, np.ndarray]]]) -> dict[str, Any]:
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
    ("zeroed_features_hurt", "Table II: CR avg with zeroed features > normal (pooled)"),
    ("shuffled_features_hurt", "Table II: CR avg with shuffled features > normal (pooled)"),
    ("full_keeps_csr_l2", "Full L2 avg within 0.05 m of CSR's (pooled)"),
)
"""The orderings of the issue (paper Tables II and III), by name and statement."""


def check_orderings(seeds: dict[str, dict[str, Any]], pooled: dict[str, Any]) -> dict[str, bool]:
    """Every `CHECKS` entry -> whether the measurement shows it."""
    rows, rf = pooled["rows"], pooled["risk_features"]
    return {
        "csr_refines_bcs": rows["csr"]["CR"]["avg"] <= rows["bcs"]["CR"]["avg"]
        and rows["csr"]["L2"]["avg"] <= rows["bcs"]["L2"]["avg"] + 0.05,
        "full_beats_csr_3s_every_seed": all(
            s["rows"]["full"]["CR"]["3s"] < s["rows"]["csr"]["CR"]["3s"] for s in seeds.values()
        ),
        "full_minus_csr_3s_ci_below_0": pooled["ci"]["full_minus_csr"]["3s"]["ci95"][1] < 0,
        "full_beats_no_transport_avg": rows["full"]["CR"]["avg"]
        < rows["no_transport"]["CR"]["avg"],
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


def _seed_dir(seed: int, pri_bce: bool) -> str:
    """The folder of one seed's run, report and predictions (the town and cache are shared)."""
    return f"seed-{seed}" + ("-pri-bce" if pri_bce else "")


def _train_and_eval(
    profile: Profile, cache: str, seed: int, out: Path, device: str, pri_bce: bool
) -> dict[str, Any]:
    """Train every stage of one seed (resumable) and evaluate it with the ablations and
    predictions."""
    from riskworld_model.evaluate import EvalRequest, evaluate_checkpoint
    from riskworld_model.train import TrainConfig, train

    run = out / _seed_dir(seed, pri_bce)
    for stage, steps in profile.steps:
        train(
            TrainConfig(
                cache=cache,
                out=str(run / "run"),
                stage=stage,
                steps=steps,
                batch=profile.batch,
                lr=profile.lr,
                size=profile.size,
                seed=seed,
                workers=profile.workers,
                device=device,
                resume=True,
                pri_bce=pri_bce,
                holdout_every=profile.holdout_every,
            )
        )
    return evaluate_checkpoint(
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
    names = tuple(dict.fromkeys((*ROWS, *FEATURE_ROWS.values())))
    per_seed, reports, scores = {}, {}, []
    for seed in profile.seeds:
        reports[str(seed)] = _train_and_eval(profile, cache, seed, out, device, pri_bce)
        scores.append(
            rescore(cache, out / _seed_dir(seed, pri_bce) / "preds", names, profile.protocol)
        )
        per_seed[str(seed)] = {
            **summarize(scores[-1:]),
            "pri": reports[str(seed)]["pri"],
            "replaced": {r["variant"]: r["replaced"] for r in reports[str(seed)]["variants"]},
        }
    pooled = {**summarize(scores), "ci": confidence_intervals(scores)}
    result = {
        "profile": profile.name,
        "settings": {
            **asdict(profile),
            "device": device,
            "pri_bce": pri_bce,
            "cache": cache,
            "out": str(out),
            "constants": "RiskWorldConfig and CalibrationWeights defaults, not tuned on any split",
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
        + [str(r["n_samples"])]
    )


def _table(rows: dict[str, dict[str, Any]], label: str) -> str:
    header = [label] + [f"L2 {h}" for h in LEVELS] + [f"CR {h}" for h in LEVELS] + ["n"]
    lines = [f"| {' | '.join(header)} |", f"|{'|'.join('---' for _ in header)}|"]
    return "\n".join(lines + [f"| {name} | {' | '.join(_cells(r))} |" for name, r in rows.items()])


def format_repro(result: dict[str, Any]) -> str:
    """repro.md: settings, pooled and per-seed Tables III and II, the CIs, PRI's share, the
    checks."""
    s, pooled = result["settings"], result["pooled"]
    steps = ", ".join(f"{name} {n}" for name, n in s["steps"])
    parts = [
        f"# RiskWorld reproduction benchmark, profile {result['profile']}",
        f"- town: {s['scenes']} synthetic scenes, density {s['density']}, "
        f"blocks {s['blocks'][0]}x{s['blocks'][1]}, "
        f"seed {s['town_seed']}; spec {s['spec']}; cache {s['cache']}\n"
        f"- model {s['size']}, steps per stage: {steps}; lr {s['lr']}, batch {s['batch']}, seeds "
        f"{', '.join(map(str, s['seeds']))}; "
        f"p^F BCE in the evolution stage: {'on' if s['pri_bce'] else 'off'}; "
        + (
            f"bridge calibrated on every {s['holdout_every']}th train scene, "
            "held out of the other stages; "
            if s["holdout_every"]
            else "every stage on the whole train split; "
        )
        + f"device {s['device']}\n"
        f"- protocol {s['protocol']} on the val split; L2 in m, CR in %; "
        "every row rescored from the predictions "
        f"files under {s['out']}/seed-*/preds\n- constants: {s['constants']}\n"
        f"- wall time {result['seconds']:.0f} s",
        "## Table III, pooled over seeds\n\n"
        + _table(pooled["rows"], "selection")
        + "\n\nPRI replaced the CSR anchor on "
        + ", ".join(f"{100 * r['replaced']['full']:.1f} %" for r in result["seeds"].values())
        + " of the val samples (seeds "
        + ", ".join(result["seeds"])
        + ")",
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
    for seed, r in result["seeds"].items():
        pri = r["pri"]
        parts.append(
            f"## Seed {seed}\n\n"
            + _table(r["rows"], "selection")
            + "\n\n"
            + _table(r["risk_features"], "risk features")
            + "\n\n"
            f"PRI replaced the anchor on {100 * r['replaced']['full']:.1f} % of samples; "
            f"trigger fired on {100 * pri['triggered']:.1f} %, "
            f"an alternative was eligible on {100 * pri['alternative']:.1f} %; "
            f"the anchor collides (GT labels) on {100 * pri['anchor_collides']:.1f} %"
        )
    checks = [f"- [{'x' if result['checks'][name] else ' '}] {text}" for name, text in CHECKS]
    parts.append("## The paper's orderings\n\n" + "\n".join(checks))
    return "\n\n".join(parts) + "\n"
