"""What the benchmark scripts share: the synthetic town and its canonical logs, JSON-line output,
and the ``machine`` line that `make bench` writes first.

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
import subprocess
import sys
import tempfile
import time
from collections.abc import Iterator
from dataclasses import dataclass
from importlib import metadata
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
DEFAULT_SPEC = ROOT / "cache_specs" / "nuscenes_drf.toml"
"""The default spec of the benchmarks (the paper defaults, 128 x 128 at 0.5 m)."""
VERSION = "v1.0-trainval"
"""nuScenes version folder of the synthetic town."""
TOWN_STAMP = "bench_town.json"
"""File in the work folder recording the town written there (and whether its logs exist)."""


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

    @property
    def reused(self) -> bool:
        return self.summary is None


def add_workdir_option(parser: argparse.ArgumentParser) -> None:
    """``--workdir``: the folder of the town and its logs, reused by `synthetic_logs` when its
    settings match (default: a temporary folder, `work_folder`)."""
    parser.add_argument(
        "--workdir",
        type=Path,
        default=None,
        help="folder of the town and its logs, reused when its settings match "
        "(default: a temporary folder)",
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


def extract_logs(town: Town, reuse: bool = False):
    """Canonical logs of ``town`` into ``town.logs`` (``riskprep extract``, in this process).

    Returns ``(ExtractSummary, seconds)``, or ``(None, 0.0)`` when ``reuse`` and the logs of this
    very town are there already and open (current extractor version)."""
    from riskprep.errors import RiskprepError
    from riskprep.sources import open_logs
    from riskprep.sources.nuscenes import NuScenesSource

    work = town.dataroot.parent
    stamp = _read_stamp(work)
    if reuse and stamp.get("logs"):
        try:
            open_logs(town.logs)
            return None, 0.0
        except RiskprepError:
            pass
    t0 = time.perf_counter()
    summary = NuScenesSource(town.dataroot, town.version).extract(town.logs, progress=False)
    seconds = time.perf_counter() - t0
    if stamp.get("town"):
        (work / TOWN_STAMP).write_text(json.dumps({**stamp, "logs": True}))
    return summary, seconds


def synthetic_logs(
    work: Path,
    scenes: int,
    density: float,
    blocks: tuple[int, int] = (2, 2),
    seed: int = 0,
    reuse: bool = True,
) -> Town:
    """`write_town` then `extract_logs`, for the benchmarks that time neither: the town with
    its canonical logs in ``town.logs``, reused from an earlier run in ``work`` when it fits."""
    town = write_town(work, scenes, density, blocks, seed, reuse=reuse)
    extract_logs(town, reuse=reuse)
    return town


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
