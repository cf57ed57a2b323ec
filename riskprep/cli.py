"""The ``riskprep`` console script: one subcommand per pipeline stage, each a thin wrapper."""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from riskprep.commands import Command, int_pair, print_json_line, run
from riskprep.errors import InputError


def _add_synth(p: argparse.ArgumentParser) -> None:
    p.add_argument("--out", required=True, type=Path, help="dataroot folder to write")
    p.add_argument("--scenes", type=int, default=8, help="number of 20 s scenes (default 8)")
    p.add_argument("--seed", type=int, default=0, help="random seed (default 0)")
    p.add_argument(
        "--density",
        type=float,
        default=0.5,
        help="actor density; 1.0 is nuScenes-like, ~40 actors within 50 m (default 0.5)",
    )
    p.add_argument(
        "--version",
        default="v1.0-trainval",
        help="version folder name; v1.0-trainval or v1.0-mini (default v1.0-trainval)",
    )
    p.add_argument(
        "--blocks",
        type=int_pair,
        default=(2, 2),
        help="intersection grid COLSxROWS (default 2x2; 6x4 is the large benchmark map)",
    )
    p.add_argument(
        "--cameras",
        action="store_true",
        help="render the six nuScenes cameras at every keyframe (JPEGs under samples/CAM_*/)",
    )
    p.add_argument(
        "--camera-size",
        type=int_pair,
        default=(800, 450),
        metavar="WxH",
        help="rendered image size with --cameras (default 800x450)",
    )


def _run_synth(args: argparse.Namespace) -> int:
    from riskprep.synthetic import SynthConfig, write_dataroot

    config = SynthConfig(
        scenes=args.scenes,
        seed=args.seed,
        density=args.density,
        version=args.version,
        blocks=args.blocks,
        cameras=args.cameras,
        camera_size=args.camera_size,
    )
    summary = write_dataroot(args.out, config, progress=True)
    print(json.dumps(summary, indent=2))
    print(f"dataroot: {args.out}  version: {args.version}")
    return 0


def _add_spec(p: argparse.ArgumentParser) -> None:
    p.add_argument("spec", type=Path, help="cache spec TOML")
    p.add_argument(
        "--dirname", action="store_true", help="print only the cache directory name <name>-<hash12>"
    )


def _run_spec(args: argparse.Namespace) -> int:
    from riskprep.spec import load_spec, spec_hash

    spec = load_spec(args.spec)
    if args.dirname:
        print(spec.cache_dirname)
    else:
        print(
            json.dumps(
                {
                    "cache_dirname": spec.cache_dirname,
                    "spec_hash": spec_hash(spec),
                    "spec": spec.to_dict(),
                },
                indent=1,
            )
        )
    return 0


def _add_source(p: argparse.ArgumentParser) -> None:
    from riskprep.sources import SOURCE_NAMES

    p.add_argument(
        "--source",
        choices=SOURCE_NAMES,
        default="nuscenes",
        help="dataset adapter: nuscenes (a nuScenes dataroot, read by nuscenes-devkit) or av2 "
        "(Argoverse 2 sensor logs, read with pyarrow; docs/sources.md) (default nuscenes)",
    )


def _add_extract(p: argparse.ArgumentParser) -> None:
    from riskprep.sources.av2 import SPLITS

    _add_source(p)
    p.add_argument(
        "--dataroot",
        required=True,
        type=Path,
        help="nuScenes dataroot; with --source av2 an Argoverse 2 sensor root holding "
        "sensor/<split>/<log_id>/",
    )
    p.add_argument(
        "--version",
        help="nuScenes version, e.g. v1.0-mini, v1.0-trainval (required with --source nuscenes)",
    )
    p.add_argument(
        "--split",
        choices=SPLITS,
        help="--source av2 only: extract this split folder alone (default: every split folder "
        "present)",
    )
    p.add_argument("--out", required=True, type=Path, help="canonical logs folder to write")
    p.add_argument("--no-progress", action="store_true", help="hide progress bars")


def _extract_version(args: argparse.Namespace) -> str:
    """The version string of the extract options: ``--version`` (nuScenes), ``--split`` (AV2)."""
    if args.source == "nuscenes":
        if args.version is None:
            raise InputError("--version is required with --source nuscenes (e.g. v1.0-mini)")
        if args.split is not None:
            raise InputError("--split is for --source av2 (a nuScenes version names its splits)")
        return args.version
    if args.version is not None:
        raise InputError(
            f"--version is for --source nuscenes; with --source {args.source} use --split"
        )
    from riskprep.sources.av2 import av2_version

    return av2_version(args.split)


