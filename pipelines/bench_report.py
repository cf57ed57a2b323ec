"""The benchmark table of docs/benchmarks.md (figure | measured | target) from the JSON lines of
`make bench`.

Reads one or more ``bench.jsonl`` files. A file may hold several runs: each run starts at a
``machine`` line (`bench_common.py`, the first line `make bench` writes); lines before the first
one form a run of their own. With one run the table shows that run's figures; with several, each
figure is the range over the runs (min-max). The paragraph above the table names the runs, the
machine and the CPU where the lines carry them, and the figures a run has no line for.

Data sources: each line of a data figure names its source (`bench_common.py`): ``"source":
"synthetic"`` (the synthetic town), ``"real"`` or ``"av2"`` with its ``dataroot`` folder name and
``version``. Every data figure has a row per source the runs hold, synthetic first; the network
benchmark has no data source and one row. When a real source is among them, each data row starts
with its source (``synthetic town:``, ``real `nuscenes_mini_real` v1.0-mini:``, ``AV2 `av2`
av2-sensor:``). Lines without a ``source`` key (written before the lines named it) are synthetic
lines, and a run none of whose lines names a source is expected to have synthetic figures only;
any other run is expected to have every figure on the synthetic and the real source, and, where
it has AV2 lines (runs before them have none), the AV2 source's `PARTIAL` figures, whose rows
follow the table's (`partial_rows`: the AV2 logs are no full data source). Lines with
``"skipped"`` (a benchmark that cannot run on a source, e.g. the cameras of a dataroot without
images) fill no row.

    python pipelines/bench_report.py out/bench.jsonl                    # print the block
    python pipelines/bench_report.py docs/results/bench.jsonl --write docs/benchmarks.md
    python pipelines/bench_report.py docs/results/bench.jsonl --check docs/benchmarks.md

``--write`` replaces the text between ``<!-- bench-table:begin -->`` and
``<!-- bench-table:end -->`` of docs/benchmarks.md; ``--check`` exits 1 when it differs (the test
``tests/test_readme_tables.py`` checks the page against ``docs/results/bench.jsonl``, the run the
committed table came from). `make bench-report` copies ``$(OUT)/bench.jsonl`` there and writes the
page.
"""

from __future__ import annotations

import argparse
import json
import sys
import textwrap
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import NamedTuple

from readme_tables import add_block_options, display_path, emit

BLOCK = "bench-table"
"""Name of the block this script generates."""
PAGE = "docs/benchmarks.md"
"""The page holding the block."""


class Source(NamedTuple):
    """A data source of the lines: ``synthetic``, or ``real`` with its dataroot folder name and
    version (both None in `REAL`, the real source `missing` names for a run without one)."""

    kind: str
    dataroot: str | None = None
    version: str | None = None

    @property
    def label(self) -> str:
        """How the table names the source (``synthetic town``, ``real `X` v1.0-mini``, ``AV2 `X`
        av2-sensor``)."""
        if self.kind == "synthetic":
            return "synthetic town"
        kind = KIND_NAMES.get(self.kind, self.kind)
        return " ".join(
            s for s in (kind, f"`{self.dataroot}`" if self.dataroot else "", self.version) if s
        )


KIND_NAMES = {"av2": "AV2"}
"""How a label names a source kind other than its own name."""


SYNTHETIC = Source("synthetic")
REAL = Source("real")
"""The real source of a run that has no real line (named in `missing`)."""


def source_of(line: dict) -> Source | None:
    """The data source of a line: None for the network benchmark's (``model_*``, no data),
    `SYNTHETIC` for a line without ``source`` (written before lines named it)."""
    if str(line.get("bench")).startswith("model_"):
        return None
    kind = line.get("source", "synthetic")
    if kind == "synthetic":
        return SYNTHETIC
    return Source(str(kind), line.get("dataroot"), line.get("version"))


KIND_ORDER = ("synthetic", "real", "av2")
"""The order of the source kinds in the table (another kind after them, by name)."""


