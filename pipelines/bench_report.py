"""The README's benchmark table (figure | measured | target) from the JSON lines of `make bench`.

Reads one or more ``bench.jsonl`` files. A file may hold several runs: each run starts at a
``machine`` line (`bench_common.py`, the first line `make bench` writes); lines before the first
one form a run of their own. With one run the table shows that run's figures; with several, each
figure is the range over the runs (min-max). The paragraph above the table names the runs, the
machine and the CPU where the lines carry them.

    python pipelines/bench_report.py out/bench.jsonl                    # print the block
    python pipelines/bench_report.py docs/results/bench.jsonl --write README.md
    python pipelines/bench_report.py docs/results/bench.jsonl --check README.md

``--write`` replaces the text between ``<!-- bench-table:begin -->`` and
``<!-- bench-table:end -->`` of the README; ``--check`` exits 1 when it differs (the test
``tests/test_readme_tables.py`` checks the README against ``docs/results/bench.jsonl``, the run the
committed table came from). `make bench-report` copies ``$(OUT)/bench.jsonl`` there and writes the
README.
"""

from __future__ import annotations

import argparse
import json
import sys
import textwrap
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

from readme_tables import add_block_options, display_path, emit

BLOCK = "bench-table"
"""Name of the README block this script generates."""


@dataclass
class Run:
    """The lines of one `make bench` run."""

    source: str
    machine: dict | None = None
    lines: list[dict] = field(default_factory=list)

    def figures(self) -> dict[str, dict]:
        """The lines by figure: the bench name, with ``extract`` split into the extraction
        benchmark's line (``extract_town``, it counts boxes) and `bench_build.py`'s, loader lines
        by their fields (``loader_map_style:all_arrays``), model lines by precision and K."""
        out: dict[str, dict] = {}
        for line in self.lines:
            name = line.get("bench")
            if name == "extract" and "boxes" in line:
                name = "extract_town"
            elif str(name).startswith("loader_"):
                name = f"{name}:{line.get('fields')}"
            elif name == "model_k_scaling":
                name = f"{name}:{line.get('precision')}"
            elif name in ("model_latency", "model_params"):
                continue
            out.setdefault(str(name), line)
        return out


def read_runs(paths: list[Path]) -> list[Run]:
    """The runs of ``paths``, in order; a line that is not a JSON object is an error."""
    runs: list[Run] = []
    for path in paths:
        current: Run | None = None
        for number, text in enumerate(Path(path).read_text().splitlines(), 1):
            if not text.strip():
                continue
            try:
                line = json.loads(text)
            except ValueError as exc:
                raise ValueError(f"{path}:{number}: not a JSON line ({exc})") from None
            if not isinstance(line, dict) or "bench" not in line:
                raise ValueError(f"{path}:{number}: not a benchmark line (no 'bench' key)")
            if line["bench"] == "machine" or current is None:
                current = Run(display_path(path))
                runs.append(current)
            if line["bench"] == "machine":
                current.machine = line
            else:
                current.lines.append(line)
    return [r for r in runs if r.lines]


Value = tuple[object, str | None]
"""A figure's value and its format spec (None: a string, shown as is)."""


@dataclass(frozen=True)
class Row:
    """One table row: ``values`` takes a run's figures to named values (KeyError: the run lacks
    the figure), ``render`` the combined strings to (figure, measured, target)."""

    values: Callable[[dict[str, dict]], dict[str, Value]]
    render: Callable[[dict[str, str]], tuple[str, str, str]]


def _combine(values: list[Value]) -> str:
    """One value, or ``min-max`` of the runs' values when they differ once formatted."""
    if values[0][1] is None:
        return " / ".join(dict.fromkeys(str(v) for v, _ in values))
    nums = sorted(v for v, _ in values)
    lo, hi = (format(nums[0], values[0][1]), format(nums[-1], values[0][1]))
    return lo if lo == hi else f"{lo}-{hi}"


def _raster(f: dict[str, dict]) -> dict[str, Value]:
    s, one = f["raster_sample"], f["raster_frame"]
    return {
        "h": (s["grid"][0], "d"),
        "w": (s["grid"][1], "d"),
        "actors": (s["actors_per_frame"], ".0f"),
        "vertices": (s["map_vertices"], ",d"),
        "history": (s["history"], "d"),
        "amortized": (s["ms_per_frame_amortized"], ".2f"),
        "frame": (one["ms_per_frame"], ".2f"),
        "target": (s["target_ms_per_frame"], "g"),
    }


def _loader(f: dict[str, dict]) -> dict[str, Value]:
    lines = {k: f[f"loader_{k}"] for k in _LOADERS}
    first = [v["first_batch_s"] for v in lines.values()]
    return {
        **{k: (v["samples_per_s"], ",.0f") for k, v in lines.items()},
        "workers": (lines["map_style:network_inputs"]["workers"], "d"),
        "batch": (lines["map_style:network_inputs"]["batch"], "d"),
        "target": (lines["map_style:network_inputs"]["target_samples_per_s"], ",d"),
        "first_lo": (min(first), ".2f"),
        "first_hi": (max(first), ".2f"),
        "first_target": (lines["map_style:network_inputs"]["target_first_batch_s"], "g"),
    }