def _run_extract(args: argparse.Namespace) -> int:
    from riskprep.sources import ADAPTERS

    source = ADAPTERS[args.source].make(args.dataroot, _extract_version(args))
    summary = source.extract(args.out, progress=not args.no_progress)
    print(summary.format())
    print(f"logs: {args.out}")
    return 0


def _add_render(p: argparse.ArgumentParser) -> None:
    p.add_argument("cache", nargs="?", help="a risk cache folder (or use --logs and --sample)")
    p.add_argument("--index", type=int, default=0, help="cache row to draw (with CACHE)")
    p.add_argument("--logs", type=Path, help="canonical logs folder (rasterize a sample directly)")
    p.add_argument("--sample", help="sample token or row of samples.parquet (with --logs)")
    p.add_argument(
        "--spec",
        type=Path,
        default=Path("cache_specs/nuscenes_drf.toml"),
        help="cache spec (with --logs)",
    )
    p.add_argument("--out", required=True, type=Path, help="PNG file to write")


def _run_render(args: argparse.Namespace) -> int:
    from riskprep.render import render_channels

    if args.cache:
        from riskprep.schema import dequantize
        from riskprep.store.reader import RiskCache

        cache = RiskCache(args.cache, fields=("risk_hist", "map_layers"))
        if not 0 <= args.index < len(cache):
            raise InputError(f"--index {args.index}: {args.cache} holds rows 0..{len(cache) - 1}")
        sample = cache[args.index]
        risk, layers, spec = (
            dequantize(sample["risk_hist"][-1], cache.arrays["risk_hist"].scale),
            sample["map_layers"],
            cache.spec,
        )
        c = cache.columns
        title = (
            f"{c['token'][args.index]}  {c['scene'][args.index]} "
            f"#{c['index_in_scene'][args.index]}  (row {args.index})"
        )
    elif args.logs and args.sample:
        from riskprep.sample import rasterize_sample
        from riskprep.sources import open_logs
        from riskprep.spec import load_spec

        logs, spec = open_logs(args.logs), load_spec(args.spec)
        if args.sample.isdigit() and int(args.sample) >= len(logs.sample_tokens):
            raise InputError(
                f"--sample {args.sample}: the logs hold {len(logs.sample_tokens)} samples"
            )
        token = logs.sample_tokens[int(args.sample)] if args.sample.isdigit() else args.sample
        arrays = rasterize_sample(logs, token, spec)
        risk, layers = arrays["risk_hist"][-1], arrays["map_layers"]
        row = logs.row_of(token)
        title = f"{token}  {logs.samples.column('scene_name')[row]} #{logs.sample_index[row]}"
    else:
        raise InputError("give a CACHE, or --logs and --sample")
    print(render_channels(risk, layers, spec, args.out, title + "  (current frame)"))
    return 0


def _add_build(p: argparse.ArgumentParser) -> None:
    from riskprep.build import BACKENDS

    p.add_argument("--spec", required=True, type=Path, help="cache spec TOML")
    _add_source(p)
    p.add_argument(
        "--dataroot",
        type=Path,
        help="dataroot of --source: a nuScenes dataroot, or an Argoverse 2 sensor root "
        "(optional when --logs holds finished logs)",
    )
    p.add_argument(
        "--version",
        help="the version of --source to extract: a nuScenes version (default v1.0-trainval); "
        "for av2 av2-sensor (every split folder, the default) or av2-sensor-<split>",
    )
    p.add_argument("--out", required=True, help="output root: local path or fsspec URL")
    p.add_argument(
        "--logs",
        type=Path,
        help="canonical logs folder (default OUT/logs/<dataroot>-<version>; "
        "extracted there first if missing)",
    )
    p.add_argument("--workers", type=int, default=2, help="parallel work units (default 2)")
    p.add_argument(
        "--backend", choices=BACKENDS, default="loky", help="joblib backend (default loky)"
    )
    p.add_argument(
        "--scheduler", help="Dask scheduler address (default: a LocalCluster of --workers)"
    )
    p.add_argument(
        "--splits",
        default="train,val",
        help="comma-separated splits, in row order (default train,val)",
    )
    p.add_argument(
        "--codebook",
        type=Path,
        help="use this codebook JSON instead of fitting one on the logs' train split (needed "
        "when they hold no train split, e.g. the AV2 val logs alone: one of the same spec fitted "
        "on another source's train split)",
    )
    p.add_argument("--no-progress", action="store_true", help="hide progress bars")


