"""What the benchmark scripts share: the data sources (the synthetic town, the real nuScenes
fixture, Argoverse 2 logs) and their canonical logs, JSON-line output, and the ``machine`` line
that `make bench` writes first.

Data sources: every benchmark with a figure on data runs it on each source that ``--source``
chooses (`add_source_options`; default ``both``):

- ``synthetic``: the synthetic town of `riskprep.synthetic` (`write_town`), sized by each script's
  own ``--scenes`` / ``--density`` / ``--blocks``;
- ``real``: a real nuScenes dataroot, ``--dataroot`` / ``--version`` (default: the v1.0-mini that
  `reference_data.NUSCENES_MINI` finds, ``RISKWORLD_REAL_MINI`` or the reference dataroot
  ``../shared/data/nuscenes_mini_real`` beside the checkout: 8 scenes, 323 keyframes, four map
  locations, metadata and vector maps only, no camera images or lidar files; its README says what
  is exact). None ships in this repository: without one, ``--source both`` writes one
  ``"skipped"`` line for the real source and ``--source real`` is a usage error. Its canonical logs
  are extracted into the work folder (`real_data`, `extract_logs`);
- ``av2``: an Argoverse 2 sensor root, ``--av2-root`` (default: the one `reference_data.AV2`
  finds, ``RISKWORLD_AV2_ROOT`` or ``../shared/data/av2``: one val log), for the scripts that
  measure it (``add_source_options(parser, av2=True)``: `bench_build.py`); ``--source both`` then
  runs it too, and without a root it is skipped the same way (`chosen_sources`).

`data_sources` yields ``(name, data)`` for the chosen ones, ``data`` a `Town`, a `RealData` or an
`AV2Data` (all have ``dataroot`` / ``version`` / ``logs``), and every JSON line names its source
with ``**data.fields``: ``"source": "synthetic"``, or ``"source": "real"`` / ``"av2"`` with the
dataroot's folder name and version (``"dataroot": "nuscenes_mini_real", "version": "v1.0-mini"``,
``"dataroot": "av2", "version": "av2-sensor"``).

Importing: ``pipelines/`` is not a package. Python puts the folder of the script it runs first on
``sys.path``, so ``python pipelines/bench_x.py`` finds this module with a plain
``from bench_common import ...``, no path handling. Code run from elsewhere (the tests) puts
``pipelines/`` on ``sys.path`` itself.

Run as a script, it prints the ``machine`` line (CPU model, usable cores, memory, versions, git
revision, date, load average at the start), which `pipelines/bench_report.py` names in the table it
generates::

    python pipelines/bench_common.py
"""

from __future__ import annotations

import argparse
import contextlib
import datetime
import json
import os
import platform
import shutil
import subprocess
import sys
import tempfile
import time
from collections.abc import Iterator
from dataclasses import dataclass
from importlib import metadata
from pathlib import Path
from typing import ClassVar

from reference_data import AV2, NUSCENES_MINI

ROOT = Path(__file__).resolve().parents[1]
DEFAULT_SPEC = ROOT / "cache_specs" / "nuscenes_drf.toml"
"""The default spec of the benchmarks (the paper defaults, 128 x 128 at 0.5 m)."""
VERSION = "v1.0-trainval"
"""nuScenes version folder of the synthetic town."""
TOWN_STAMP = "bench_town.json"
"""File in the work folder recording the town written there (and whether its logs exist)."""
SOURCES = ("synthetic", "real")
"""The data sources, in the order the benchmarks run them."""
REAL_DATAROOT = NUSCENES_MINI.find()
"""Default dataroot of the ``real`` source: ``RISKWORLD_REAL_MINI``, else the reference dataroot
beside the checkout, else None (`reference_data`)."""
REAL_VERSION = "v1.0-mini"
"""Default version folder of the ``real`` source."""
REAL_LOGS = "real_logs"
"""Folder of the work folder holding the real source's canonical logs, one per dataroot."""
AV2_ROOT = AV2.find()
"""Default root of the ``av2`` source: ``RISKWORLD_AV2_ROOT``, else the reference root beside the
checkout, else None (`reference_data`)."""
AV2_LOGS = "av2_logs"
"""Folder of the work folder holding the av2 source's canonical logs, one per root."""


