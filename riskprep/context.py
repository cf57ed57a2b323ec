"""The records one sample's rasterizer and labeller share: its map context and its sample context.

They live below every module that reads them (`riskprep.fields`, `riskprep.labels`,
`riskprep.targets`, `riskprep.sample`, which builds them), so that none of those imports another
to name them.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from riskprep.geometry import Frame
from riskprep.maps import MapRaster
from riskprep.sources.base import CanonicalLogs
from riskprep.spec import NormalizeSpec
from riskprep.states import ActorStates, actor_states


@dataclass(frozen=True)
class MapContext:
    """What every frame of one sample shares: the map raster and its raw static-map risk
    (`riskprep.fields.map_context` builds it).

    Attributes:
        raster: the sample's map layers.
        static_map: (H, W) float64 raw static-map risk of the map alone.
        normalized: memo of `riskprep.fields.normalized_static_map` per normalization (frames
            without static objects share it).
    """

    raster: MapRaster
    static_map: np.ndarray
    normalized: dict[NormalizeSpec, np.ndarray] = field(
        default_factory=dict, compare=False, repr=False
    )


@dataclass(frozen=True)
class SampleContext:
    """Per-sample state shared by the rasterizer and the labeller.

    Attributes:
        row: the sample's row in the canonical samples table.
        frame: its planning frame.
        maps: its map raster and raw static-map risk.
        _actors: memo of `actors` (history and future keyframes are needed several times).
    """

    row: int
    frame: Frame
    maps: MapContext
    _actors: dict[int, ActorStates] = field(default_factory=dict, compare=False, repr=False)

    def actors(self, logs: CanonicalLogs, row: int) -> ActorStates:
        """Every box of keyframe ``row`` in this sample's frame, computed once per sample."""
        if row not in self._actors:
            self._actors[row] = actor_states(logs, row, self.frame)
        return self._actors[row]
