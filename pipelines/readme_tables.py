"""Generated blocks of the documentation pages: the text between ``<!-- NAME:begin -->`` and
``<!-- NAME:end -->`` is written by a generator (`bench_report.py` in docs/benchmarks.md,
`readme_arrays.py` in docs/cache.md), never by hand; ``--check`` compares it with what the generator
gives, ``--write`` replaces it.

Imported by its siblings as ``from readme_tables import ...`` (Python puts the folder of the
script it runs first on ``sys.path``; see `bench_common.py`).
"""

from __future__ import annotations

import argparse
import os
import sys
import tempfile
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def markers(name: str) -> tuple[str, str]:
    """The begin and end comment lines of the generated block ``name``."""
    return f"<!-- {name}:begin -->", f"<!-- {name}:end -->"


def _span(text: str, name: str, where: str) -> tuple[int, int]:
    begin, end = markers(name)
    if text.count(begin) != 1 or text.count(end) != 1:
        raise ValueError(
            f"{where}: expected exactly one {begin} and one {end} line, found "
            f"{text.count(begin)} and {text.count(end)}"
        )
    start, stop = text.index(begin) + len(begin), text.index(end)
    if stop < start:
        raise ValueError(f"{where}: {end} comes before {begin}")
    return start, stop


def block(text: str, name: str, where: str = "README.md") -> str:
    """The generated block ``name`` of ``text``, without its marker lines."""
    start, stop = _span(text, name, where)
    return text[start:stop].strip("\n")


def replace_block(text: str, name: str, body: str, where: str = "README.md") -> str:
    """``text`` with the block ``name`` replaced by ``body``."""
    start, stop = _span(text, name, where)
    return text[:start] + "\n" + body.strip("\n") + "\n" + text[stop:]


def display_path(path: Path) -> str:
    """``path`` relative to the repository root when inside it, else as given."""
    try:
        return Path(path).resolve().relative_to(ROOT).as_posix()
    except ValueError:
        return str(path)


def check_or_write(readme: Path, name: str, body: str, command: str, write: bool) -> int:
    """``--write``: replace the block ``name`` of ``readme`` by ``body`` (atomically) and return 0.
    ``--check``: return 0 when the block equals ``body``, else print which command regenerates it
    and return 1."""
    text = readme.read_text()
    if not write:
        if block(text, name, str(readme)) == body.strip("\n"):
            return 0
        print(f"{readme}: the {name} block is not what the generator gives; run: {command}")
        return 1
    new = replace_block(text, name, body, str(readme))
    if new != text:
        fd, tmp = tempfile.mkstemp(dir=readme.parent, prefix=f".{readme.name}.")
        with os.fdopen(fd, "w") as f:
            f.write(new)
        os.chmod(tmp, readme.stat().st_mode & 0o777)
        os.replace(tmp, readme)
    return 0


def add_block_options(p: argparse.ArgumentParser, name: str, differs_from: str) -> None:
    """The ``--write README`` / ``--check README`` options of a generator of the block ``name``."""
    group = p.add_mutually_exclusive_group()
    group.add_argument(
        "--write", type=Path, metavar="README", help=f"replace the {name} block of README"
    )
    group.add_argument(
        "--check",
        type=Path,
        metavar="README",
        help=f"exit 1 when the {name} block of README differs from {differs_from}",
    )


def emit(args: argparse.Namespace, name: str, body: str, command: str, prog: str) -> int:
    """Print ``body``, or ``--check`` / ``--write`` it against the README named in ``args``; an
    unreadable README or a missing block is one line on stderr and status 1."""
    readme = args.write or args.check
    if readme is None:
        print(body)
        return 0
    try:
        return check_or_write(readme, name, body, command, bool(args.write))
    except (OSError, ValueError) as exc:
        print(f"{prog}: error: {exc}", file=sys.stderr)
        return 1
