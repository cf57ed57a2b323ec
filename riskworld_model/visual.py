"""Visual inputs: ``precomputed`` per-sample BEV features from a zarr folder, and `VisualSource`,
where a run's visual input comes from (``none``, ``camera`` images, or a ``precomputed`` store).

A precomputed store (for example GeoBEV exports) is a zarr v3 group holding one array per sample,
named by the sample token, of shape (C_v, H_v, W_v). The group attributes describe the grid:

* ``extent``: [x_min, x_max, y_min, y_max] of the visual grid in the planning frame (current
  LIDAR_TOP frame, x right, y forward), metres;
* ``shape``: [C_v, H_v, W_v].

The arrays follow the raster convention of docs/cache.md's Frames section (row 0 at the far-forward
edge ``y_max``, column 0 at ``x_min``); an exporter whose BEV rows run rearward-to-forward flips
them before writing. The network reads the features batched as ``inputs["visual"]``
(B, C_v, H_v, W_v) float; `PrecomputedBEV.config_overrides` gives the config fields that describe
the grid.
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
import zarr

from riskprep.choices import check_choices
from riskprep.errors import InputError, UnknownSampleError
from riskworld_model.config import Visual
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
    features: Mapping[str, np.ndarray] | Iterable[tuple[str, np.ndarray]],
    extent: tuple[float, float, float, float],
    dtype: str = "float16",
) -> int:
    """Write a precomputed BEV store: one array per sample token, all of one shape (C_v, H_v, W_v).

    Args:
        path: the zarr v3 folder to create (overwritten).
        features: sample token -> (C_v, H_v, W_v) features in the raster convention, as a mapping
            or as (token, array) pairs (written as they come: an exporter holds one batch).
        extent: (x_min, x_max, y_min, y_max) of the grid in the planning frame, metres.
        dtype: stored dtype.

    Returns:
        The number of samples written.
    """
    pairs = iter(features.items() if isinstance(features, Mapping) else features)
    root, shape, n = None, None, 0
    for token, array in pairs:
        array = np.asarray(array)
        if shape is None:
            shape = array.shape
            if len(shape) != 3:
                raise InputError(f"features must be (C, H, W), got {shape} for {token!r}")
            root = zarr.open_group(str(path), mode="w", zarr_format=3)
            root.attrs.update({"extent": [float(v) for v in extent], "shape": list(shape)})
        elif array.shape != shape:
            raise InputError(
                f"all features must share one (C, H, W) shape: {token!r} is {array.shape}, "
                f"the first {shape}"
            )
        root.create_array(token, shape=shape, dtype=dtype, chunks=shape)[...] = array.astype(dtype)
        n += 1
    if root is None:
        raise InputError("no features to write")
    return n


@dataclass(frozen=True)
class VisualSource:
    """Where a run's visual input comes from (``riskworld train`` / ``eval`` ``--visual``).

    Attributes:
        mode: ``none`` (risk only), ``camera`` (the built-in encoder on the six images) or
            ``precomputed`` (BEV features from a store, e.g. `riskworld features` or a GeoBEV
            export).
        store: the precomputed store's folder (``precomputed`` only).
        camera_root: the nuScenes dataroot of the images (``camera``, unless ``stored_images``).
        stored_images: read the images the cache stores (``cameras.store_images``).
    """

    mode: Visual = "none"
    store: str | None = None
    camera_root: str | None = None
    stored_images: bool = False

    def __post_init__(self) -> None:
        check_choices(self)
        if (self.mode == "precomputed") != (self.store is not None):
            raise InputError("a precomputed visual source needs its store (precomputed:PATH)")
        images = self.camera_root is not None or self.stored_images
        if self.mode == "camera" and (self.camera_root is not None) == self.stored_images:
            raise InputError(
                "visual camera reads the images from --camera-root DATAROOT or from the cache's "
                "stored images (--stored-images): give exactly one"
            )
        if self.mode != "camera" and images:
            raise InputError(
                f"--camera-root / --stored-images need --visual camera, not {self.mode}"
            )

    @classmethod
    def parse(
        cls, text: str, camera_root: str | None = None, stored_images: bool = False
    ) -> VisualSource:
        """``none``, ``camera`` or ``precomputed:PATH``."""
        mode, _, store = text.partition(":")
        return cls(mode, store or None, camera_root, stored_images)

    def config_overrides(self) -> dict[str, Any]:
        """The `RiskWorldConfig` fields of a new model reading this source."""
        if self.mode == "camera":
            return {"visual": "camera"}
        if self.mode == "precomputed":
            return PrecomputedBEV(self.store).config_overrides()
        return {}

    def dataset_kwargs(self, config) -> dict[str, Any]:
        """The `riskworld_model.data.RiskCacheDataset` arguments that give a model of ``config``
        its visual input.

        Raises:
            InputError: the model reads another visual input than this source gives.
        """
        if config.visual != self.mode:
            hint = {
                "camera": "--visual camera with --camera-root DATAROOT or --stored-images",
                "precomputed": "--visual precomputed:PATH",
                "none": "no --visual",
            }[config.visual]
            raise InputError(
                f"the model reads visual={config.visual!r} but the visual source is "
                f"{self.mode!r}: give {hint}"
            )
        if self.mode == "camera":
            return {
                "camera_root": self.camera_root,
                "stored_images": self.stored_images,
                "camera_size": tuple(config.camera_size),
            }
        if self.mode == "precomputed":
            return {"visual_store": self.store}
        return {}
