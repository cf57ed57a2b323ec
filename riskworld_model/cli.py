"""The ``riskworld`` console script: one subcommand per task, each a thin wrapper.

Subcommands live in the plain dict `COMMANDS` (name -> help, argument adder, runner); a new one is
one entry and two small functions.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from riskprep.commands import Command, int_pair, print_json_line, run


def _int_list(text: str, minimum: int = 1) -> tuple[int, ...]:
    try:
        values = tuple(int(v) for v in text.split(","))
    except ValueError as exc:
        raise argparse.ArgumentTypeError(
            f"expected comma-separated integers such as 1,6,12,24, got {text!r}"
        ) from exc
    if not values or min(values) < minimum:
        raise argparse.ArgumentTypeError(f"every value must be >= {minimum}, got {text!r}")
    return values


def _seed_list(text: str) -> tuple[int, ...]:
    return _int_list(text, minimum=0)


def _add_gpu_check(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--out", type=Path, default=Path("out/gpu-check"), help="work folder and gpu.jsonl"
    )
    p.add_argument(
        "--device",
        default="auto",
        help="cuda, cpu or auto (default: cuda where torch sees a GPU, else cpu)",
    )


def _run_gpu_check(args: argparse.Namespace) -> int:
    from riskworld_model.gpu_check import gpu_check

    for line in gpu_check(args.out, args.device):
        print_json_line(line)
    return 0


def _add_bench(p: argparse.ArgumentParser) -> None:
    from riskworld_model.config import SIZES

    p.add_argument(
        "--spec",
        type=Path,
        default=None,
        help="cache spec TOML giving the data geometry "
        "(default: the paper defaults, cache_specs/nuscenes_drf.toml)",
    )
    p.add_argument(
        "--size",
        choices=sorted(SIZES),
        default="tiny",
        help="named model size to time (default tiny)",
    )
    p.add_argument("--device", default="cpu", help="torch device, e.g. cpu or cuda (default cpu)")
    p.add_argument(
        "--ks", type=_int_list, default=(1, 6, 12, 24), help="candidate counts (default 1,6,12,24)"
    )
    p.add_argument(
        "--iters", type=int, default=50, help="timed calls per K and precision (default 50)"
    )
    p.add_argument(
        "--warmup",
        type=int,
        default=5,
        help="untimed warm-up calls per K and precision (default 5)",
    )
    p.add_argument(
        "--frontend",
        action="store_true",
        help="time the camera model with its image frontend (six images; FPS at the cache's K) "
        "and count the camera encoder's parameters",
    )
    p.add_argument(
        "--precisions", default="fp32,bf16", help="comma-separated: fp32, bf16 (default fp32,bf16)"
    )
    p.add_argument(
        "--threads", type=int, default=None, help="torch CPU threads (default: torch's choice)"
    )
    p.add_argument("--seed", type=int, default=0, help="seed of weights and inputs (default 0)")


def _run_bench(args: argparse.Namespace) -> int:
    import torch

    from riskprep.spec import CacheSpec, load_spec
    from riskworld_model.bench import bench_model

    if args.threads is not None:
        torch.set_num_threads(args.threads)
    spec = CacheSpec() if args.spec is None else load_spec(args.spec)
    precisions = tuple(p.strip() for p in args.precisions.split(",") if p.strip())
    for line in bench_model(
        spec,
        args.size,
        args.device,
        args.ks,
        args.iters,
        args.warmup,
        precisions,
        args.seed,
        args.frontend,
    ):
        print_json_line(line)
    return 0


def _add_visual(p: argparse.ArgumentParser) -> None:
    """``--visual``, ``--camera-root``, ``--stored-images``: a run's visual input
    (`riskworld_model.visual.VisualSource`)."""
    p.add_argument(
        "--visual",
        default="none",
        metavar="{none,camera,precomputed:PATH}",
        help="visual input: none (risk only), camera (the built-in camera encoder on the six "
        "images) or precomputed:PATH (a BEV feature store, e.g. from riskworld features or a "
        "GeoBEV export); default none",
    )
    p.add_argument(
        "--camera-root",
        default=None,
        help="with --visual camera: the nuScenes dataroot holding the images",
    )
    p.add_argument(
        "--stored-images",
        action="store_true",
        help="with --visual camera: read the images the cache stores (cameras.store_images)",
    )


def _add_train(p: argparse.ArgumentParser) -> None:
    from riskworld_model.config import EVIDENCE_MODES, SIZES
    from riskworld_model.stages import STAGES
    from riskworld_model.train import PRECISIONS

    p.add_argument("--cache", required=True, help="risk cache to train on (its train split)")
    p.add_argument(
        "--stage",
        choices=(*STAGES, "all"),
        default="all",
        help="training stage (paper sec. III-E, riskworld_model/stages.py); "
        "all runs them in order (default all)",
    )
    p.add_argument("--out", required=True, type=Path, help="run folder: checkpoints, metrics.jsonl")
    p.add_argument("--steps", type=int, default=200, help="optimizer steps per stage (default 200)")
    p.add_argument(
        "--batch", type=int, default=16, help="global batch size over all ranks (default 16)"
    )
    p.add_argument(
        "--lr",
        type=float,
        default=1e-4,
        help="AdamW learning rate of every stage but calibration (default 1e-4)",
    )
    p.add_argument(
        "--calibration-lr",
        type=float,
        default=1e-4,
        help="AdamW learning rate of the calibration stage (default 1e-4, the paper's)",
    )
    p.add_argument(
        "--evidence",
        choices=EVIDENCE_MODES,
        default="shared",
        help="evidence encoder of a new run: shared (CSR reads and trains it, PRI reuses it) or "
        "random (the ablation: seeded initialization kept, CSR does not read it); default shared",
    )
    p.add_argument(
        "--csr-state-gradient",
        action="store_true",
        help="a new run lets CSR's losses reach the current state (O_0, S_0) it reads "
        "(default: stopped there)",
    )
    p.add_argument(
        "--size", choices=sorted(SIZES), default="tiny", help="named model size (default tiny)"
    )
    p.add_argument(
        "--seed", type=int, default=0, help="seed of weights and batch order (default 0)"
    )
    p.add_argument("--workers", type=int, default=2, help="DataLoader workers per rank (default 2)")
    p.add_argument(
        "--device",
        default="cpu",
        help="torch device (default cpu; under torchrun cuda uses the local rank)",
    )
    p.add_argument(
        "--ckpt-every", type=int, default=50, help="checkpoint every N steps (default 50)"
    )
    p.add_argument("--resume", action="store_true", help="continue from OUT/checkpoint.pt")
    p.add_argument(
        "--pri-bce",
        action="store_true",
        help="also train PRI in the evolution stage with a BCE of p^F "
        "(not in the paper; default off)",
    )
    p.add_argument(
        "--holdout-every",
        type=int,
        default=0,
        help="keep every k-th train scene for the calibration stage only "
        "(not in the paper; default 0: off)",
    )
    _add_visual(p)
    p.add_argument(
        "--camera-size",
        type=int_pair,
        default=None,
        metavar="WxH",
        help="with --visual camera: image size of a new model (default: the size's, "
        "352x128 tiny, 704x256 paper)",
    )
    p.add_argument(
        "--backbone-weights",
        default=None,
        help="with --visual camera: a local torchvision ResNet state dict for the camera "
        "backbone of a new model (nothing downloads; default random weights)",
    )
    p.add_argument(
        "--precision",
        choices=PRECISIONS,
        default="fp32",
        help="fp32 (default) or bf16: the forward pass under bf16 autocast, losses, weights and "
        "optimizer in fp32 (CPU too)",
    )
    p.add_argument(
        "--compile",
        action="store_true",
        help="torch.compile the network for the training steps (default off)",
    )
    p.add_argument("--no-progress", action="store_true", help="hide progress bars")


def _run_train(args: argparse.Namespace) -> int:
    from riskworld_model.train import TrainConfig, train

    summary = train(
        TrainConfig(
            cache=args.cache,
            out=str(args.out),
            stage=args.stage,
            steps=args.steps,
            batch=args.batch,
            lr=args.lr,
            calibration_lr=args.calibration_lr,
            evidence=args.evidence,
            csr_state_gradient=args.csr_state_gradient,
            size=args.size,
            seed=args.seed,
            workers=args.workers,
            device=args.device,
            ckpt_every=args.ckpt_every,
            resume=args.resume,
            progress=not args.no_progress,
            pri_bce=args.pri_bce,
            visual=args.visual,
            camera_root=args.camera_root,
            stored_images=args.stored_images,
            camera_size=args.camera_size,
            backbone_weights=args.backbone_weights,
            holdout_every=args.holdout_every,
            precision=args.precision,
            compile=args.compile,
        )
    )
    print_json_line(summary)
    return 0


def _add_eval(p: argparse.ArgumentParser) -> None:
    from riskprep.metrics import PROTOCOLS  # the L2 / CR protocols (no pdms)
    from riskworld_model.model import RISK_FEATURES, VARIANTS

    p.add_argument("--cache", required=True, help="risk cache holding the evaluation split")
    p.add_argument("--ckpt", required=True, type=Path, help="checkpoint (e.g. RUN/model.pt)")
    p.add_argument("--split", default="val", help="split to evaluate (default val)")
    p.add_argument(
        "--variant",
        choices=VARIANTS,
        default="full",
        help="inference variant of the main row (default full)",
    )
    p.add_argument(
        "--risk-features",
        choices=RISK_FEATURES,
        default="normal",
        help="RiskExpert features of the main row (default normal)",
    )
    p.add_argument(
        "--protocol",
        choices=sorted(PROTOCOLS),
        default="vad",
        help="planning-metric protocol (default vad)",
    )
    p.add_argument(
        "--no-ablations",
        action="store_true",
        help="only the main row (skip Tables II and III, temporal order and candidate scalability)",
    )
    p.add_argument(
        "--no-experiments",
        action="store_true",
        help="with the ablations, skip the temporal-order experiment and the candidate scalability",
    )
    p.add_argument("--batch", type=int, default=8, help="inference batch size (default 8)")
    p.add_argument("--device", default="cpu", help="torch device (default cpu)")
    p.add_argument(
        "--out", type=Path, help="write report.json, report.md and figures into this folder"
    )
    p.add_argument(
        "--write-preds",
        type=Path,
        help="write one predictions parquet per scored selection into this folder (full.parquet, "
        "csr.parquet, ..., bcs.parquet, oracle.parquet; rescore with riskprep eval-plan)",
    )
    p.add_argument(
        "--seed",
        type=int,
        default=0,
        help="seed of the history and cross-scene feature shuffles and of the bootstrap "
        "(default 0)",
    )
    p.add_argument("--json", action="store_true", help="print the report as one JSON object")
    _add_visual(p)


def _run_eval(args: argparse.Namespace) -> int:
    from riskworld_model.evaluate import EvalRequest, evaluate_checkpoint
    from riskworld_model.report import format_report

    report = evaluate_checkpoint(
        EvalRequest(
            cache=args.cache,
            ckpt=str(args.ckpt),
            split=args.split,
            variant=args.variant,
            risk_features=args.risk_features,
            protocol=args.protocol,
            ablations=not args.no_ablations,
            experiments=not args.no_experiments,
            batch=args.batch,
            device=args.device,
            out=str(args.out) if args.out else None,
            seed=args.seed,
            write_preds=str(args.write_preds) if args.write_preds else None,
            visual=args.visual,
            camera_root=args.camera_root,
            stored_images=args.stored_images,
        )
    )
    if args.json:
        print_json_line(report)
    else:
        print(format_report(report))
    return 0


def _add_repro(p: argparse.ArgumentParser) -> None:
    from riskworld_model.repro import PROFILES

    p.add_argument(
        "--profile",
        choices=sorted(PROFILES),
        default="cpu",
        help="cpu: tiny model, 72-scene town (36 val scenes), 3 seeds, each with the shared and "
        "the random evidence encoder, about an hour on 2 cores; gpu: paper size (default cpu)",
    )
    p.add_argument(
        "--out",
        type=Path,
        default=None,
        help="town, cache, runs and predictions (default out/repro-PROFILE)",
    )
    p.add_argument(
        "--report",
        type=Path,
        default=Path("report"),
        help="folder of repro.md and repro.json (default report)",
    )
    p.add_argument("--device", default="cpu", help="torch device (default cpu)")
    p.add_argument(
        "--seeds",
        type=_seed_list,
        default=None,
        help="training seeds, e.g. 0,1,2 (default: the profile's)",
    )
    p.add_argument(
        "--pri-bce",
        action="store_true",
        help="train PRI's bridge with the p^F BCE in the evolution stage too (not in the paper)",
    )


def _run_repro(args: argparse.Namespace) -> int:
    import dataclasses

    from riskworld_model.repro import PROFILES, run_repro

    profile = PROFILES[args.profile]
    if args.seeds is not None:
        profile = dataclasses.replace(profile, seeds=args.seeds)
    out = args.out or Path("out") / f"repro-{profile.name}"
    result = run_repro(
        profile, out, args.report, Path(__file__).resolve().parents[1], args.device, args.pri_bce
    )
    print(
        f"report: {args.report / 'repro.md'}; checks: "
        + ", ".join(f"{k} {'ok' if v else 'NOT SHOWN'}" for k, v in result["checks"].items())
    )
    return 0


def _add_features(p: argparse.ArgumentParser) -> None:
    p.add_argument("--cache", required=True, help="risk cache whose samples to encode")
    p.add_argument("--ckpt", required=True, type=Path, help="a visual=camera checkpoint")
    p.add_argument("--out", required=True, type=Path, help="precomputed store folder to write")
    p.add_argument(
        "--dataroot", default=None, help="the nuScenes dataroot holding the camera images"
    )
    p.add_argument(
        "--stored-images", action="store_true", help="read the images the cache stores instead"
    )
    p.add_argument("--split", default=None, help="only this split (default: every sample)")
    p.add_argument("--batch", type=int, default=8, help="samples per encoder pass (default 8)")
    p.add_argument("--device", default="cpu", help="torch device (default cpu)")
    p.add_argument(
        "--dtype",
        choices=("float32", "float16"),
        default="float32",
        help="stored dtype (default float32: evaluation then matches the camera model's)",
    )


def _run_features(args: argparse.Namespace) -> int:
    from riskworld_model.features import FeaturesRequest, export_features

    summary = export_features(
        FeaturesRequest(
            cache=args.cache,
            ckpt=str(args.ckpt),
            out=str(args.out),
            camera_root=args.dataroot,
            stored_images=args.stored_images,
            split=args.split,
            batch=args.batch,
            device=args.device,
            dtype=args.dtype,
        )
    )
    print_json_line(summary)
    return 0


def _add_compare(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "reports",
        nargs="+",
        metavar="NAME=REPORT_JSON",
        help="evaluation reports (riskworld eval --out DIR writes DIR/report.json), named",
    )
    p.add_argument("--out", type=Path, default=None, help="markdown file to write (default: print)")


def _run_compare(args: argparse.Namespace) -> int:
    import json

    from riskprep.errors import InputError
    from riskworld_model.report import compare_markdown

    reports = {}
    for item in args.reports:
        name, sep, path = item.partition("=")
        if not sep or not name:
            raise InputError(f"expected NAME=REPORT_JSON, got {item!r}")
        reports[name] = json.loads(Path(path).read_text())
    text = compare_markdown(reports)
    if args.out is None:
        print(text, end="")
    else:
        args.out.write_text(text)
        print(f"comparison: {args.out}")
    return 0


COMMANDS: dict[str, Command] = {
    "gpu-check": (
        "one device check: latency and FPS, training throughput and memory per stage, the "
        "loader beside it, DDP initialization (paper size on a GPU, tiny on a CPU)",
        _add_gpu_check,
        _run_gpu_check,
    ),
    "bench": (
        "network parameter counts and forward latency vs candidate count (JSON lines)",
        _add_bench,
        _run_bench,
    ),
    "train": (
        "staged training from a cache: expert, scorer, evolution, calibration",
        _add_train,
        _run_train,
    ),
    "eval": (
        "open-loop evaluation of a checkpoint: Table I row, ablations, temporal order, scalability",
        _add_eval,
        _run_eval,
    ),
    "features": (
        "export a camera model's BEV features of every sample (for --visual precomputed:FEATS)",
        _add_features,
        _run_features,
    ),
    "compare": (
        "evaluation reports of several models side by side (Table II rows, markdown)",
        _add_compare,
        _run_compare,
    ),
    "repro": (
        "the reproduction benchmark: seeds, Tables II and III, paired bootstrap CIs, "
        "the paper's orderings",
        _add_repro,
        _run_repro,
    ),
}


def main(argv: list[str] | None = None) -> int:
    return run(
        "riskworld",
        "RiskWorld network: benchmark, training, evaluation, feature export.",
        COMMANDS,
        argv,
    )


if __name__ == "__main__":
    sys.exit(main())