def _source_order(source: Source) -> tuple:
    rank = KIND_ORDER.index(source.kind) if source.kind in KIND_ORDER else len(KIND_ORDER)
    return (rank, source.kind, source.dataroot or "", source.version or "")


@dataclass
class Run:
    """The lines of one `make bench` run."""

    source: str
    machine: dict | None = None
    lines: list[dict] = field(default_factory=list)

    @property
    def sourced(self) -> bool:
        """Whether its lines name their data source (`bench_common.py` since issue 17)."""
        return any("source" in line for line in self.lines)

    def sources(self) -> list[Source]:
        """The data sources of its lines, synthetic first."""
        found = {source_of(line) for line in self.lines} - {None}
        return sorted(found, key=_source_order)

    def figures(self, source: Source | None = SYNTHETIC) -> dict[str, dict]:
        """The lines of ``source`` (None: the network benchmark's) by figure: the bench name, with
        ``extract`` split into the extraction benchmark's line (``extract_town``, it counts boxes)
        and `bench_build.py`'s, loader lines by their fields (``loader_map_style:all_arrays``),
        model lines by precision and K. ``"skipped"`` lines are no figure."""
        out: dict[str, dict] = {}
        for line in self.lines:
            if "skipped" in line or source_of(line) != source:
                continue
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
"""A figure's value (or a list of values, for a range) and its format spec (None: a string, shown
as is)."""


@dataclass(frozen=True)
class Row:
    """One table row: ``values`` takes a run's figures of one source to named values (KeyError:
    the run lacks the figure), ``render`` the combined strings (and ``kind``, the source's kind)
    to (figure, measured, target). A ``data`` row is repeated per data source; the others (the
    network benchmark) read the lines of no data source."""

    values: Callable[[dict[str, dict]], dict[str, Value]]
    render: Callable[[dict[str, str]], tuple[str, str, str]]
    data: bool = True


def _combine(values: list[Value]) -> str:
    """One value, or ``min-max`` of the runs' values (list values: all their items) when they
    differ once formatted."""
    if values[0][1] is None:
        return " / ".join(dict.fromkeys(str(v) for v, _ in values))
    nums = sorted(x for v, _ in values for x in (v if isinstance(v, list) else [v]))
    lo, hi = (format(nums[0], values[0][1]), format(nums[-1], values[0][1]))
    return lo if lo == hi else f"{lo}-{hi}"


def _raster(f: dict[str, dict]) -> dict[str, Value]:
    s, one = f["raster_sample"], f["raster_frame"]
    return {
        "h": (s["grid"][0], "d"),
        "w": (s["grid"][1], "d"),
        "actors": (s["actors_per_frame"], ".0f"),
        "vertices": (s["map_vertices"], ",d"),
        "maps": (len(s.get("map_vertices_per_location") or [None]), "d"),
        "history": (s["history"], "d"),
        "amortized": (s["ms_per_frame_amortized"], ".2f"),
        "frame": (one["ms_per_frame"], ".2f"),
        "target": (s["target_ms_per_frame"], "g"),
    }


def _devkit(f: dict[str, dict]) -> dict[str, Value]:
    """The devkit speed-ups; ``speedup_amortized`` is optional (older runs have none)."""
    line = f["devkit_frame"]
    out = {"speedup": (line["speedup"], ".0f"), "target": (line["target_speedup"], "g")}
    if "speedup_amortized" in line:
        out["amortized"] = (line["speedup_amortized"], ".0f")
    return out


def _devkit_render(v: dict[str, str]) -> tuple[str, str, str]:
    measured = f"{v['speedup']}x faster"
    if "amortized" in v:
        measured += f" than a lone frame, {v['amortized']}x than a frame of a sample"
    return (
        "vs devkit `get_map_mask` (8 layers) + cv2 boxes, same frames",
        measured,
        f">= {v['target']}x",
    )


