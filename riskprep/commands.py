"""The scaffolding shared by the console scripts: a plain dict of subcommands -> argparse -> run."""

from __future__ import annotations

import argparse
import json
import os
import signal
import sys
import tempfile
import traceback
from collections.abc import Callable

from riskprep.errors import RiskprepError

Command = tuple[str, Callable[[argparse.ArgumentParser], None], Callable[[argparse.Namespace], int]]
"""(help text, function adding the arguments, function running it and returning the exit status)."""


def build_parser(
    prog: str, description: str, commands: dict[str, Command]
) -> argparse.ArgumentParser:
    """An argparse parser with one subcommand per entry of ``commands``."""
    parser = argparse.ArgumentParser(prog=prog, description=description)
    parser.add_argument(
        "--traceback",
        action="store_true",
        help="on an expected error (bad input, a missing or corrupted file) show the traceback, "
        "not only the one-line message",
    )
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    for name, (help_text, add, run) in commands.items():
        p = sub.add_parser(name, help=help_text, description=help_text)
        add(p)
        p.set_defaults(run=run)
    return parser


EXPECTED = (RiskprepError, FileNotFoundError, PermissionError)
"""The errors a command reports in one line; anything else is a bug and keeps its traceback."""


def run(prog: str, description: str, commands: dict[str, Command], argv: list[str] | None) -> int:
    """Parse ``argv`` and run the chosen subcommand.

    An expected error (`EXPECTED`) prints one line and returns 1 (``--traceback`` prints the
    traceback as well); Ctrl-C or SIGTERM prints one line and returns 130 or 143 after the command
    has cleaned up (a build releases its lock); any other exception propagates with its traceback.
    """
    args = build_parser(prog, description, commands).parse_args(argv)
    previous = signal.signal(signal.SIGTERM, _raise_terminated)
    try:
        check_numba_cache_dir()
        return args.run(args)
    except EXPECTED as exc:
        if args.traceback:
            traceback.print_exc()
        print(f"{prog} {args.command}: error: {_one_line(exc)}", file=sys.stderr)
        return 1
    except KeyboardInterrupt as exc:
        name = "terminated" if isinstance(exc, Terminated) else "interrupted"
        print(
            f"{prog} {args.command}: {name}; stopped cleanly "
            "(a rerun of riskprep build, or riskworld train --resume, "
            "continues from the finished work)",
            file=sys.stderr,
        )
        return 143 if isinstance(exc, Terminated) else 130
    finally:
        signal.signal(signal.SIGTERM, previous)


class Terminated(KeyboardInterrupt):
    """SIGTERM, raised in the main thread like Ctrl-C so that ``finally`` blocks run."""


def _raise_terminated(signum: int, frame: object) -> None:
    raise Terminated()


def _one_line(exc: BaseException) -> str:
    """The message of ``exc`` on one line (OS errors: the file and the reason; an error that torch
    re-raised from a DataLoader worker: the worker's own message, without its traceback)."""
    if isinstance(exc, OSError) and exc.filename is not None:
        return f"{exc.filename}: {exc.strerror or exc}"
    lines = str(exc).strip().splitlines()
    if len(lines) > 1 and lines[0].startswith("Caught ") and "Original Traceback" in lines[1]:
        lines = [lines[-1].split(": ", 1)[-1]]
    return " ".join(" ".join(lines).split()) or type(exc).__name__


def check_numba_cache_dir() -> None:
    """Refuse an unwritable ``NUMBA_CACHE_DIR`` up front (numba would fail deep in an import).

    Raises:
        RiskprepError: naming the folder.
    """
    folder = os.environ.get("NUMBA_CACHE_DIR")
    if not folder:
        return
    try:
        os.makedirs(folder, exist_ok=True)
        with tempfile.TemporaryFile(dir=folder):
            pass
    except OSError as exc:
        raise RiskprepError(
            f"NUMBA_CACHE_DIR={folder} is not a writable folder ({exc.strerror or exc}); "
            "point it at one, e.g. NUMBA_CACHE_DIR=$PWD/.cache/numba"
        ) from None


def int_pair(text: str) -> tuple[int, int]:
    """An argparse type: ``"AxB"`` -> ``(A, B)``, such as 2x2 blocks or an 800x450 image size."""
    try:
        a, b = (int(v) for v in text.lower().split("x"))
    except ValueError as exc:
        raise argparse.ArgumentTypeError(
            f"expected two integers AxB such as 2x2 or 800x450, got {text!r}"
        ) from exc
    return a, b


def print_json_line(obj: object) -> None:
    """Print ``obj`` as one JSON line in a single write, so that lines from parallel processes
    sharing one stdout (torchrun ranks, say) never interleave, buffered or not."""
    sys.stdout.write(json.dumps(obj) + "\n")
    sys.stdout.flush()
