"""Camera images of a cache's samples, decoded, resized and cropped to the network's input size.

::

    from riskworld_model.cameras import CameraLoader
    loader = CameraLoader(cache.cameras, "/data/nuscenes", camera_size=(704, 256))
    sample = loader.load(row)      # images (C, 3, 256, 704) uint8, cam_intrinsic, cam_to_plan

Each image becomes the network's (W, H) the BEVDet way (`fit_geometry`): scaled so that its width
fits, then cropped from the top (the sky goes, the road stays); an image too wide for that is
scaled to fit the height and cropped evenly left and right. The intrinsics follow the image
(`adjust_intrinsic`); the camera-to-planning-frame transforms do not change. There is no
train-time augmentation here: the geometry changes only by that fixed resize and crop.

Pixel convention: continuous image coordinates, image point (u, v) lies in pixel
(floor(u), floor(v)) and pixel centres are at +0.5. In that convention Pillow's resampling maps
u' = u * scale exactly, so ``K' = S @ K`` with
``S = [[scale, 0, -crop_x], [0, scale, -crop_y], [0, 0, 1]]``.

Decoding uses numpy and Pillow only (no torch): JPEGs are decoded by libjpeg at a reduced DCT scale
(1/2, 1/4 or 1/8) when that still leaves at least the resized size (`Image.draft`), which is what
makes 1600x900 nuScenes images fast to load at 704x256.
"""

from __future__ import annotations

import os
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from PIL import Image

from riskprep.cameras import CameraRecords
from riskprep.errors import CacheError, DatarootError, InputError

__all__ = ["CameraLoader", "ImageGeometry", "adjust_intrinsic", "fit_geometry", "load_image"]


@dataclass(frozen=True)
class ImageGeometry:
    """How an image of size (w0, h0) becomes (W, H): resize by `scale` (both axes), then crop
    `crop_x`, `crop_y` pixels off the left/top.

    Attributes:
        scale: the resize factor of both axes (image coordinates u' = u * scale - crop_x).
        crop_x, crop_y: pixels cropped off the left and the top of the resized image.
        resized: (w1, h1), the resized size before the crop.
    """

    scale: float
    crop_x: int
    crop_y: int
    resized: tuple[int, int]


def _size(value: object, what: str) -> tuple[int, int]:
    """``value`` as a (width, height) of two positive ints, else `InputError`."""
    try:
        w, h = value  # type: ignore[misc]
    except (TypeError, ValueError):
        raise InputError(f"{what} must be (width, height), got {value!r}") from None
    for v in (w, h):
        if isinstance(v, bool) or not isinstance(v, int | np.integer) or v <= 0:
            raise InputError(f"{what} must be two positive ints (width, height), got {value!r}")
    return int(w), int(h)