def emit(record: dict) -> None:
    """Print ``record`` as one JSON line in one write, flushed (the lines go through `tee`)."""
    sys.stdout.write(json.dumps(record) + "\n")
    sys.stdout.flush()


def parse_blocks(text: str) -> tuple[int, int]:
    """``"6x4"`` -> ``(6, 4)``: the intersection grid of the synthetic town."""
    cols, rows = (int(v) for v in text.split("x"))
    return cols, rows


@contextlib.contextmanager
def work_folder(path: Path | None) -> Iterator[Path]:
    """``path`` (created, kept), or a temporary folder removed afterwards when it is None."""
    if path is not None:
        path.mkdir(parents=True, exist_ok=True)
        yield path
        return
    with tempfile.TemporaryDirectory() as tmp:
        yield Path(tmp)


@dataclass(frozen=True)
class Town:
    """A synthetic town in a work folder.

    Attributes:
        dataroot: the nuScenes-format dataroot (``WORK/synth``).
        version: its version folder.
        logs: the canonical logs folder (``WORK/logs``; absent until `extract_logs`).
        seconds: wall time of writing the dataroot (0 when reused).
        summary: `write_dataroot`'s summary (None when reused).
    """

    dataroot: Path
    version: str
    logs: Path
    seconds: float
    summary: dict | None

    source: ClassVar[str] = "synthetic"
    adapter: ClassVar[str] = "nuscenes"
    """The `riskprep.sources.ADAPTERS` entry that extracts it (a nuScenes-format dataroot)."""

    @property
    def reused(self) -> bool:
        return self.summary is None

    @property
    def fields(self) -> dict:
        """What names this source in a JSON line."""
        return {"source": self.source}


@dataclass(frozen=True)
class RealData:
    """A real dataroot and the folder of its canonical logs in the work folder: nuScenes
    (`AV2Data`: Argoverse 2).

    Attributes:
        dataroot: the dataroot (resolved).
        version: its version folder (nuScenes) or version string (AV2).
        logs: the canonical logs folder (``WORK/real_logs/<dataroot name>-<version>``; absent
            until `extract_logs`).
    """

    dataroot: Path
    version: str
    logs: Path

    source: ClassVar[str] = "real"
    adapter: ClassVar[str] = "nuscenes"
    """The `riskprep.sources.ADAPTERS` entry that extracts it."""

    @property
    def fields(self) -> dict:
        """What names this source in a JSON line: the dataroot's folder name and version."""
        return {"source": self.source, "dataroot": self.dataroot.name, "version": self.version}


@dataclass(frozen=True)
class AV2Data(RealData):
    """An Argoverse 2 sensor root (every split folder) and its canonical logs folder
    (``WORK/av2_logs/<root name>``)."""

    source: ClassVar[str] = "av2"
    adapter: ClassVar[str] = "av2"


def add_source_options(parser: argparse.ArgumentParser, av2: bool = False) -> None:
    """``--source {synthetic,real,both}`` (default both), ``--dataroot`` and ``--version`` (the
    real source; default `REAL_DATAROOT`); with ``av2`` also the choice ``av2`` and ``--av2-root``
    (default `AV2_ROOT`), which ``both`` then includes. Check them with `chosen_sources`."""
    g = parser.add_argument_group("data sources")
    g.add_argument(
        "--source",
        choices=(*SOURCES, *(("av2",) if av2 else ()), "both"),
        default="both",
        help=(
            "the synthetic town, the real nuScenes dataroot, the Argoverse 2 root, or all three "
            "with both (default: both)"
            if av2
            else "the synthetic town, the real nuScenes dataroot, or both (default: both)"
        ),
    )
    if av2:
        g.add_argument(
            "--av2-root",
            type=Path,
            default=AV2_ROOT,
            help="the av2 source: an Argoverse 2 sensor root holding sensor/<split>/<log_id>/ "
            f"(default: ${AV2.env}, else the reference root {AV2.folder} in ../shared/data "
            f"beside the checkout; now: {AV2_ROOT})",
        )
    g.add_argument(
        "--dataroot",
        type=Path,
        default=REAL_DATAROOT,
        help="the real source: a nuScenes dataroot with its metadata tables and "
        f"maps/expansion (default: ${NUSCENES_MINI.env}, else the reference dataroot "
        f"{NUSCENES_MINI.folder} in ../shared/data beside the checkout; now: {REAL_DATAROOT})",
    )
    g.add_argument(
        "--version",
        default=REAL_VERSION,
        help=f"version folder of --dataroot (default: {REAL_VERSION})",
    )


