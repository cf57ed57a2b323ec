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
        stored_size: (width, height) of the JPEG bytes the cache stores of every image
            (`cameras.store_images`; `riskprep.images.fit_geometry` of the original size), None
            when it stores none.
    """

    channels: tuple[str, ...]
    tokens: np.ndarray
    filename: np.ndarray
    width: np.ndarray
    height: np.ndarray
    intrinsic: np.ndarray
    cam_to_plan: np.ndarray
    stored_size: tuple[int, int] | None = None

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


def homogeneous(rotation: np.ndarray, translation: np.ndarray) -> np.ndarray:
    """(..., 4, 4) rigid transforms from rotations (..., 3, 3) and translations (..., 3)."""
    out = np.zeros((*rotation.shape[:-2], 4, 4))
    out[..., :3, :3] = rotation
    out[..., :3, 3] = translation
    out[..., 3, 3] = 1.0
    return out


def camera_table(logs, rows: np.ndarray):
    """The cache's camera table (`riskprep.store.layout.CAMERAS_SCHEMA`) for cache rows that are
    the logs rows ``rows``: one row per camera image, in cache-row and `CAMERAS` order, with the
    camera -> planning-frame transform of the camera's own ego pose."""
    import pyarrow as pa

    from riskprep.geometry import quat_to_matrix
    from riskprep.store.layout import CAMERAS_SCHEMA

    c = logs.cameras
    take = np.concatenate([np.arange(logs.cam_start[r], logs.cam_end[r]) for r in rows] or [[]])
    take = take.astype(np.int64)
    cache_row = np.repeat(np.arange(len(rows)), logs.cam_end[rows] - logs.cam_start[rows])

    def vec(name: str, width: int) -> np.ndarray:
        flat = c.column(name).combine_chunks().values.to_numpy(zero_copy_only=False)
        return flat.reshape(-1, width).astype(np.float64)[take]

    cam_to_global = homogeneous(
        quat_to_matrix(vec("ego_rotation", 4)), vec("ego_translation", 3)
    ) @ homogeneous(quat_to_matrix(vec("rotation", 4)), vec("translation", 3))
    s = rows[cache_row]
    lidar_to_global = homogeneous(quat_to_matrix(logs.ego_q[s]), logs.ego_t[s]) @ homogeneous(
        quat_to_matrix(logs.lidar_q[s]), logs.lidar_t[s]
    )
    to_plan = np.linalg.inv(lidar_to_global)
    picked = c.take(pa.array(take))
    return pa.Table.from_pydict(
        {
            "row": cache_row.astype(np.int64),
            "channel": picked.column("channel"),
            "token": picked.column("token"),
            "filename": picked.column("filename"),
            "timestamp": picked.column("timestamp"),
            "width": picked.column("width"),
            "height": picked.column("height"),
            "intrinsic": picked.column("intrinsic"),
            "cam_to_plan": pa.FixedSizeListArray.from_arrays(
                pa.array((to_plan @ cam_to_global).reshape(-1)), 16
            ),
        },
        schema=CAMERAS_SCHEMA,
    )


def camera_records(
    table, tokens: np.ndarray, stored_size: tuple[int, int] | None = None
) -> CameraRecords:
    """`CameraRecords` of a cache from its camera table and its index tokens (by row)."""
    n, nc = len(tokens), len(CAMERAS)
    rows = table.column("row").to_numpy()
    cam = np.array([CAMERAS.index(ch) for ch in table.column("channel").to_pylist()], np.int64)
    filename = np.full((n, nc), "", dtype=object)
    width, height = np.zeros((n, nc), np.int32), np.zeros((n, nc), np.int32)
    intrinsic = np.full((n, nc, 3, 3), np.nan)
    cam_to_plan = np.full((n, nc, 4, 4), np.nan)
    if len(rows):
        filename[rows, cam] = table.column("filename").to_pylist()
        width[rows, cam] = table.column("width").to_numpy()
        height[rows, cam] = table.column("height").to_numpy()
        for name, out, shape in (
            ("intrinsic", intrinsic, (3, 3)),
            ("cam_to_plan", cam_to_plan, (4, 4)),
        ):
            flat = table.column(name).combine_chunks().values.to_numpy(zero_copy_only=False)
            out[rows, cam] = flat.reshape(-1, *shape)
    return CameraRecords(
        CAMERAS, tokens, filename, width, height, intrinsic, cam_to_plan, stored_size
    )


def stored_images(logs, rows: np.ndarray, first_row: int, size: tuple[int, int], quality: int):
    """The images of logs rows ``rows`` (cache rows ``first_row``..) re-encoded for the cache
    (``cameras.store_images``): each decoded from the logs' dataroot, resized and cropped to
    ``size`` (`riskprep.images.fit_geometry`) and encoded as JPEG at ``quality``; one table of
    `riskprep.store.layout.IMAGES_SCHEMA` per sample, in `CAMERAS` order.

    Raises:
        CacheError: the logs do not name their dataroot.
        DatarootError: an image is missing or unreadable, naming the sample, channel and file.
    """
    from pathlib import Path

    import pyarrow as pa

    from riskprep.images import decode_image, encode_jpeg
    from riskprep.store.layout import IMAGES_SCHEMA

    dataroot = logs.meta.get("dataroot")
    if not dataroot:
        raise CacheError(f"{logs.root}: cameras.store_images needs logs that name their dataroot")
    out = []
    for i, r in enumerate(rows):
        cams = logs.cameras.slice(logs.cam_start[r], logs.cam_end[r] - logs.cam_start[r])
        cams = cams.select(["channel", "filename", "width", "height"]).to_pylist()
        jpegs = [
            encode_jpeg(
                decode_image(
                    Path(dataroot) / cam["filename"],
                    size,
                    logs.sample_tokens[r],
                    cam["channel"],
                    (cam["width"], cam["height"]),
                )[0],
                quality,
            )
            for cam in cams
        ]
        out.append(
            pa.Table.from_pydict(
                {
                    "row": [first_row + i] * len(cams),
                    "channel": [cam["channel"] for cam in cams],
                    "jpeg": jpegs,
                },
                schema=IMAGES_SCHEMA,
            )
        )
    return out
