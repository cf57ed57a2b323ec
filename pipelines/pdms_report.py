"""The PDM-score tables of the README: every reference planner and RiskWorld scored by
``riskprep eval-plan --protocol vad pdms`` (L2 and CR under VAD's protocol, the NAVSIM-style PDM
score and its sub-scores, docs/metrics.md) on two sources:

- **synthetic**: the val split of the town of a ``make repro`` run (``--repro``, default
  ``out/repro-cpu``): its cache, its reference planners (``baselines/``, the GT added), and its
  seed-0 RiskWorld predictions (full, CSR and BCS selections, ``seed-0/preds``);
- **real**: the real reference mini dataroot (``--real``, else ``RISKWORLD_REAL_MINI``, else
  ``../shared/data/nuscenes_mini_real``; skipped with a message when there is none), built at the
  repro's spec. It holds the 8 ``mini_train`` scenes only, so every sample is scored; ego_mlp
  trains on those same scenes, and RiskWorld is the synthetic town's seed-0 checkpoint applied as
  it is (zero-shot).

``score`` writes ``docs/results/pdms-<source>.json`` (the rows and how they were made); ``render``
turns those files into the README block ``pdms-tables``::

    python pipelines/pdms_report.py score --repro out/repro-cpu --out out/pdms
    python pipelines/pdms_report.py render docs/results/pdms-*.json --write README.md
    python pipelines/pdms_report.py render docs/results/pdms-*.json --check README.md

(``make pdms-tables`` runs the first two.)
"""

from __future__ import annotations

import argparse
import json
import shutil
import sys
from pathlib import Path

from readme_tables import ROOT, add_block_options, display_path, emit

sys.path.insert(0, str(ROOT))

BLOCK = "pdms-tables"
PAGE = "README.md"
RESULTS = ROOT / "docs" / "results"
SOURCES = ("synthetic", "real")
RISKWORLD = {"full": "riskworld_full", "csr": "riskworld_csr", "bcs": "riskworld_bcs"}
"""RiskWorld's selections scored (its predictions files -> the planner names of the table)."""
ORDER = (
    "gt",
    "oracle_candidate",
    *RISKWORLD.values(),
    "ego_mlp",
    "ctrv",
    "constant_velocity",
    "go_straight",
)
"""Row order of each table."""
NOTES = {
    "synthetic": "RiskWorld: the seed-0 checkpoint of the repro run; ego_mlp trained on the "
    "town's train split.",
    "real": "Every sample of the 8 mini_train scenes (the reference holds no other); ego_mlp "
    "trained on those same scenes (optimistic); RiskWorld: the synthetic town's seed-0 "
    "checkpoint applied zero-shot, choosing among this cache's own codebook candidates.",
}
COMMAND = (
    "make pdms-tables  # python pipelines/pdms_report.py score ...; "
    "python pipelines/pdms_report.py render docs/results/pdms-*.json --write README.md"
)


def _only_cache(folder: Path) -> Path:
    caches = sorted(p for p in folder.iterdir() if (p / "manifest.json").exists())
    if len(caches) != 1:
        raise ValueError(f"{folder}: expected one cache folder, found {len(caches)}")
    return caches[0]


def _riskworld_files(preds: Path, out: Path) -> list[Path]:
    files = []
    for stem, name in RISKWORLD.items():
        files.append(out / f"{name}.parquet")
        shutil.copyfile(preds / f"{stem}.parquet", files[-1])
    return files


def _score(source: str, cache: Path, files: list[Path], split: str | None) -> dict:
    from riskprep.metrics import evaluate_many, json_rows

    ev = evaluate_many(str(cache), files, ["vad", "pdms"], split=split)
    rows = json_rows(ev)
    manifest = json.loads((cache / "manifest.json").read_text())
    return {
        "source": source,
        "cache": cache.name,
        "content_version": manifest.get("content_version"),
        "split": split or "all",
        "rows": [r for r in rows if r["protocol"] == "vad"],
        "pdms": {r["planner"]: r for r in rows if r["protocol"] == "pdms"},
    }


def score_synthetic(repro: Path, out: Path) -> dict:
    from riskprep.baselines import run_baselines

    cache = _only_cache(repro)
    out.mkdir(parents=True, exist_ok=True)
    run_baselines(cache, out, names=["gt"], progress=False)
    files = sorted((repro / "baselines").glob("*.parquet")) + [out / "gt.parquet"]
    files += _riskworld_files(repro / "seed-0" / "preds", out)
    return _score("synthetic", cache, files, "val")