_LOADERS = (
    "map_style:network_inputs",
    "map_style:all_arrays",
    "streaming:network_inputs",
    "streaming:all_arrays",
)


def _model(f: dict[str, dict]) -> dict[str, Value]:
    out: dict[str, Value] = {}
    for precision in ("fp32", "bf16"):
        line = f.get(f"model_k_scaling:{precision}")
        if line is None:
            continue
        out |= {
            "lo": (line["K"][0], "d"),
            "hi": (line["K"][1], "d"),
            "size": (line["size"], None),
            "batch": (line["batch"], "d"),
            "device": (line["device"], None),
            "target": (line["target"], "g"),
            f"forward_{precision}": (line["forward_ratio"], ".3f"),
            f"world_{precision}": (line["world_ratio"], ".3f"),
        }
    if not out:
        raise KeyError("model_k_scaling")
    return out


def _model_render(v: dict[str, str]) -> tuple[str, str, str]:
    precisions = [p for p in ("fp32", "bf16") if f"forward_{p}" in v]
    names = {"fp32": "fp32", "bf16": "bf16 autocast"}
    forward = ", ".join(f"{v[f'forward_{p}']} in {names[p]}" for p in precisions)
    world = " / ".join(v[f"world_{p}"] for p in precisions)
    return (
        f"network K = {v['hi']} / K = {v['lo']} forward latency, {v['size']}, batch {v['batch']}, "
        f"{v['device']}",
        f"{forward}; the shared world prediction {world}",
        f"<= {v['target']}",
    )


ROWS: tuple[Row, ...] = (
    Row(
        _raster,
        lambda v: (
            f"DRF + map layers per frame, {v['h']} x {v['w']}, {v['actors']} actors/frame, "
            f"{v['vertices']} map vertices",
            f"{v['amortized']} ms amortized over a sample's {v['history']} frames; "
            f"{v['frame']} ms for a lone frame",
            f"<= {v['target']} ms",
        ),
    ),
    Row(
        lambda f: {
            "speedup": (f["devkit_frame"]["speedup"], ".0f"),
            "target": (f["devkit_frame"]["target_speedup"], "g"),
        },
        lambda v: (
            "vs devkit `get_map_mask` (8 layers) + cv2 boxes, same frames",
            f"{v['speedup']}x faster",
            f">= {v['target']}x",
        ),
    ),
    Row(
        lambda f: {
            "plain": (f["labels"]["ms_per_sample"], ".1f"),
            "full": (f["labels_with_risk_fut"]["ms_per_sample"], ".1f"),
            "target": (f["labels"]["target_ms"], "g"),
        },
        lambda v: (
            "labels + targets per sample (without / with the future risk fields)",
            f"{v['plain']} / {v['full']} ms",
            f"<= {v['target']} ms",
        ),
    ),
    Row(
        lambda f: {
            "workers": (f["build"]["workers"], "d"),
            "samples": (f["build"]["samples"], ",d"),
            "end_to_end": (f["build"]["samples_per_s"], ".0f"),
            "units": (f["build"]["work_units_samples_per_s"], ".0f"),
            "target": (f["build"]["target_samples_per_s"], "g"),
        },
        lambda v: (
            f"cache build, {v['workers']} workers, logs -> zarr, {v['samples']} samples",
            f"{v['end_to_end']} samples/s end to end ({v['units']} in the work units)",
            f">= {v['target']}",
        ),
    ),
    Row(
        lambda f: {
            "kb": (f["cache_size"]["bytes_per_sample"] / 1000, ".0f"),
            "target": (f["cache_size"]["target_bytes_per_sample"] / 1000, ".0f"),
        },
        lambda v: (
            "stored bytes per sample, default spec",
            f"{v['kb']} KB",
            f"<= {v['target']} KB",
        ),
    ),
    Row(
        _loader,
        lambda v: (
            f"loader, {v['workers']} workers, batch {v['batch']}, network inputs / all arrays",
            f"map-style {v['map_style:network_inputs']} / {v['map_style:all_arrays']}, "
            f"streaming {v['streaming:network_inputs']} / {v['streaming:all_arrays']} samples/s",
            f">= {v['target']}",
        ),
    ),
    Row(
        _loader,
        lambda v: (
            "time to first batch (those four loaders)",
            f"{v['first_lo']}-{v['first_hi']} s",
            f"< {v['first_target']} s",
        ),
    ),
    Row(
        lambda f: {
            "cost": ((f["read_checksum"]["ratio"] - 1) * 100, ".1f"),
            "target": ((f["read_checksum"]["target_ratio"] - 1) * 100, ".0f"),
        },
        lambda v: (
            "crc32c check of every chunk read, share of the read time",
            f"{v['cost']} %",
            f"<= {v['target']} %",
        ),
    ),
    Row(_model, _model_render),
    Row(
        lambda f: {
            "samples": (f["extract_town"]["samples"], ",d"),
            "kboxes": (f["extract_town"]["boxes"] / 1000, ".0f"),
            "seconds": (f["extract_town"]["seconds"], ".1f"),
            "rss": (f["extract_town"]["peak_rss_mb"], ".0f"),
            "devkit": (f["devkit_table_load"]["load_s"], ".1f"),
        },
        lambda v: (
            f"extraction of {v['samples']} synthetic samples ({v['kboxes']} k boxes)",
            f"{v['seconds']} s, {v['rss']} MB peak; devkit table load alone {v['devkit']} s",
            "",
        ),
    ),
)


