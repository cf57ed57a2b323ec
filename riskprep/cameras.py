"""Camera records: the six nuScenes surround cameras of each sample, as a cache stores them.

A cache built from a dataroot with camera images holds, per sample and camera, the image file
(relative to the dataroot), its size, the pinhole intrinsics and the camera-to-planning-frame
transform at the camera's own timestamp (nuScenes cameras fire at other times than LIDAR_TOP, so
the ego pose of each camera's sample_data is used). Frames: the camera frame is x right, y down,
z forward (metres); the planning frame is the sample's LIDAR_TOP frame (x right, y forward).
Images themselves are not copied into the cache unless the spec asks for it
(``cameras.store_images``).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from riskprep.errors import CacheError

CAMERAS = (
    "CAM_FRONT",
    "CAM_FRONT_RIGHT",
    "CAM_FRONT_LEFT",
    "CAM_BACK",
    "CAM_BACK_LEFT",
    "CAM_BACK_RIGHT",
)
"""The six nuScenes camera channels, in the order of the cache's camera axis (the order of
nuScenes-based BEV detectors such as BEVDet and BEVFusion)."""


@dataclass(frozen=True)
class CameraRecords:
    """Camera records of a cache, by cache row (``N`` samples, ``C`` channels).

    Attributes:
        channels: the camera channels, in order of the camera axis.
        tokens: (N,) object, sample token of each row.
        filename: (N, C) object, image path relative to the dataroot ('' where the sample has no
            image of that channel).
        width, height: (N, C) int32 image size in pixels (0 where missing).
        intrinsic: (N, C, 3, 3) float64 pinhole matrix at that size (NaN where missing).
        cam_to_plan: (N, C, 4, 4) float64 homogeneous transform from the camera frame to the
            planning frame (NaN where missing).
        stored: whether the cache holds resized JPEG bytes of the images (`cameras.store_images`).
    """

    channels: tuple[str, ...]
    tokens: np.ndarray
    filename: np.ndarray
    width: np.ndarray
    height: np.ndarray
    intrinsic: np.ndarray
    cam_to_plan: np.ndarray
    stored: bool = False

    @property
    def present(self) -> np.ndarray:
        """(N, C) bool, True where the sample has an image of that channel."""
        return self.filename != ""

    def require(self, row: int) -> None:
        """Raise `CacheError` naming the sample token and the channels if row ``row`` lacks a
        camera image."""
        missing = [c for c, ok in zip(self.channels, self.present[row], strict=True) if not ok]
        if missing:
            raise CacheError(
                f"sample {self.tokens[row]}: no camera image for {', '.join(missing)} in the "
                "cache's camera records (the dataroot had no such sample_data keyframe)"
            )