def fit_geometry(size: tuple[int, int], out: tuple[int, int]) -> ImageGeometry:
    """The resize and crop that turn an image of ``size`` = (w0, h0) into ``out`` = (W, H).

    BEVDet's convention: scale = W / w0 and h1 = round(h0 * scale); if h1 >= H, crop the
    h1 - H top rows (keep the bottom, the road). Otherwise the height binds: scale = H / h0,
    w1 = round(w0 * scale), and the width is cropped evenly, crop_x = (w1 - W) // 2. For 1600x900
    -> (704, 256): scale 0.44, resized (704, 396), crop_y 140.
    """
    w0, h0 = _size(size, "image size")
    width, height = _size(out, "output size")
    scale = width / w0
    h1 = round(h0 * scale)
    if h1 >= height:
        return ImageGeometry(scale=scale, crop_x=0, crop_y=h1 - height, resized=(width, h1))
    scale = height / h0
    w1 = max(round(w0 * scale), width)  # w0 * H / h0 > W here; max() only guards the rounding
    return ImageGeometry(scale=scale, crop_x=(w1 - width) // 2, crop_y=0, resized=(w1, height))


def adjust_intrinsic(K: np.ndarray, g: ImageGeometry) -> np.ndarray:
    """The intrinsics of the resized and cropped image: fx, fy, cx, cy (and any skew) times
    ``g.scale``, then cx -= crop_x and cy -= crop_y (``S @ K``, see the module docstring).

    Args:
        K: (..., 3, 3) pinhole matrices of the original image.
        g: the geometry from `fit_geometry`.

    Returns:
        (..., 3, 3) float64 (or K's wider float dtype), a new array.
    """
    K = np.asarray(K)
    if K.ndim < 2 or K.shape[-2:] != (3, 3):
        raise InputError(f"intrinsic matrices must have shape (..., 3, 3), got {K.shape}")
    S = np.array(
        [[g.scale, 0.0, -g.crop_x], [0.0, g.scale, -g.crop_y], [0.0, 0.0, 1.0]],
        dtype=np.result_type(K.dtype, np.float64),
    )
    return S @ K


def _decode(
    path: Path,
    out: tuple[int, int],
    token: str,
    channel: str,
    expect: tuple[int, int] | None,
) -> tuple[np.ndarray, ImageGeometry]:
    """One image as (H, W, 3) uint8 at ``out`` = (W, H), and its geometry; the one per-image
    code path of `load_image` and `CameraLoader`."""
    where = f"sample {token} camera {channel}: image {path}"
    try:
        with Image.open(path) as im:
            size = im.size
            if expect is not None and size != expect:
                raise DatarootError(
                    f"{where} is {size[0]}x{size[1]} px, but the cache's camera records (whose "
                    f"intrinsics hold at that size) say {expect[0]}x{expect[1]}: the dataroot "
                    "is not the one the cache was built from"
                )
            g = fit_geometry(size, out)
            w1, h1 = g.resized
            # libjpeg decodes at 1/2, 1/4 or 1/8 scale where that is still >= (w1, h1); `draft`
            # returns the original image's extent in the decoded image's pixels (which libjpeg
            # rounds up), so the resize below still maps the original extent (None: no draft).
            drafted = im.draft("RGB", (w1, h1))
            full = drafted[1] if drafted is not None else (0, 0, *size)
            fx, fy = full[2] / size[0], full[3] / size[1]
            rgb = im if im.mode == "RGB" else im.convert("RGB")
            # Resize only the region that survives the crop: output pixel (x, y) samples the
            # original at ((x + crop_x + 0.5) / scale, ...), exactly u' = u * scale - crop, and
            # Pillow's filter reads pixels across the box's edges, as a resize then crop would.
            # The box is clamped to the image where h1 (or w1) rounded up past h0 * scale.
            x0, y0 = g.crop_x / g.scale, g.crop_y / g.scale
            x1 = min((g.crop_x + out[0]) / g.scale, size[0])
            y1 = min((g.crop_y + out[1]) / g.scale, size[1])
            box = (x0 * fx, y0 * fy, min(x1 * fx, full[2]), min(y1 * fy, full[3]))
            pixels = np.asarray(rgb.resize(out, Image.Resampling.BILINEAR, box=box))
    except DatarootError:
        raise
    except FileNotFoundError:
        raise DatarootError(f"{where} does not exist") from None
    except (OSError, SyntaxError, ValueError) as e:  # unreadable, not an image, truncated
        raise DatarootError(f"{where} cannot be decoded: {e}") from e
    return pixels, g


def load_image(
    path: Path,
    out: tuple[int, int],
    token: str,
    channel: str,
    *,
    expect: tuple[int, int] | None = None,
) -> tuple[np.ndarray, ImageGeometry]:
    """Decode one JPEG (or PNG) to RGB uint8 (3, H, W) at ``out`` = (W, H).

    The image is resized by `fit_geometry` of its original size and cropped; the geometry refers
    to the original size whatever reduced DCT scale libjpeg decoded at. Only the part that
    survives the crop is resampled (Pillow's ``box``), which gives a resize then crop's pixels
    with the mapping u' = u * scale - crop_x, v' = v * scale - crop_y exact on both axes. The one
    approximation: where h0 * scale is not an integer and h1 rounded it up (w1 likewise), the
    bottom rows would sample below the image; the source box stops at the image's edge there,
    which moves those rows by less than 0.5 px (never for 1600x900 or 800x450 at 704x256).

    Args:
        path: the image file.
        out: (W, H), the output size.
        token, channel: the sample token and camera channel, for the error messages.
        expect: (w0, h0) the file must have (the size its intrinsics hold at), or None.

    Returns:
        (3, H, W) uint8 contiguous, and the `ImageGeometry` that made it.

    Raises:
        DatarootError: the file is missing or unreadable, or its size is not ``expect``; the
            message names the sample token, the channel and the file.
    """
    out = _size(out, "output size")
    pixels, g = _decode(Path(path), out, token, channel, expect)
    return np.ascontiguousarray(pixels.transpose(2, 0, 1)), g


class CameraLoader:
    """Loads the camera images of cache rows from the nuScenes dataroot.

    Args:
        records: the cache's camera records (`riskprep.cameras.CameraRecords`).
        camera_root: the nuScenes dataroot the records' filenames are relative to.
        camera_size: (W, H), the size of every output image.

    The loader holds no open file and pickles to DataLoader workers. Images are decoded from the
    dataroot's files (JPEG bytes stored in the cache, ``records.stored``, are not read here).
    """

    def __init__(
        self,
        records: CameraRecords,
        camera_root: str | os.PathLike,
        camera_size: tuple[int, int],
    ) -> None:
        if records.filename.size == 0 or not records.present.any():
            raise CacheError(
                "this cache has no camera records: the dataroot it was built from has no camera "
                "sample_data (for example the real mini fixture of tests/data); build it from a "
                "dataroot with CAM_* images"
            )
        root = Path(camera_root)
        if not root.is_dir():
            raise InputError(f"camera_root {str(root)!r} is not a folder (the nuScenes dataroot)")
        self.records = records
        self.root = root
        self.size = _size(camera_size, "camera_size")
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
            for c, channel in enumerate(self.channels):
                expect = (int(r.width[row, c]), int(r.height[row, c]))
                pixels, g = _decode(
                    self.root / r.filename[row, c], self.size, token, channel, expect
                )
                images[b, c] = pixels.transpose(2, 0, 1)
                intrinsic[b, c] = adjust_intrinsic(r.intrinsic[row, c], g)
            cam_to_plan[b] = r.cam_to_plan[row]