def table_rows(runs: list[Run]) -> list[tuple[str, str, str]]:
    """(figure, measured, target) of every row that at least one run has."""
    figures = [r.figures() for r in runs]
    rows = []
    for row in ROWS:
        per_run = []
        for f in figures:
            try:
                per_run.append(row.values(f))
            except KeyError:
                continue
        if not per_run:
            continue
        names = dict.fromkeys(k for values in per_run for k in values)
        combined = {k: _combine([v[k] for v in per_run if k in v]) for k in names}
        rows.append(row.render(combined))
    return rows


EXPECTED = (
    "raster_sample",
    "raster_frame",
    "devkit_frame",
    "labels",
    "labels_with_risk_fut",
    "build",
    "cache_size",
    *(f"loader_{k}" for k in _LOADERS),
    "read_checksum",
    "model_k_scaling:fp32",
    "model_k_scaling:bf16",
    "extract_town",
    "devkit_table_load",
)
"""The figures of a whole `make bench` (`Run.figures` names); the paragraph names those missing."""


def missing(run: Run) -> list[str]:
    """The `EXPECTED` figures ``run`` has no line for."""
    have = run.figures()
    return [name for name in EXPECTED if name not in have]


def _figure_name(name: str) -> str:
    bench, _, part = name.partition(":")
    return f"`{bench}` ({part})" if part else f"`{bench}`"


def _missing_text(run: Run) -> str:
    gone = missing(run)
    if not gone:
        return ""
    return " It has no line for " + ", ".join(_figure_name(n) for n in gone) + "."


def _machine_text(run: Run) -> str:
    m = run.machine
    model = next((ln for ln in run.lines if ln.get("bench") == "model_latency"), None)
    if m is None:
        where = "on a machine the lines do not name"
        if model is not None:
            where += f" (the network benchmark ran on {model['device_name']})"
        return where
    text = f"on {m['cpu']}, {m['usable_cpus']} of {m['logical_cpus']} logical CPUs usable"
    if m.get("memory_gb"):
        text += f", {m['memory_gb']:g} GB"
    if m.get("load_average"):
        text += f", load average {m['load_average'][0]:g} at the start"
    if model is not None and model["device"] != "cpu":
        text += f"; the network benchmark on {model['device_name']} ({model['device']})"
    return text


def _run_text(run: Run) -> str:
    m = run.machine or {}
    when = ", ".join(
        s
        for s in (
            f"git {m['git_rev']}" if m.get("git_rev") else "",
            m["date"][:10] if m.get("date") else "",
        )
        if s
    )
    return f"`{run.source}`" + (f" ({when})" if when else "")


def report(runs: list[Run], command: str) -> str:
    """The README block: a generated-by comment, the paragraph naming the runs, the table."""
    if not runs:
        raise ValueError("no benchmark lines")
    if len(runs) == 1:
        head = (
            f"Measured by one `make bench` run, {_run_text(runs[0])}, {_machine_text(runs[0])}. "
            f"Each figure is that run's value.{_missing_text(runs[0])}"
        )
    else:
        items = "; ".join(
            f"{_run_text(r)} {_machine_text(r)}"
            + (f" (no line for {', '.join(map(_figure_name, missing(r)))})" if missing(r) else "")
            for r in runs
        )
        head = (
            f"Measured by {len(runs)} `make bench` runs: {items}. "
            "Each figure is the range over the runs (min-max)."
        )
    wrap = textwrap.TextWrapper(100, break_long_words=False, break_on_hyphens=False)
    lines = [
        f"<!-- generated by: {command} -->",
        "",
        *wrap.wrap(head),
        "",
        "| figure | measured | target |",
        "|---|---|---|",
    ]
    lines += [f"| {a} | {b} | {c} |" for a, b, c in table_rows(runs)]
    return "\n".join(lines)


def command_for(paths: list[Path]) -> str:
    """The command that writes the block from ``paths`` into README.md."""
    files = " ".join(display_path(p) for p in paths)
    return f"python pipelines/bench_report.py {files} --write README.md"


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    p.add_argument("jsonl", type=Path, nargs="+", help="bench.jsonl file(s) of `make bench`")
    add_block_options(p, BLOCK, "the generated one")
    args = p.parse_args(argv)
    try:
        text = report(read_runs(args.jsonl), command_for(args.jsonl))
    except (OSError, ValueError) as exc:
        print(f"bench_report: error: {exc}", file=sys.stderr)
        return 1
    return emit(args, BLOCK, text, command_for(args.jsonl), "bench_report")


if __name__ == "__main__":
    sys.exit(main())
