"""Dataset adapters that write canonical logs, the registry naming them, and the reader for them.

`ADAPTERS` maps a source name (``riskprep extract --source``, ``BuildRequest.source``) to its
`Adapter`: how to make the `Source` of a dataroot and version, and the version a build extracts
by default. A next source (Waymo, nuPlan) adds a module here and one entry (docs/sources.md says
what it implements).
"""

from __future__ import annotations

import typing
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Literal

from riskprep.sources.base import (
    CanonicalLogs,
    ExtractSummary,
    LogsError,
    Skip,
    Source,
    open_logs,
)


@dataclass(frozen=True)
class Adapter:
    """A registered source.

    Attributes:
        make: ``(dataroot, version) -> Source``.
        default_version: the version a build extracts when none is given.
        options: ``version -> `` the ``riskprep extract`` options that select it (after
            ``--dataroot D``), for messages.
    """

    make: Callable[[Path, str], Source]
    default_version: str
    options: Callable[[str], str]


def _nuscenes(dataroot: Path, version: str) -> Source:
    from riskprep.sources.nuscenes import NuScenesSource

    return NuScenesSource(dataroot, version)


def _av2(dataroot: Path, version: str) -> Source:
    from riskprep.sources.av2 import AV2Source

    return AV2Source.from_version(dataroot, version)


def _av2_options(version: str) -> str:
    from riskprep.sources.av2 import split_of_version

    split = split_of_version(version)
    return "--source av2" + (f" --split {split}" if split else "")


ADAPTERS: dict[str, Adapter] = {
    "nuscenes": Adapter(_nuscenes, "v1.0-trainval", lambda version: f"--version {version}"),
    "av2": Adapter(_av2, "av2-sensor", _av2_options),
}
"""Source name -> `Adapter`, in `SOURCE_NAMES` order."""

SourceName = Literal["nuscenes", "av2"]
"""The registered sources (the keys of `ADAPTERS`)."""
SOURCE_NAMES: tuple[str, ...] = typing.get_args(SourceName)

__all__ = [
    "ADAPTERS",
    "SOURCE_NAMES",
    "Adapter",
    "CanonicalLogs",
    "ExtractSummary",
    "LogsError",
    "Skip",
    "SourceName",
    "open_logs",
]