def _run_build(args: argparse.Namespace) -> int:
    from riskprep.build import BuildRequest, build_cache
    from riskprep.sources import ADAPTERS

    summary = build_cache(
        BuildRequest(
            spec_path=args.spec,
            dataroot=args.dataroot,
            version=args.version or ADAPTERS[args.source].default_version,
            out=args.out,
            logs=args.logs,
            workers=args.workers,
            backend=args.backend,
            scheduler=args.scheduler,
            splits=tuple(s for s in args.splits.split(",") if s),
            codebook=args.codebook,
            progress=not args.no_progress,
            source=args.source,
        )
    )
    print(summary.format())
    return 0


def _add_inspect(p: argparse.ArgumentParser) -> None:
    p.add_argument("cache", help="risk cache folder")
    p.add_argument("--json", action="store_true", help="print one JSON object")


def _run_inspect(args: argparse.Namespace) -> int:
    from riskprep.inspection import inspect_cache

    report = inspect_cache(args.cache)
    if args.json:
        print(json.dumps(report, indent=1))
    else:
        from riskprep.inspection import format_report

        print(format_report(report))
    return 0


def _add_codebook(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--logs", required=True, type=Path, help="canonical logs folder (its train split is used)"
    )
    p.add_argument("--spec", required=True, type=Path, help="cache spec")
    p.add_argument(
        "--out",
        required=True,
        type=Path,
        help="codebook JSON to write (a PNG is written beside it)",
    )


def _run_codebook(args: argparse.Namespace) -> int:
    from riskprep.codebook import fit_codebook, render_codebook, save_codebook
    from riskprep.sources import open_logs
    from riskprep.spec import load_spec

    spec = load_spec(args.spec)
    codebook = fit_codebook(open_logs(args.logs), spec)
    print(
        f"codebook {codebook.hash[:12]}: {codebook.n_train} train futures, "
        f"{codebook.prototypes.shape[0]} speed bins x 3 commands x "
        f"{codebook.prototypes.shape[2]} prototypes"
    )
    print(save_codebook(codebook, args.out))
    print(render_codebook(codebook, spec, args.out.with_suffix(".png")))
    return 0


def _add_eval_plan(p: argparse.ArgumentParser) -> None:
    from riskprep.metrics import PLAN_PROTOCOLS, PROTOCOLS

    p.add_argument("--cache", required=True, help="risk cache folder holding the GT")
    p.add_argument(
        "--pred",
        required=True,
        type=Path,
        nargs="+",
        help="predictions parquet file(s), one per planner (named by the file stem): "
        "sample_token (string), traj (12 float64: x1, y1, ..., x6, y6)",
    )
    p.add_argument(
        "--protocol",
        choices=sorted([*PLAN_PROTOCOLS, "all"]),
        nargs="+",
        default=["vad"],
        metavar="NAME",
        help="metric protocol(s) (default vad; 'all' for every registered L2 / CR one): "
        + ", ".join(PROTOCOLS)
        + "; pdms: the NAVSIM-style PDM score and its sub-scores (docs/metrics.md)",
    )
    p.add_argument(
        "--split", default="val", help="split to score (default val; 'all' for every sample)"
    )
    p.add_argument(
        "--allow-missing",
        action="store_true",
        help="score only the samples that have a prediction (default: every sample the protocol "
        "scores must have one); reports how many of them were scored",
    )
    out = p.add_mutually_exclusive_group()
    out.add_argument(
        "--json",
        action="store_true",
        help="print JSON: one object (protocol, n_samples scored of n_protocol, n_ignored, L2, CR; "
        "PDMS for pdms) for one file and one protocol, else a list with planner, curb and "
        "curb_gt too",
    )
    out.add_argument(
        "--markdown",
        action="store_true",
        help="print one markdown row per (planner, protocol): L2, CR, curb, n, and with pdms the "
        "planner's PDMS, NC, DAC, TTC, C, EP; then the cache's privileged inputs",
    )
    p.add_argument(
        "--per-sample",
        type=Path,
        metavar="OUT.parquet",
        help="write every scored sample's token, scene, protocol, planner, l2_1s/2s/3s, "
        "col_1..col_6, curb_1..curb_6 (and nc, dac, ttc, c, ep, pdms for pdms) to this parquet "
        "file",
    )


