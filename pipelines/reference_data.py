"""Where third-party reference data is found: beside the repository, never in it.

The real-data tests and the benchmarks read data of other parties (nuScenes and Argoverse 2, both
CC BY-NC-SA 4.0) that this repository does not ship. A `ReferenceData` is found, in this order:

1. at the path of its environment variable (``RISKWORLD_REAL_MINI`` for nuScenes v1.0-mini,
   ``RISKWORLD_AV2_ROOT`` for Argoverse 2): a user's own download;
2. at ``../shared/data/<folder>`` beside the checkout (developer machines and CI have it there);
3. nowhere: the tests that need it are skipped with `ReferenceData.missing` as their one reason,
   and the benchmarks write a ``"skipped"`` line with it.

Standard library only: ``tests/conftest.py`` and the benchmark scripts import it.
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
SHARED_DATA = ROOT.parent / "shared" / "data"
"""The reference shelf beside the checkout (read-only; not part of the repository)."""


@dataclass(frozen=True)
class ReferenceData:
    """One kind of reference data.

    Attributes:
        env: the environment variable that points at a copy (wins when set).
        folder: its folder name under `SHARED_DATA`.
        what: what it is, for the skip reason.
    """

    env: str
    folder: str
    what: str

    def find(self) -> Path | None:
        """The path of ``env`` when set (checked by its user), else the shelf's folder when it
        exists, else None."""
        if value := os.environ.get(self.env):
            return Path(value)
        path = SHARED_DATA / self.folder
        return path if path.is_dir() else None

    @property
    def missing(self) -> str:
        """The one line saying both ways to provide it."""
        return (
            f"{self.what} not found: set {self.env}=/path/to/it, or place the reference data at "
            f"{SHARED_DATA / self.folder} beside the checkout"
        )


NUSCENES_MINI = ReferenceData(
    "RISKWORLD_REAL_MINI",
    "nuscenes_mini_real",
    "real nuScenes v1.0-mini (a dataroot with v1.0-mini/*.json and maps/expansion/*.json)",
)
"""nuScenes v1.0-mini metadata and vector maps: the reference dataroot (8 ``mini_train`` scenes)
or any download of v1.0-mini."""

AV2 = ReferenceData(
    "RISKWORLD_AV2_ROOT", "av2", "an Argoverse 2 sensor root (sensor/<split>/<log_id>/)"
)
"""Argoverse 2 sensor-dataset logs (annotations, ego poses, vector maps; no sweeps or images): the
reference root holds one val log, ``sensor/val/adcf7d18-0510-35b0-a2fa-b4cea13a6d76/``."""
