"""The scaffolding shared by the console scripts: a plain dict of subcommands -> argparse -> run."""

from __future__ import annotations

import argparse
import json
import sys
from collections.abc import Callable

Command = tuple[str, Callable[[argparse.ArgumentParser], None], Callable[[argparse.Namespace], int]]
"""(help text, function adding the arguments, function running it and returning the exit status)."""


def build_parser(prog: str, description: str, commands: dict[str, Command]) -> argparse.ArgumentParser:
    """An argparse parser with one subcommand per entry of ``commands``."""
    parser = argparse.ArgumentParser(prog=prog, description=description)
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    for name, (help_text, add, run) in commands.items():
        p = sub.add_parser(name, help=help_text, description=help_text)
        add(p)
        p.set_defaults(run=run)
    return parser


def run(prog: str, description: str, commands: dict[str, Command], argv: list[str] | None) -> int:
    """Parse ``argv`` and run the chosen subcommand; expected errors print one line and return 1."""
    args = build_parser(prog, description, commands).parse_args(argv)
    try:
        return args.run(args)
    except (FileNotFoundError, KeyError, ValueError, RuntimeError) as exc:
        print(f"{prog} {args.command}: error: {exc}", file=sys.stderr)
        return 1


def print_json_line(obj: object) -> None:
    """Print ``obj`` as one JSON line in a single write, so that lines from parallel processes
    sharing one stdout (torchrun ranks, say) never interleave, buffered or not."""
    sys.stdout.write(json.dumps(obj) + "\n")
    sys.stdout.flush()