def _build(f: dict[str, dict]) -> dict[str, Value]:
    """The build figures; ``ms_per_sample`` is optional (older runs have none)."""
    line = f["build"]
    out = {
        "workers": (line["workers"], "d"),
        "samples": (line["samples"], ",d"),
        "end_to_end": (line["samples_per_s"], ".0f"),
        "units": (line["work_units_samples_per_s"], ".0f"),
        "target": (line["target_samples_per_s"], "g"),
    }
    if "ms_per_sample" in line:
        out["ms"] = (line["ms_per_sample"], ".0f")
    return out


def _loader(f: dict[str, dict]) -> dict[str, Value]:
    """The loader figures; ``defaults`` lines are optional (runs before the datasets' default
    read set have none)."""
    lines = {
        k: f[f"loader_{k}"] for k in _LOADERS if f"loader_{k}" in f or not k.endswith(":defaults")
    }
    inputs, every = lines["map_style:network_inputs"], lines["map_style:all_arrays"]
    return {
        **{k: (v["samples_per_s"], ",.0f") for k, v in lines.items()},
        "workers": (inputs["workers"], "d"),
        "batch": (inputs["batch"], "d"),
        "target": (inputs["target_samples_per_s"], ",d"),
        "target_all": (every["target_samples_per_s"], ",d"),
        "first": ([v["first_batch_s"] for v in lines.values()], ".2f"),
        "first_target": (inputs["target_first_batch_s"], "g"),
    }


_FIELDS = {"network_inputs": "network inputs", "defaults": "defaults", "all_arrays": "all arrays"}
"""The read sets of `bench_loader.py`, and their names in the table."""

_LOADERS = tuple(f"{kind}:{fields}" for kind in ("map_style", "streaming") for fields in _FIELDS)


