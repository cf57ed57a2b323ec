"""Visual frontends: ``none`` (risk only) or ``precomputed`` per-sample BEV features from a zarr
folder.

A precomputed store (for example GeoBEV exports) is a zarr v3 group holding one array per sample,
named by the sample token, of shape (C_v, H_v, W_v). The group attributes describe the grid:

* ``extent``: [x_min, x_max, y_min, y_max] of the visual grid in the planning frame (current
  LIDAR_TOP frame, x right, y forward), metres;
* ``shape``: [C_v, H_v, W_v].

The arrays follow the raster convention of the README's Frames section (row 0 at the far-forward
edge ``y_max``, column 0 at ``x_min``); an exporter whose BEV rows run rearward-to-forward flips
them before writing. The network reads the features batched as ``inputs["visual"]``
(B, C_v, H_v, W_v) float; `PrecomputedBEV.config_overrides` gives the config fields that describe
the grid.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch
import zarr

from riskprep.errors import InputError, UnknownSampleError
from riskworld_model.grid import Grid


class PrecomputedBEV:
    """Read-only access to a precomputed BEV feature store (see the module docstring).

    Args:
        path: the zarr v3 folder.

    Raises:
        FileNotFoundError: no store at ``path``.
        ValueError: the attributes are missing or malformed.
    """

    def __init__(self, path: str | Path) -> None:
        self.path = Path(path)
        if not (self.path / "zarr.json").exists():
            raise FileNotFoundError(f"{self.path}: not a zarr v3 folder (no zarr.json)")
        self.root = zarr.open_group(str(self.path), mode="r", zarr_format=3)
        attrs = dict(self.root.attrs)
        try:
            x0, x1, y0, y1 = (float(v) for v in attrs["extent"])
            c, h, w = (int(v) for v in attrs["shape"])
        except (KeyError, TypeError, ValueError) as exc:
            raise InputError(
                f"{self.path}: attributes need extent [x_min, x_max, y_min, y_max] "
                "and shape [C, H, W]"
            ) from exc
        if x1 <= x0 or y1 <= y0 or min(c, h, w) < 1:
            raise InputError(
                f"{self.path}: invalid extent {attrs['extent']} or shape {attrs['shape']}"
            )
        self.extent = (x0, x1, y0, y1)
        self.shape = (c, h, w)

    @property
    def grid(self) -> Grid:
        """The visual grid."""
        return Grid(*self.extent, self.shape[1], self.shape[2])

    def config_overrides(self) -> dict[str, Any]:
        """The `RiskWorldConfig` fields of this store, for
        ``RiskWorldConfig.from_spec(..., **overrides)``."""
        c, h, w = self.shape
        return dict(
            visual="precomputed", visual_channels=c, visual_extent=self.extent, visual_shape=(h, w)
        )

    def __contains__(self, token: str) -> bool:
        return token in self.root

    def __getitem__(self, token: str) -> np.ndarray:
        """The features (C_v, H_v, W_v) float32 of one sample token."""
        if token not in self.root:
            raise UnknownSampleError(f"{self.path}: no BEV features for sample token {token!r}")
        array = np.asarray(self.root[token][...], dtype=np.float32)
        if array.shape != self.shape:
            raise InputError(
                f"{self.path}/{token}: shape {array.shape}, the store declares {self.shape}"
            )
        return array

    def load(self, tokens: Sequence[str]) -> torch.Tensor:
        """The batched features (B, C_v, H_v, W_v) float32 of sample tokens, in order."""
        return torch.from_numpy(np.stack([self[t] for t in tokens]))


def write_precomputed(
    path: str | Path,
    features: Mapping[str, np.ndarray],
    extent: tuple[float, float, float, float],
    dtype: str = "float16",
) -> None:
    """Write a precomputed BEV store: one array per sample token, all of one shape (C_v, H_v, W_v).

    Args:
        path: the zarr v3 folder to create (overwritten).
        features: sample token -> (C_v, H_v, W_v) features in the raster convention.
        extent: (x_min, x_max, y_min, y_max) of the grid in the planning frame, metres.
        dtype: stored dtype.
    """
    shapes = {np.shape(a) for a in features.values()}
    if len(shapes) != 1 or len(next(iter(shapes))) != 3:
        raise InputError(f"all features must share one (C, H, W) shape, got {sorted(shapes)}")
    (shape,) = shapes
    root = zarr.open_group(str(path), mode="w", zarr_format=3)
    root.attrs.update({"extent": [float(v) for v in extent], "shape": list(shape)})
    for token, array in features.items():
        root.create_array(token, shape=shape, dtype=dtype, chunks=shape)[...] = np.asarray(
            array, dtype=dtype
        )
