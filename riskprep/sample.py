"""One sample, end to end: context -> rasterize -> label -> quantize.

`SamplePipeline` is the one path from a canonical-logs row to the arrays a cache stores: the build
runs `SamplePipeline.stored` for every sample, and `rasterize_sample` / `label_sample` run its
first steps for one sample token, with no store involved.
"""

from __future__ import annotations

from functools import lru_cache
from typing import Any

import numpy as np

from riskprep.codebook import Codebook
from riskprep.context import SampleContext
from riskprep.fields import FieldRasterizer, map_context
from riskprep.labels import Labeller
from riskprep.maps import MapIndex
from riskprep.raster.quantize import quantize
from riskprep.schema import sample_arrays
from riskprep.sources.base import CanonicalLogs
from riskprep.spec import CacheSpec
from riskprep.states import planning_frame


class SamplePipeline:
    """The arrays of samples of one canonical-logs folder for one spec (and codebook, for labels).

    Map indices and per-process JIT code are built once and reused across samples.
    """

    def __init__(
        self,
        logs: CanonicalLogs,
        spec: CacheSpec,
        codebook: Codebook | None = None,
        maps: dict[str, MapIndex] | None = None,
    ):
        self.logs, self.spec = logs, spec
        self.rasterizer = FieldRasterizer(logs, spec, maps)
        self.labeller = None if codebook is None else Labeller(logs, spec, codebook)

    def context(self, row: int) -> SampleContext:
        """The planning frame and map context of the sample at ``row``."""
        frame = planning_frame(self.logs, row)
        raster = self.rasterizer.map_raster(row, frame)
        return SampleContext(row, frame, map_context(raster, self.spec))

    def rasterize(self, ctx: SampleContext) -> dict[str, np.ndarray]:
        """``risk_hist`` (T_h, C, H, W) float32 in [0, 1] and ``map_layers`` (M, H, W) uint8."""
        return self.rasterizer.sample(ctx)

    def label(self, ctx: SampleContext) -> dict[str, np.ndarray]:
        """Every label and target of `riskprep.schema` (needs the codebook)."""
        if self.labeller is None:
            raise TypeError("SamplePipeline.label needs a codebook")
        return self.labeller.label(ctx)

    def stored(self, row: int) -> tuple[dict[str, np.ndarray], dict[str, Any]]:
        """Every stored array of the sample at logs row ``row`` (storage dtypes, `quantize`) and
        its index fields."""
        ctx = self.context(row)
        values = {**self.rasterize(ctx), **self.label(ctx)}
        arrays = {
            name: quantize(values[name], a.dtype, a.scale)
            for name, a in sample_arrays(self.spec).items()
        }
        logs = self.logs
        speed = float(np.hypot(*values["ego_hist"][-1, 4:6]))
        meta = {
            "token": str(logs.sample_tokens[row]),
            "scene": logs.samples.column("scene_name")[row].as_py(),
            "split": logs.samples.column("split")[row].as_py(),
            "location": logs.sample_location(row),
            "timestamp": int(logs.timestamps[row]),
            "index_in_scene": int(logs.sample_index[row]),
            "command": int(values["command"]),
            "ego_speed": speed,
            "has_full_future": bool(values["ego_fut_mask"].all()),
            "n_actors": int(values["actors_mask"][:, -1].sum()),
            "n_boxes_dropped": int(values["n_boxes_dropped"]),
        }
        return arrays, meta


def rasterize_sample(
    logs: CanonicalLogs, sample_token: str, spec: CacheSpec
) -> dict[str, np.ndarray]:
    """``risk_hist`` (T_h, C, H, W) float32 in [0, 1] (oldest frame first) and ``map_layers``
    (M, H, W) uint8 of one sample, channel orders ``spec.channels.risk`` / ``spec.channels.map``.

    Raises:
        UnknownSampleError (a KeyError): naming the token if the sample is not in the logs.
    """
    pipeline = _pipeline(logs, spec)
    return pipeline.rasterize(pipeline.context(logs.row_of(sample_token)))


def label_sample(
    logs: CanonicalLogs, sample_token: str, spec: CacheSpec, codebook: Codebook
) -> dict[str, np.ndarray]:
    """Labels and targets of one sample (names of `riskprep.schema`), usable without any store.

    Raises:
        UnknownSampleError (a KeyError): naming the token if the sample is not in the logs.
    """
    row = logs.row_of(sample_token)
    return Labeller(logs, spec, codebook).label(_pipeline(logs, spec).context(row))


@lru_cache(maxsize=4)
def _pipeline(logs: CanonicalLogs, spec: CacheSpec) -> SamplePipeline:
    """One pipeline per logs and spec, so that repeated one-sample calls reuse its map indices
    (about 1.6 s to build per real nuScenes location)."""
    return SamplePipeline(logs, spec)