def chosen_sources(parser: argparse.ArgumentParser, args: argparse.Namespace) -> tuple[str, ...]:
    """The sources ``args.source`` names, in `SOURCES` order; exits with a usage error (status 2)
    naming what is missing when the real source is chosen and ``--dataroot`` / ``--version`` is
    not a nuScenes dataroot with vector maps. Without a real dataroot (none given, none found),
    ``--source both`` leaves the real source out after one ``"skipped"`` line saying how to
    provide one; ``--source real`` is a usage error. The av2 source (``add_source_options(p,
    av2=True)``, after the two) is handled alike by `_check_av2`."""
    every = (*SOURCES, *(("av2",) if "av2_root" in vars(args) else ()))
    names = every if args.source == "both" else (args.source,)
    if "av2" in names:
        names = _check_av2(parser, args, names)
    if "real" in names and args.dataroot is None:
        if args.source == "real":
            parser.error(NUSCENES_MINI.missing)
        emit({"bench": Path(parser.prog).stem, "source": "real", "skipped": NUSCENES_MINI.missing})
        names = tuple(n for n in names if n != "real")
    if "real" in names:
        from riskprep.errors import RiskprepError
        from riskprep.sources.nuscenes import check_dataroot, version_splits

        where = f"--dataroot {args.dataroot} --version {args.version}"
        try:
            check_dataroot(args.dataroot, args.version)
            version_splits(args.version)
        except RiskprepError as exc:
            parser.error(f"{where}: not a nuScenes dataroot: {exc}")
        if not (args.dataroot / "maps" / "expansion").is_dir():
            parser.error(f"{where}: no maps/expansion folder (the vector maps the benchmarks read)")
    return names


def _check_av2(
    parser: argparse.ArgumentParser, args: argparse.Namespace, names: tuple[str, ...]
) -> tuple[str, ...]:
    """``names`` without av2 (after a ``"skipped"`` line) when there is no AV2 root and ``both``
    chose it; a usage error when ``--source av2`` has none, or the root holds no split folder."""
    if args.av2_root is None:
        if args.source == "av2":
            parser.error(AV2.missing)
        emit({"bench": Path(parser.prog).stem, "source": "av2", "skipped": AV2.missing})
        return tuple(n for n in names if n != "av2")
    from riskprep.errors import RiskprepError
    from riskprep.sources.av2 import log_folders

    try:
        log_folders(args.av2_root, None)
    except RiskprepError as exc:
        parser.error(f"--av2-root {args.av2_root}: not an Argoverse 2 sensor root: {exc}")
    return names


def av2_data(work: Path, root: Path) -> AV2Data:
    """The av2 source ``root`` (every split folder) with its logs folder in ``work``."""
    from riskprep.sources.av2 import VERSION as AV2_VERSION

    root = Path(root).resolve()
    return AV2Data(root, AV2_VERSION, work / AV2_LOGS / root.name)


def real_data(work: Path, dataroot: Path, version: str) -> RealData:
    """The real source ``dataroot`` / ``version`` with its logs folder in ``work``."""
    dataroot = Path(dataroot).resolve()
    return RealData(dataroot, version, work / REAL_LOGS / f"{dataroot.name}-{version}")


