"""Camera images of a cache's samples, decoded, resized and cropped to the network's input size.

::

    from riskworld_model.cameras import CameraLoader
    loader = CameraLoader(cache.cameras, "/data/nuscenes", camera_size=(704, 256))
    sample = loader.load(row)      # images (C, 3, 256, 704) uint8, cam_intrinsic, cam_to_plan

The geometry (BEVDet resize and crop, intrinsics, pixel convention) is `riskprep.images`. There
is no train-time augmentation here: the geometry changes only by that fixed resize and crop.
"""

from __future__ import annotations

import os
from collections.abc import Callable, Sequence
from pathlib import Path

import numpy as np

from riskprep.cameras import CameraRecords
from riskprep.errors import CacheError, InputError
from riskprep.images import adjust_intrinsic, decode_image, fit_geometry, pixel_size

__all__ = ["CameraLoader"]


class CameraLoader:
    """Loads the camera images of cache rows, from the nuScenes dataroot or from the JPEG bytes
    a cache stores (``cameras.store_images``).

    Args:
        records: the cache's camera records (`riskprep.cameras.CameraRecords`).
        camera_root: the nuScenes dataroot the records' filenames are relative to, or None to
            read ``stored``.
        camera_size: (W, H), the size of every output image.
        stored: row -> {channel: JPEG bytes} (`riskprep.store.reader.RiskCache.stored_images`);
            those images are at ``records.stored_size`` and their intrinsics follow it.

    The loader holds no open file and pickles to DataLoader workers.
    """

    def __init__(
        self,
        records: CameraRecords,
        camera_root: str | os.PathLike | None,
        camera_size: tuple[int, int],
        stored: Callable[[int], dict[str, bytes]] | None = None,
    ) -> None:
        if records.filename.size == 0 or not records.present.any():
            raise CacheError(
                "this cache has no camera records: the dataroot it was built from has no camera "
                "sample_data (for example the real mini fixture of tests/data); build it from a "
                "dataroot with CAM_* images"
            )
        if (camera_root is None) == (stored is None):
            raise InputError("give the images' source: camera_root (a dataroot) or stored")
        if stored is not None and records.stored_size is None:
            raise CacheError(
                "this cache stores no camera images (spec cameras.store_images = false): "
                "load them from the dataroot (camera_root=DATAROOT)"
            )
        root = None if camera_root is None else Path(camera_root)
        if root is not None and not root.is_dir():
            raise InputError(f"camera_root {str(root)!r} is not a folder (the nuScenes dataroot)")
        self.records = records
        self.root = root
        self.stored = stored
        self.size = pixel_size(camera_size, "camera_size")
        self.channels = tuple(records.channels)

    def __len__(self) -> int:
        return len(self.records.tokens)

    def load(self, row: int) -> dict[str, np.ndarray]:
        """The camera images of cache row ``row``.

        Returns:
            images: (C, 3, H, W) uint8; cam_intrinsic: (C, 3, 3) float32, adjusted to the
            resize and crop; cam_to_plan: (C, 4, 4) float32, as stored.

        Raises:
            CacheError: the sample lacks a channel (`CameraRecords.require`).
            DatarootError: an image file is missing, unreadable or of another size.
        """
        C, (W, H) = len(self.channels), self.size
        images = np.empty((1, C, 3, H, W), np.uint8)
        intrinsic = np.empty((1, C, 3, 3), np.float32)
        cam_to_plan = np.empty((1, C, 4, 4), np.float32)
        self.load_into([row], images, intrinsic, cam_to_plan)
        return {"images": images[0], "cam_intrinsic": intrinsic[0], "cam_to_plan": cam_to_plan[0]}

    def load_into(
        self,
        rows: Sequence[int] | np.ndarray,
        images: np.ndarray,
        intrinsic: np.ndarray,
        cam_to_plan: np.ndarray,
    ) -> None:
        """Load rows ``rows`` into preallocated arrays (for example shared-memory batches):
        ``images`` (B, C, 3, H, W) uint8, ``intrinsic`` (B, C, 3, 3) and ``cam_to_plan``
        (B, C, 4, 4) float32, B = len(rows). Raises as `load`; the arrays are then partly
        written."""
        rows = np.asarray(rows)
        B, C, (W, H) = len(rows), len(self.channels), self.size
        for name, a, shape, dtype in (
            ("images", images, (B, C, 3, H, W), np.uint8),
            ("intrinsic", intrinsic, (B, C, 3, 3), np.float32),
            ("cam_to_plan", cam_to_plan, (B, C, 4, 4), np.float32),
        ):
            if a.shape != shape or a.dtype != dtype:
                raise InputError(
                    f"{name} must be {np.dtype(dtype)} of shape {shape}, got {a.dtype} {a.shape}"
                )
        if rows.ndim != 1 or (B and not np.issubdtype(rows.dtype, np.integer)):
            raise InputError(f"rows must be a sequence of ints, got {rows!r}")
        n = len(self)
        r = self.records
        for b, row in enumerate(rows.tolist()):
            if not 0 <= row < n:
                raise InputError(f"row {row} is out of range: the camera records hold {n} rows")
            r.require(row)
            token = str(r.tokens[row])
            jpegs = self.stored(row) if self.stored is not None else {}
            for c, channel in enumerate(self.channels):
                size = (int(r.width[row, c]), int(r.height[row, c]))
                k = r.intrinsic[row, c]
                if self.stored is None:
                    source, expect, where = self.root / r.filename[row, c], size, None
                else:
                    if channel not in jpegs:
                        raise CacheError(f"sample {token}: no stored image of {channel}")
                    source, expect, where = jpegs[channel], r.stored_size, "stored in the cache"
                    k = adjust_intrinsic(k, fit_geometry(size, r.stored_size))
                pixels, g = decode_image(source, self.size, token, channel, expect, where)
                images[b, c] = pixels.transpose(2, 0, 1)
                intrinsic[b, c] = adjust_intrinsic(k, g)
            cam_to_plan[b] = r.cam_to_plan[row]