def _loader_render(v: dict[str, str]) -> tuple[str, str, str]:
    fields = [k for k in _FIELDS if f"map_style:{k}" in v]
    rates = {
        kind: " / ".join(v[f"{kind}:{k}"] for k in fields) for kind in ("map_style", "streaming")
    }
    target = f">= {v['target']}"
    if v["target_all"] != v["target"]:
        target += f" (all arrays >= {v['target_all']})"
    return (
        f"loader, {v['workers']} workers, batch {v['batch']}, "
        + " / ".join(_FIELDS[k] for k in fields),
        f"map-style {rates['map_style']}, streaming {rates['streaming']} samples/s",
        target,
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
            f"{v['vertices']} map vertices" + ("" if v["maps"] == "1" else f" in {v['maps']} maps"),
            f"{v['amortized']} ms amortized over a sample's {v['history']} frames; "
            f"{v['frame']} ms for a lone frame",
            f"<= {v['target']} ms",
        ),
    ),
    Row(_devkit, _devkit_render),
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
        _build,
        lambda v: (
            f"cache build, {v['workers']} workers, logs -> zarr, {v['samples']} samples",
            f"{v['end_to_end']} samples/s end to end ({v['units']} in the work units"
            + (f"; {v['ms']} ms per sample on one worker)" if "ms" in v else ")"),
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
    Row(_loader, _loader_render),
    Row(
        _loader,
        lambda v: (
            "time to first batch (those loaders)",
            f"{v['first']} s",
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
    Row(_model, _model_render, data=False),
    Row(
        lambda f: {
            "samples": (f["extract_town"]["samples"], ",d"),
            "kboxes": (f["extract_town"]["boxes"] / 1000, ".0f"),
            "seconds": (f["extract_town"]["seconds"], ".1f"),
            "rss": (f["extract_town"]["peak_rss_mb"], ".0f"),
            "devkit": (f["devkit_table_load"]["load_s"], ".1f"),
        },
        lambda v: (
            f"extraction of {v['samples']} {v['kind']} samples ({v['kboxes']} k boxes)",
            f"{v['seconds']} s, {v['rss']} MB peak; devkit table load alone {v['devkit']} s",
            "",
        ),
    ),
)


def table_sources(runs: list[Run]) -> list[Source]:
    """The data sources of ``runs`` that have every data row, synthetic first (`partial_sources`:
    the others)."""
    found = {s for r in runs for s in r.sources() if s.kind not in PARTIAL}
    return sorted(found, key=_source_order)


def partial_sources(runs: list[Run]) -> list[Source]:
    """The sources of ``runs`` of a `PARTIAL` kind, in table order."""
    found = {s for r in runs for s in r.sources() if s.kind in PARTIAL}
    return sorted(found, key=_source_order)


def _row(runs: list[Run], row: Row, source: Source | None, labelled: bool) -> tuple | None:
    """(figure, measured, target) of ``row`` on ``source`` over the runs that have it, or None."""
    per_run = []
    for r in runs:
        try:
            per_run.append(row.values(r.figures(source)))
        except KeyError:
            continue
    if not per_run:
        return None
    names = dict.fromkeys(k for values in per_run for k in values)
    combined = {k: _combine([v[k] for v in per_run if k in v]) for k in names}
    combined["kind"] = source.kind if source else ""
    figure, measured, target = row.render(combined)
    if labelled and source is not None:
        figure = f"{source.label}: {figure}"
    return figure, measured, target


def table_rows(runs: list[Run]) -> list[tuple[str, str, str]]:
    """(figure, measured, target) of every row that at least one run has: each data row once per
    data source (`table_sources`), its figure starting with the source's label when a source other
    than the synthetic town is in the table."""
    sources = table_sources(runs)
    labelled = any(s != SYNTHETIC for s in sources)
    rows = [
        _row(runs, row, source, labelled)
        for row in ROWS
        for source in (sources if row.data else [None])
    ]
    return [r for r in rows if r is not None]


def partial_rows(runs: list[Run]) -> list[tuple[str, str, str]]:
    """The rows of the `PARTIAL` sources, after the table's: each data row they have a figure
    for, source by source, labelled."""
    rows = [
        _row(runs, row, source, True)
        for source in partial_sources(runs)
        for row in ROWS
        if row.data
    ]
    return [r for r in rows if r is not None]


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
"""The figures of a whole `make bench` (`Run.figures` names); the paragraph names those missing.
The ``model_*`` ones have no data source; the others are expected on each (`expected_sources`),
but for the source kinds of `PARTIAL`."""

PARTIAL = {"av2": ("build", "cache_size")}
"""Source kind -> the figures it is benchmarked on, where not all of `EXPECTED`: the AV2 logs are
measured by `bench_build.py` alone (the raster and devkit benchmarks compare with the nuScenes
devkit's map API, which AV2 maps do not have)."""


def expected_figures(source: Source | None) -> tuple[str, ...]:
    """The `EXPECTED` figures of ``source`` (None: the network benchmark's)."""
    if source is None:
        return tuple(n for n in EXPECTED if n.startswith("model_"))
    return PARTIAL.get(source.kind, tuple(n for n in EXPECTED if not n.startswith("model_")))


def expected_sources(run: Run) -> list[Source]:
    """The data sources ``run`` should have every figure of: the synthetic town alone for a run
    whose lines name no source (written before they did), else the synthetic town and its real
    sources (`REAL` when it has none). The `PARTIAL` ones are expected where the run has lines of
    them (runs before them have none), with their own figures (`missing`)."""
    if not run.sourced:
        return [SYNTHETIC]
    real = [s for s in run.sources() if s != SYNTHETIC and s.kind not in PARTIAL]
    return [SYNTHETIC, *(real or [REAL])]


def missing(run: Run) -> list[tuple[Source | None, str]]:
    """The `expected_figures` ``run`` has no line for: (source, figure), source None for the
    network benchmark's, in `expected_sources`, `PARTIAL` sources, then `EXPECTED` order."""
    out = []
    for source in [*expected_sources(run), *partial_sources([run]), None]:
        have = run.figures(source)
        out += [(source, name) for name in expected_figures(source) if name not in have]
    return out


def _figure_name(name: str) -> str:
    bench, _, part = name.partition(":")
    return f"`{bench}` ({part})" if part else f"`{bench}`"


def _missing_phrases(run: Run) -> str:
    """``no line for `a`, `b` (bf16)`` (a run whose lines name no source: one list in `EXPECTED`
    order), or per source: ``no line for <network figures>; no real `X` v1.0-mini line for ...``,
    ``no line of the real source`` (none of its figures)."""
    gone = missing(run)
    if not run.sourced:
        names = sorted((n for _, n in gone), key=EXPECTED.index)
        return "no line for " + ", ".join(map(_figure_name, names)) if names else ""
    phrases = []
    for source in [None, *expected_sources(run), *partial_sources([run])]:
        names = [n for s, n in gone if s == source]
        if not names:
            continue
        if source is None:
            phrases.append("no line for " + ", ".join(map(_figure_name, names)))
        elif len(names) == len(expected_figures(source)):
            phrases.append(f"no line of the {source.label} source")
        else:
            phrases.append(f"no {source.label} line for " + ", ".join(map(_figure_name, names)))
    return "; ".join(phrases)


def _missing_text(run: Run) -> str:
    phrases = _missing_phrases(run)
    return f" It has {phrases}." if phrases else ""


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


REFERENCE = "nuscenes_mini_real"
"""Folder name of the reference real dataroot (``../shared/data/nuscenes_mini_real`` beside the
checkout; not in the repository)."""
AV2_REFERENCE = "av2"
"""Folder name of the reference Argoverse 2 root (``../shared/data/av2``; not in the repository)."""


def source_text(source: Source) -> str:
    """What the paragraph says of ``source``."""
    if source.kind == "synthetic":
        return "the synthetic town of `riskprep.synthetic` at nuScenes density"
    if source.kind == "av2":
        if source.dataroot == AV2_REFERENCE:
            return (
                f"the reference Argoverse 2 sensor root `{AV2_REFERENCE}` (one val log of 15.5 s, "
                "annotations, poses and its vector map; its cache's codebook is the synthetic "
                "town's), read from `../shared/data` beside the checkout (`RISKWORLD_AV2_ROOT` "
                "or `--av2-root` name another; no AV2 data ships in this repository), measured "
                "by the cache build alone"
            )
        return f"the Argoverse 2 sensor root `{source.dataroot}` of `--av2-root`"
    if source.dataroot == REFERENCE:
        return (
            f"the reference nuScenes v1.0-mini dataroot `{REFERENCE}` (its 8 `mini_train` scenes, "
            "metadata and vector maps only), read from `../shared/data` beside the checkout "
            "(`RISKWORLD_REAL_MINI` or `--dataroot` name another; no nuScenes data ships in "
            "this repository)"
        )
    return f"the real nuScenes dataroot {source.label.removeprefix('real ')} of `--dataroot`"


def report(runs: list[Run], command: str) -> str:
    """The page's block: a generated-by comment, the paragraph naming the runs, the table."""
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
            + (f" ({_missing_phrases(r)})" if missing(r) else "")
            for r in runs
        )
        head = (
            f"Measured by {len(runs)} `make bench` runs: {items}. "
            "Each figure is the range over the runs (min-max)."
        )
    sources = table_sources(runs) + partial_sources(runs)
    if any(s != SYNTHETIC for s in sources):
        head += (
            " Data rows name their source: "
            + "; ".join(f'"{s.label}" is {source_text(s)}' for s in sources)
            + "."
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
    lines += [f"| {a} | {b} | {c} |" for a, b, c in table_rows(runs) + partial_rows(runs)]
    return "\n".join(lines)


def command_for(paths: list[Path]) -> str:
    """The command that writes the block from ``paths`` into `PAGE`."""
    files = " ".join(display_path(p) for p in paths)
    return f"python pipelines/bench_report.py {files} --write {PAGE}"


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