def score_real(repro: Path, dataroot: Path, out: Path, spec: Path) -> dict:
    from riskprep.baselines import run_baselines
    from riskprep.cli import main as riskprep_main
    from riskworld_model.cli import main as riskworld_main

    built = out / "cache"
    argv = ["build", "--spec", str(spec), "--dataroot", str(dataroot), "--version", "v1.0-mini"]
    if riskprep_main([*argv, "--out", str(built), "--no-progress"]) != 0:
        raise ValueError(f"building the cache of {dataroot} failed")
    cache = _only_cache(built)
    hashes = [
        json.loads((c / "manifest.json").read_text())["spec_hash"]
        for c in (cache, _only_cache(repro))
    ]
    if hashes[0] != hashes[1]:
        raise ValueError(f"{spec} is not the spec of the repro run {repro} (--spec)")
    preds = out / "preds"
    run_baselines(cache, preds, split="all", train_split="all", progress=False)
    rw = out / "riskworld"
    ckpt = repro / "seed-0" / "run" / "model.pt"
    argv = ["eval", "--cache", str(cache), "--ckpt", str(ckpt), "--split", "train"]
    if riskworld_main([*argv, "--no-experiments", "--write-preds", str(rw)]) != 0:
        raise ValueError(f"riskworld eval of {ckpt} on {cache} failed")
    files = sorted(preds.glob("*.parquet")) + _riskworld_files(rw, preds)
    return _score("real", cache, files, None)


def _run_score(args: argparse.Namespace) -> int:
    from reference_data import NUSCENES_MINI

    results = {"synthetic": score_synthetic(args.repro, args.out / "synthetic")}
    real = args.real or NUSCENES_MINI.find()
    if real is None:
        print(f"pdms_report: real source skipped: {NUSCENES_MINI.missing}", file=sys.stderr)
    else:
        results["real"] = score_real(args.repro, Path(real), args.out / "real", args.spec)
    args.results.mkdir(parents=True, exist_ok=True)
    for source, result in results.items():
        path = args.results / f"pdms-{source}.json"
        path.write_text(json.dumps(result, indent=1, sort_keys=True) + "\n")
        print(f"wrote {display_path(path)}")
    return 0


def _cell(value: float) -> str:
    return f"{value:.3f}"


def table(result: dict) -> str:
    """The markdown table of one source: L2 avg, CR avg, PDMS and its sub-scores per planner."""
    by_name = {r["planner"]: r for r in result["rows"]}
    names = [n for n in ORDER if n in by_name] + sorted(set(by_name) - set(ORDER))
    head = "| planner | L2 avg (m) | CR avg (%) | PDMS | NC | DAC | TTC | C | EP |"
    lines = [head, "|---|---|---|---|---|---|---|---|---|"]
    for name in names:
        r, p = by_name[name], result["pdms"][name]["PDMS"]
        cells = [_cell(r["L2"]["avg"]), _cell(r["CR"]["avg"])]
        cells += [_cell(p[k]) for k in ("pdms", "nc", "dac", "ttc", "c", "ep")]
        lines.append(f"| {name} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


TITLES = {
    "synthetic": "Synthetic town (`make repro`, cpu profile)",
    "real": "Real nuScenes v1.0-mini (the reference dataroot)",
}


def render(results: list[dict]) -> str:
    """The ``pdms-tables`` block: one table per source, in `SOURCES` order."""
    parts = []
    for result in sorted(results, key=lambda r: SOURCES.index(r["source"])):
        n = result["pdms"]["gt"]["n_samples"]
        parts.append(
            f"**{TITLES[result['source']]}**: split {result['split']}, {n} samples with a 3 s "
            f"future; cache `{result['cache']}`. {NOTES[result['source']]}\n\n{table(result)}"
        )
    names = sorted((r["source"] for r in results), key=SOURCES.index)
    sources = ", ".join(f"docs/results/pdms-{name}.json" for name in names)
    return "\n\n".join(parts) + f"\n\nGenerated from {sources} by `{COMMAND}`."


def _run_render(args: argparse.Namespace) -> int:
    try:
        results = [json.loads(Path(p).read_text()) for p in args.json]
    except (OSError, ValueError) as exc:
        print(f"pdms_report: error: {exc}", file=sys.stderr)
        return 1
    return emit(args, BLOCK, render(results), COMMAND, "pdms_report")


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    sub = p.add_subparsers(dest="command", required=True)
    s = sub.add_parser("score", help="score both sources, write docs/results/pdms-<source>.json")
    s.add_argument("--repro", type=Path, default=ROOT / "out" / "repro-cpu", help="repro run")
    s.add_argument("--real", type=Path, help="real v1.0-mini dataroot (default: the reference)")
    s.add_argument(
        "--spec",
        type=Path,
        default=ROOT / "cache_specs" / "mini.toml",
        help="the repro run's cache spec (default cache_specs/mini.toml, the cpu profile's)",
    )
    s.add_argument("--out", type=Path, default=ROOT / "out" / "pdms", help="work folder")
    s.add_argument("--results", type=Path, default=RESULTS, help="where the JSON files go")
    r = sub.add_parser("render", help="the README block from docs/results/pdms-*.json")
    r.add_argument("json", nargs="+", type=Path, help="pdms-<source>.json files")
    add_block_options(r, BLOCK, "the generated one")
    args = p.parse_args(argv)
    return _run_score(args) if args.command == "score" else _run_render(args)


if __name__ == "__main__":
    sys.exit(main())