def data_sources(
    args: argparse.Namespace, names: tuple[str, ...], work: Path, logs: bool = True
) -> Iterator[tuple[str, Town | RealData]]:
    """``(name, data)`` for each source of ``names`` (`chosen_sources`), in order: the synthetic
    town of the `add_town_options`, the real dataroot of ``args.dataroot`` / ``args.version`` and
    the AV2 root of ``args.av2_root``.
    With ``logs`` (setup the script does not time) both come with their canonical logs, reused
    when ``work`` holds them already (e.g. with ``--workdir``); without, the town is written afresh
    and the logs are left to the script (which times them)."""
    for name in names:
        if name == "synthetic":
            data = write_town(work, args.scenes, args.density, args.blocks, reuse=logs)
        elif name == "av2":
            data = av2_data(work, args.av2_root)
        else:
            data = real_data(work, args.dataroot, args.version)
        if logs:
            extract_logs(data, reuse=True)
        yield name, data


def add_town_options(parser: argparse.ArgumentParser, scenes: int, blocks: str = "2x2") -> None:
    """``--scenes``, ``--density`` and ``--blocks`` (parsed to a pair) of the synthetic town."""
    parser.add_argument(
        "--scenes",
        type=int,
        default=scenes,
        help=f"scenes of the synthetic town (default {scenes})",
    )
    parser.add_argument(
        "--density",
        type=float,
        default=1.0,
        help="synthetic town's actor density (default 1.0, nuScenes-like)",
    )
    parser.add_argument(
        "--blocks",
        type=parse_blocks,
        default=parse_blocks(blocks),
        help=f"synthetic town's intersection grid COLSxROWS (default {blocks})",
    )


def add_workdir_option(parser: argparse.ArgumentParser, help_text: str | None = None) -> None:
    """``--workdir``: the folder of the synthetic town and of both sources' canonical logs, reused
    by `data_sources` when their settings match (default: a temporary folder,
    `work_folder`); ``help_text`` replaces the option's help where a script reuses less."""
    parser.add_argument(
        "--workdir",
        type=Path,
        default=None,
        help=help_text
        or "folder of the synthetic town and of both sources' canonical logs, reused when "
        "their settings match (default: a temporary folder)",
    )


def _town_config(scenes: int, density: float, blocks: tuple[int, int], seed: int) -> dict:
    return {
        "scenes": scenes,
        "density": density,
        "blocks": list(blocks),
        "seed": seed,
        "version": VERSION,
    }


def _read_stamp(work: Path) -> dict:
    try:
        return json.loads((work / TOWN_STAMP).read_text())
    except (OSError, ValueError):
        return {}


def write_town(
    work: Path,
    scenes: int,
    density: float,
    blocks: tuple[int, int] = (2, 2),
    seed: int = 0,
    reuse: bool = False,
) -> Town:
    """Write the synthetic town of ``scenes`` / ``density`` / ``blocks`` / ``seed`` into
    ``work/synth``. With ``reuse``, a town of the same settings already written there (recorded in
    ``work/bench_town.json``) is kept as it is; otherwise it is written afresh and timed."""
    from riskprep.synthetic import SynthConfig, write_dataroot

    root = work / "synth"
    config = _town_config(scenes, density, blocks, seed)
    if (
        reuse
        and _read_stamp(work).get("town") == config
        and (root / VERSION / "scene.json").exists()
    ):
        return Town(root, VERSION, work / "logs", 0.0, None)
    (work / TOWN_STAMP).unlink(missing_ok=True)
    t0 = time.perf_counter()
    summary = write_dataroot(
        root, SynthConfig(scenes=scenes, density=density, blocks=blocks, seed=seed)
    )
    seconds = time.perf_counter() - t0
    (work / TOWN_STAMP).write_text(json.dumps({"town": config, "logs": False}))
    return Town(root, VERSION, work / "logs", seconds, summary)


