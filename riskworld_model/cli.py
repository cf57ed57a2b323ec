"""The ``riskworld`` console script: one subcommand per task, each a thin wrapper.

Subcommands live in the plain dict `COMMANDS` (name -> help, argument adder, runner); a new one is
one entry and two small functions.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from riskprep.commands import Command, run


def _int_list(text: str) -> tuple[int, ...]:
    try:
        values = tuple(int(v) for v in text.split(","))
    except ValueError as exc:
        raise argparse.ArgumentTypeError(f"expected comma-separated integers such as 1,6,12,24, got {text!r}") from exc
    if not values or min(values) < 1:
        raise argparse.ArgumentTypeError(f"candidate counts must be >= 1, got {text!r}")
    return values


def _add_bench(p: argparse.ArgumentParser) -> None:
    from riskworld_model.config import SIZES

    p.add_argument("--spec", type=Path, default=None,
                   help="cache spec TOML giving the data geometry (default: the paper defaults, cache_specs/nuscenes_drf.toml)")
    p.add_argument("--size", choices=sorted(SIZES), default="tiny", help="named model size to time (default tiny)")
    p.add_argument("--device", default="cpu", help="torch device, e.g. cpu or cuda (default cpu)")
    p.add_argument("--ks", type=_int_list, default=(1, 6, 12, 24), help="candidate counts (default 1,6,12,24)")
    p.add_argument("--iters", type=int, default=50, help="timed calls per K and precision (default 50)")
    p.add_argument("--warmup", type=int, default=5, help="untimed warm-up calls per K and precision (default 5)")
    p.add_argument("--precisions", default="fp32,bf16", help="comma-separated: fp32, bf16 (default fp32,bf16)")
    p.add_argument("--threads", type=int, default=None, help="torch CPU threads (default: torch's choice)")
    p.add_argument("--seed", type=int, default=0, help="seed of weights and inputs (default 0)")


def _run_bench(args: argparse.Namespace) -> int:
    import torch

    from riskprep.spec import CacheSpec, load_spec
    from riskworld_model.bench import bench_model

    if args.threads is not None:
        torch.set_num_threads(args.threads)
    spec = CacheSpec() if args.spec is None else load_spec(args.spec)
    precisions = tuple(p.strip() for p in args.precisions.split(",") if p.strip())
    for line in bench_model(spec, args.size, args.device, args.ks, args.iters, args.warmup, precisions, args.seed):
        print(json.dumps(line), flush=True)
    return 0


COMMANDS: dict[str, Command] = {
    "bench": ("network parameter counts and forward latency vs candidate count (JSON lines)", _add_bench, _run_bench),
}


def main(argv: list[str] | None = None) -> int:
    return run("riskworld", "RiskWorld network: benchmark, training, evaluation.", COMMANDS, argv)


if __name__ == "__main__":
    sys.exit(main())
