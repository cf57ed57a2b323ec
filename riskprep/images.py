"""Camera image geometry and decoding (numpy and Pillow only): the BEVDet resize and crop, the
intrinsics that follow it, and one decode path for image files and for JPEG bytes stored in a
cache.

Each image becomes a target (W, H) the BEVDet way (`fit_geometry`): scaled so that its width
fits, then cropped from the top (the sky goes, the road stays); an image too wide for that is
scaled to fit the height and cropped evenly left and right. The intrinsics follow the image
(`adjust_intrinsic`); camera-to-planning-frame transforms do not change.

Pixel convention: continuous image coordinates, image point (u, v) lies in pixel
(floor(u), floor(v)) and pixel centres are at +0.5. In that convention Pillow's resampling maps
u' = u * scale exactly, so ``K' = S @ K`` with
``S = [[scale, 0, -crop_x], [0, scale, -crop_y], [0, 0, 1]]``.

JPEGs are decoded by libjpeg at a reduced DCT scale (1/2, 1/4 or 1/8) when that still leaves at
least the resized size (`Image.draft`), which is what makes 1600x900 nuScenes images fast to load
at 704x256.
"""

from __future__ import annotations

import io
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from PIL import Image

from riskprep.errors import DatarootError, InputError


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


def pixel_size(value: object, what: str) -> tuple[int, int]:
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
    w0, h0 = pixel_size(size, "image size")
    width, height = pixel_size(out, "output size")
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


def decode_image(
    source: Path | bytes,
    out: tuple[int, int],
    token: str,
    channel: str,
    expect: tuple[int, int] | None,
    where: str | None = None,
) -> tuple[np.ndarray, ImageGeometry]:
    """One image (a file, or JPEG bytes) as (H, W, 3) uint8 at ``out`` = (W, H), and its
    geometry; the one per-image code path of `load_image`, `riskworld_model.cameras.CameraLoader`
    and the build's stored images. ``where`` names bytes in error messages (default: the path)."""
    where = f"sample {token} camera {channel}: image {where or source}"
    try:
        with Image.open(io.BytesIO(source) if isinstance(source, bytes) else source) as im:
            size = im.size
            if expect is not None and size != expect:
                raise DatarootError(
                    f"{where} is {size[0]}x{size[1]} px, but the cache's camera records (whose "
                    f"intrinsics hold at that size) say {expect[0]}x{expect[1]}: not the image "
                    "the cache was built from"
                )
            g = fit_geometry(size, out)
            w1, h1 = g.resized
            if size == out:  # already the target size (an image stored in a cache): no resampling
                return np.asarray(im if im.mode == "RGB" else im.convert("RGB")), g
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
    out = pixel_size(out, "output size")
    pixels, g = decode_image(Path(path), out, token, channel, expect)
    return np.ascontiguousarray(pixels.transpose(2, 0, 1)), g


def encode_jpeg(pixels: np.ndarray, quality: int) -> bytes:
    """JPEG bytes of an (H, W, 3) uint8 image: Pillow at ``quality``, no chroma subsampling
    (4:4:4); the same pixels give the same bytes."""
    buf = io.BytesIO()
    Image.fromarray(pixels).save(buf, format="JPEG", quality=quality, subsampling=0)
    return buf.getvalue()