def _run_eval_plan(args: argparse.Namespace) -> int:
    import pyarrow.parquet as pq

    from riskprep.metrics import (
        PROTOCOLS,
        evaluate_many,
        format_markdown,
        format_result,
        json_rows,
    )

    protocols = list(PROTOCOLS) if "all" in args.protocol else list(dict.fromkeys(args.protocol))
    ev = evaluate_many(
        args.cache,
        args.pred,
        protocols,
        None if args.split == "all" else args.split,
        allow_missing=args.allow_missing,
        per_sample=args.per_sample is not None,
    )
    if args.per_sample is not None:
        pq.write_table(ev.per_sample, args.per_sample)
    single = len(ev.results) == 1
    if args.markdown:
        print(format_markdown(ev))
    elif args.json and single:
        result = ev.results[0]
        keys = ("protocol", "n_samples", "n_protocol", "n_ignored")
        keys += ("PDMS",) if "PDMS" in result else ("L2", "CR")
        print_json_line({k: result[k] for k in keys})
    elif args.json:
        print_json_line(json_rows(ev))
    elif single:
        print(format_result(ev.results[0]))
    else:
        print("\n\n".join(f"planner {r['planner']}\n{format_result(r)}" for r in ev.results))
    return 0


def _add_baselines(p: argparse.ArgumentParser) -> None:
    from riskprep.baselines import BASELINES

    p.add_argument("--cache", required=True, help="risk cache folder")
    p.add_argument(
        "--out", required=True, type=Path, help="folder to write <name>.parquet predictions into"
    )
    p.add_argument(
        "--split", default="val", help="split to predict (default val; 'all' for every sample)"
    )
    p.add_argument("--train-split", default="train", help="split ego_mlp trains on (default train)")
    p.add_argument("--seed", type=int, default=0, help="random seed of ego_mlp (default 0)")
    p.add_argument(
        "--names",
        help=f"comma-separated baselines (default all: {','.join(BASELINES)})",
    )
    p.add_argument(
        "--use-command",
        action="store_true",
        help="ego_mlp also reads the command (computed from the GT future: privileged)",
    )


def _run_baselines(args: argparse.Namespace) -> int:
    from riskprep.baselines import run_baselines

    summary = run_baselines(
        args.cache,
        args.out,
        split=args.split,
        train_split=args.train_split,
        seed=args.seed,
        names=None if args.names is None else [n for n in args.names.split(",") if n],
        use_command=args.use_command,
    )
    print_json_line(summary)
    return 0


COMMANDS: dict[str, Command] = {
    "synth": (
        "write the synthetic nuScenes-format town (the embedded default dataset)",
        _add_synth,
        _run_synth,
    ),
    "spec": (
        "print a resolved cache spec, its hash and its cache directory name",
        _add_spec,
        _run_spec,
    ),
    "extract": (
        "nuScenes dataroot (loads nuscenes-devkit once) or Argoverse 2 sensor logs -> "
        "canonical logs",
        _add_extract,
        _run_extract,
    ),
    "build": (
        "build (or resume) a risk cache: extract, codebook, shards, index, manifest",
        _add_build,
        _run_build,
    ),
    "inspect": (
        "counts, channels, dtypes, sizes and statistics of a risk cache",
        _add_inspect,
        _run_inspect,
    ),
    "render": (
        "PNG of a sample's DRF channels and map layers (from a cache or from logs)",
        _add_render,
        _run_render,
    ),
    "codebook": (
        "fit the trajectory codebook on the train split of canonical logs",
        _add_codebook,
        _run_codebook,
    ),
    "eval-plan": (
        "score planners' trajectories against a cache (VAD, SparseDrive, UniAD, named protocols)",
        _add_eval_plan,
        _run_eval_plan,
    ),
    "baselines": (
        "reference planners (go straight, constant velocity, CTRV, ego MLP, GT, oracle candidate) "
        "as eval-plan predictions files",
        _add_baselines,
        _run_baselines,
    ),
}


def main(argv: list[str] | None = None) -> int:
    return run(
        "riskprep", "RiskWorld preprocessing: nuScenes / AV2 -> risk caches.", COMMANDS, argv
    )


if __name__ == "__main__":
    sys.exit(main())