def extract_logs(data: Town | RealData, reuse: bool = False):
    """Canonical logs of ``data`` (the town, the real dataroot or the AV2 root) into ``data.logs``
    (``riskprep extract``, in this process).

    Returns ``(ExtractSummary, seconds)``, or ``(None, 0.0)`` when ``reuse`` and the logs of this
    very town or dataroot are there already and open (current extractor version)."""
    from riskprep.errors import RiskprepError
    from riskprep.sources import ADAPTERS, open_logs
    from riskprep.sources.nuscenes import NuScenesSource

    if isinstance(data, RealData):
        if reuse:
            try:
                meta = open_logs(data.logs).meta
                if meta.get("dataroot") == str(data.dataroot) and meta.get("version") == (
                    data.version
                ):
                    return None, 0.0
            except RiskprepError:
                pass
        shutil.rmtree(data.logs, ignore_errors=True)  # no map tables of another extraction
        t0 = time.perf_counter()
        source = ADAPTERS[data.adapter].make(data.dataroot, data.version)
        summary = source.extract(data.logs, progress=False)
        return summary, time.perf_counter() - t0
    work = data.dataroot.parent
    stamp = _read_stamp(work)
    if reuse and stamp.get("logs"):
        try:
            open_logs(data.logs)
            return None, 0.0
        except RiskprepError:
            pass
    t0 = time.perf_counter()
    summary = NuScenesSource(data.dataroot, data.version).extract(data.logs, progress=False)
    seconds = time.perf_counter() - t0
    if stamp.get("town"):
        (work / TOWN_STAMP).write_text(json.dumps({**stamp, "logs": True}))
    return summary, seconds


def _cpu_model() -> str:
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine()


def _memory_gb() -> float | None:
    try:
        for line in Path("/proc/meminfo").read_text().splitlines():
            if line.startswith("MemTotal:"):
                return round(int(line.split()[1]) / 1024**2, 1)
    except (OSError, ValueError):
        pass
    return None


def _git_rev() -> str | None:
    try:
        rev = subprocess.run(
            ["git", "-C", str(ROOT), "rev-parse", "--short=12", "HEAD"],
            capture_output=True,
            text=True,
            check=True,
        ).stdout.strip()
        dirty = subprocess.run(
            ["git", "-C", str(ROOT), "status", "--porcelain", "--untracked-files=no"],
            capture_output=True,
            text=True,
            check=True,
        ).stdout.strip()
    except (OSError, subprocess.CalledProcessError):
        return None
    return rev + ("+dirty" if dirty else "")


def _version(dist: str) -> str | None:
    try:
        return metadata.version(dist)
    except metadata.PackageNotFoundError:
        return None


def machine() -> dict:
    """The ``machine`` line: where and from what a `make bench` run was measured."""
    usable = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count()
    return {
        "bench": "machine",
        "cpu": _cpu_model(),
        "logical_cpus": os.cpu_count(),
        "usable_cpus": usable,
        "memory_gb": _memory_gb(),
        "load_average": [round(v, 2) for v in os.getloadavg()],
        "platform": platform.platform(),
        "python": platform.python_version(),
        "versions": {
            d: _version(d) for d in ("numpy", "numba", "zarr", "torch", "nuscenes-devkit")
        },
        "git_rev": _git_rev(),
        "date": datetime.datetime.now(datetime.UTC).strftime("%Y-%m-%dT%H:%M:%SZ"),
    }


def main() -> None:
    argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    ).parse_args()
    emit(machine())


if __name__ == "__main__":
    main()


def time_loader(dataset, workers: int, batch: int) -> dict:
    """One pass of a `DataLoader` over ``dataset``: samples, seconds to the first batch (worker
    start-up included), samples/s over the pass and after the first batch."""
    import torch

    from riskworld_model.data import collate

    t0 = time.perf_counter()
    loader = torch.utils.data.DataLoader(
        dataset, batch_size=batch, num_workers=workers, collate_fn=collate, persistent_workers=False
    )
    first, first_n, n = None, 0, 0
    for b in loader:
        if first is None:
            first, first_n = time.perf_counter() - t0, len(b)
        n += len(b)
    total = time.perf_counter() - t0
    return {
        "samples": n,
        "first_batch_s": round(first, 3),
        "samples_per_s": round(n / total, 1),
        "samples_per_s_after_first": round((n - first_n) / max(total - first, 1e-9), 1),
    }
