"""riskprep.images and riskworld_model.cameras: the resize/crop geometry, the intrinsics that
follow it, image decoding and CameraLoader, against hand-computed values and images written
here."""

from __future__ import annotations

import os
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from riskprep.cameras import CAMERAS, CameraRecords
from riskprep.errors import CacheError, DatarootError, InputError
from riskprep.images import ImageGeometry, adjust_intrinsic, fit_geometry, load_image
from riskworld_model.cameras import CameraLoader

ROOT = Path(__file__).resolve().parents[1]
OUT = (704, 256)
# CAM_FRONT of a real nuScenes sample (calibrated_sensor of scene-0061), 1600x900
K_FRONT = np.array(
    [
        [1266.417203046554, 0.0, 816.2670197447984],
        [0.0, 1266.417203046554, 491.50706579294757],
        [0.0, 0.0, 1.0],
    ]
)


def _save(path: Path, pixels: np.ndarray) -> Path:
    """Write (h, w, 3) uint8 ``pixels``: JPEG at quality 95 or PNG, by the suffix."""
    im = Image.fromarray(pixels)
    if path.suffix == ".jpg":
        im.save(path, quality=95)
    else:
        im.save(path)
    return path


def _smooth(size: tuple[int, int], seed: int) -> np.ndarray:
    """(h, w, 3) uint8: a smooth random colour field (bilinear upsampling of 9x16 noise)."""
    w, h = size
    coarse = np.random.default_rng(seed).integers(0, 256, (9, 16, 3), dtype=np.uint8)
    return np.asarray(Image.fromarray(coarse).resize((w, h), Image.Resampling.BILINEAR))


# --- fit_geometry ---------------------------------------------------------------------------


@pytest.mark.parametrize(
    "size, out, want",
    [
        # width fits: 704 / 1600 = 0.44, 900 * 0.44 = 396 rows, the top 396 - 256 = 140 go
        ((1600, 900), (704, 256), ImageGeometry(0.44, 0, 140, (704, 396))),
        # 704 / 800 = 0.88, 450 * 0.88 = 396
        ((800, 450), (704, 256), ImageGeometry(0.88, 0, 140, (704, 396))),
        # no crop: 1600x900 -> 800x450 exactly
        ((1600, 900), (800, 450), ImageGeometry(0.5, 0, 0, (800, 450))),
        # height binds: 704 / 1600 * 300 = 132 < 256, so scale = 256 / 300; width
        # round(1600 * 256 / 300) = round(1365.33) = 1365, crop (1365 - 704) // 2 = 330 each side
        ((1600, 300), (704, 256), ImageGeometry(256 / 300, 330, 0, (1365, 256))),
        # height binds, rounding: 100 / 300 * 50 = 16.67 -> 17 < 20; scale 20 / 50 = 0.4,
        # width 300 * 0.4 = 120, crop (120 - 100) // 2 = 10
        ((300, 50), (100, 20), ImageGeometry(0.4, 10, 0, (120, 20))),
    ],
)
def test_fit_geometry(size, out, want):
    g = fit_geometry(size, out)
    assert g.scale == pytest.approx(want.scale, rel=1e-12)
    assert (g.crop_x, g.crop_y, g.resized) == (want.crop_x, want.crop_y, want.resized)
    # the crop lies inside the resized image and leaves exactly `out`
    assert g.resized[0] - g.crop_x >= out[0] and g.resized[1] - g.crop_y >= out[1]


@pytest.mark.parametrize("bad", [(704,), (0, 256), (704, -1), (704.0, 256), (True, 256), None])
def test_fit_geometry_rejects_bad_sizes(bad):
    with pytest.raises(InputError):
        fit_geometry((1600, 900), bad)
    with pytest.raises(InputError):
        fit_geometry(bad, (704, 256))


def test_adjust_intrinsic_by_hand():
    g = fit_geometry((1600, 900), OUT)
    want = np.array(
        [
            [1266.417203046554 * 0.44, 0.0, 816.2670197447984 * 0.44],
            [0.0, 1266.417203046554 * 0.44, 491.50706579294757 * 0.44 - 140],
            [0.0, 0.0, 1.0],
        ]
    )
    np.testing.assert_allclose(adjust_intrinsic(K_FRONT, g), want, rtol=1e-12)
    # batched (..., 3, 3), and a width crop
    g = ImageGeometry(scale=0.5, crop_x=10, crop_y=3, resized=(800, 450))
    Ks = np.stack([K_FRONT, 2 * K_FRONT])[None]  # (1, 2, 3, 3); 2K: a homogeneous row of 2
    got = adjust_intrinsic(Ks, g)
    assert got.shape == (1, 2, 3, 3)
    for k, K in enumerate((K_FRONT, 2 * K_FRONT)):
        fx, cx, cy, w = K[0, 0], K[0, 2], K[1, 2], K[2, 2]
        want = [[fx * 0.5, 0, cx * 0.5 - 10 * w], [0, fx * 0.5, cy * 0.5 - 3 * w], [0, 0, w]]
        np.testing.assert_allclose(got[0, k], want, rtol=1e-12)
    with pytest.raises(InputError):
        adjust_intrinsic(np.eye(4), g)


# --- load_image: geometry of a projected point --------------------------------------------------


def _project(K: np.ndarray, point: np.ndarray) -> np.ndarray:
    uvw = K @ point
    return uvw[:2] / uvw[2]


def _blob_centroid(image: np.ndarray) -> np.ndarray:
    """(x, y) centroid, in continuous pixel coordinates (centres at +0.5), of the brightest blob of
    a (3, H, W) image on black: brightness above a floor, in a window around the maximum."""
    grey = image.astype(np.float64).mean(axis=0)
    y, x = np.unravel_index(np.argmax(grey), grey.shape)
    y0, x0 = max(y - 10, 0), max(x - 10, 0)
    win = np.clip(grey[y0 : y + 11, x0 : x + 11] - 16.0, 0.0, None)
    ys, xs = np.mgrid[y0 : y0 + win.shape[0], x0 : x0 + win.shape[1]]
    return np.array([(win * (xs + 0.5)).sum(), (win * (ys + 0.5)).sum()]) / win.sum()


@pytest.mark.parametrize("suffix", [".jpg", ".png"])
@pytest.mark.parametrize(
    "point",
    [
        (2.9, 1.7, 20.0),  # right of centre, below the horizon: (1000.0, 599.1) px
        (6.1, 3.1, 10.0),  # near the bottom-right corner: (1588.8, 884.1) px
        (-6.288, -1.275, 10.0),  # near the top-left corner of the crop: (20.0, 330.0) px
    ],
)
def test_projection_survives_resize_and_crop(tmp_path, suffix, point):
    point = np.array(point)
    u, v = _project(K_FRONT, point)
    # a white 12x12 px square around the projection (pixels round(u) - 6 .. round(u) + 5, whose
    # continuous centre round(u) is within 0.5 px of u, 0.22 px after the 0.44 resize)
    pixels = np.zeros((900, 1600, 3), np.uint8)
    cu, cv = round(u), round(v)
    pixels[cv - 6 : cv + 6, cu - 6 : cu + 6] = 255
    path = _save(tmp_path / f"cam{suffix}", pixels)

    image, g = load_image(path, OUT, "tok", "CAM_FRONT")
    assert image.shape == (3, 256, 704) and image.dtype == np.uint8
    assert g == fit_geometry((1600, 900), OUT)
    want = _project(adjust_intrinsic(K_FRONT, g), point)
    got = _blob_centroid(image)
    assert np.abs(got - want).max() < 1.0, (got, want)
    # and the square's own centre, mapped by hand, to a tighter tolerance
    # (0.1 px: a half-pixel slip of the convention, cx' = (cx + 0.5) * s - 0.5, is 0.28 px)
    np.testing.assert_allclose(got, [cu * 0.44, cv * 0.44 - 140], atol=0.1)


def test_projection_at_an_eighth_dct_scale_of_an_odd_size(tmp_path):
    """1605x899 -> (200, 100): libjpeg decodes at 1/8 into 201x113 px that hold the original's
    200.6x112.4 px; resizing those whole 201x113 px (instead of the original's extent) would
    shift the bottom-right by 0.6 px."""
    g = fit_geometry((1605, 899), (200, 100))
    assert (g.resized, g.crop_y) == ((200, 112), 12)
    pixels = np.zeros((899, 1605, 3), np.uint8)
    pixels[796:844, 1476:1524] = 255  # 48x48 px centred on (1500, 820)
    image, got_g = load_image(_save(tmp_path / "odd.jpg", pixels), (200, 100), "tok", "CAM")
    assert got_g == g
    want = [1500 * g.scale, 820 * g.scale - 12]
    np.testing.assert_allclose(_blob_centroid(image), want, atol=0.1)


def test_point_outside_the_crop_is_gone(tmp_path):
    # v = 200 px < 140 / 0.44 = 318 px: that row is cropped off with the sky
    pixels = np.zeros((900, 1600, 3), np.uint8)
    pixels[194:206, 794:806] = 255
    image, _ = load_image(_save(tmp_path / "sky.jpg", pixels), OUT, "tok", "CAM_FRONT")
    assert image.max() <= 16


@pytest.mark.parametrize(
    "size, suffix, tol",
    [
        ((1600, 900), ".png", 1),  # no draft: the same filter as resize-then-crop, +-1 rounding
        ((1600, 900), ".jpg", 3),  # libjpeg decodes at 1/2 DCT scale, a slightly other filter
        ((1601, 901), ".jpg", 3),  # 1/2 scale of an odd size: 801x451 px hold 800.5x450.5
        ((1003, 517), ".png", 1),  # h0 * scale = 362.9 -> 363 rounds up: the box is clamped
    ],
)
def test_load_image_matches_resize_then_crop(tmp_path, size, suffix, tol):
    """Against the literal reference: the full-resolution decode resized to `resized` by PIL,
    then cropped (which maps the original extent exactly where h0 * scale is an integer, and
    within 0.12 px in the rounding case)."""
    path = _save(tmp_path / f"im{suffix}", _smooth(size, seed=1))
    image, g = load_image(path, OUT, "tok", "CAM_FRONT")
    with Image.open(path) as im:
        full = im.convert("RGB").resize(g.resized, Image.Resampling.BILINEAR)
    ref = np.asarray(full)[g.crop_y : g.crop_y + OUT[1], g.crop_x : g.crop_x + OUT[0]]
    diff = np.abs(image.transpose(1, 2, 0).astype(int) - ref.astype(int))
    assert diff.mean() < tol / 2 and np.percentile(diff, 99.9) <= tol, (diff.mean(), diff.max())


def test_load_image_modes(tmp_path):
    """Greyscale and RGBA files come out RGB (the alpha dropped)."""
    grey = np.full((90, 160), 77, np.uint8)
    Image.fromarray(grey).save(tmp_path / "grey.jpg", quality=95)
    rgba = np.zeros((90, 160, 4), np.uint8)
    rgba[..., :3], rgba[..., 3] = (10, 200, 30), 128
    Image.fromarray(rgba).save(tmp_path / "rgba.png")
    image, _ = load_image(tmp_path / "grey.jpg", (64, 32), "tok", "CAM_FRONT")
    assert np.abs(image.astype(int) - 77).max() <= 2
    image, _ = load_image(tmp_path / "rgba.png", (64, 32), "tok", "CAM_FRONT")
    assert (image.reshape(3, -1).T == (10, 200, 30)).all()


def test_load_image_errors(tmp_path):
    with pytest.raises(DatarootError, match=r"sample tok7 camera CAM_BACK.*nope\.jpg.*not exist"):
        load_image(tmp_path / "nope.jpg", OUT, "tok7", "CAM_BACK")
    (tmp_path / "junk.jpg").write_bytes(b"not a jpeg at all")
    with pytest.raises(DatarootError, match=r"sample tok7 camera CAM_BACK.*junk\.jpg"):
        load_image(tmp_path / "junk.jpg", OUT, "tok7", "CAM_BACK")
    # a truncated JPEG is an error, not a partly grey image
    path = _save(tmp_path / "whole.jpg", _smooth((1600, 900), seed=2))
    (tmp_path / "cut.jpg").write_bytes(path.read_bytes()[:5000])
    with pytest.raises(DatarootError, match=r"cut\.jpg"):
        load_image(tmp_path / "cut.jpg", OUT, "tok7", "CAM_BACK")
    with pytest.raises(DatarootError, match=r"1600x900 px.*say 800x450"):
        load_image(path, OUT, "tok7", "CAM_BACK", expect=(800, 450))


# --- CameraLoader -----------------------------------------------------------------------------


def _records(root: Path) -> tuple[CameraRecords, np.ndarray]:
    """Two rows of the six channels, each image a solid colour (returned, (2, 6, 3)) written
    under ``root``; CAM_BACK is 800x450, the others 320x180 (K scaled to each size)."""
    rng = np.random.default_rng(3)
    N, C = 2, len(CAMERAS)
    colours = rng.integers(20, 236, (N, C, 3))
    filename = np.empty((N, C), object)
    width = np.zeros((N, C), np.int32)
    height = np.zeros((N, C), np.int32)
    intrinsic = np.zeros((N, C, 3, 3))
    for n in range(N):
        for c, channel in enumerate(CAMERAS):
            w, h = (800, 450) if channel == "CAM_BACK" else (320, 180)
            rel = f"samples/{channel}/n{n}_{channel}.jpg"
            (root / "samples" / channel).mkdir(parents=True, exist_ok=True)
            _save(root / rel, np.broadcast_to(colours[n, c].astype(np.uint8), (h, w, 3)).copy())
            filename[n, c], width[n, c], height[n, c] = rel, w, h
            K = K_FRONT * (w / 1600)
            K[2, 2] = 1.0
            K[0, 2] += c  # distinct per camera
            intrinsic[n, c] = K
    cam_to_plan = np.tile(np.eye(4), (N, C, 1, 1))
    cam_to_plan[..., :3, :] = rng.normal(size=(N, C, 3, 4))
    records = CameraRecords(
        channels=CAMERAS,
        tokens=np.array(["tok_a", "tok_b"], object),
        filename=filename,
        width=width,
        height=height,
        intrinsic=intrinsic,
        cam_to_plan=cam_to_plan,
    )
    return records, colours


def _with(records: CameraRecords, **changes) -> CameraRecords:
    from dataclasses import replace

    return replace(records, **changes)


def test_camera_loader_values(tmp_path):
    records, colours = _records(tmp_path)
    loader = CameraLoader(records, tmp_path, (64, 32))
    for row in (0, 1):
        got = loader.load(row)
        assert got["images"].shape == (6, 3, 32, 64) and got["images"].dtype == np.uint8
        np.testing.assert_allclose(got["images"].mean(axis=(2, 3)), colours[row], atol=3)
        assert got["cam_intrinsic"].dtype == np.float32 and got["cam_to_plan"].dtype == np.float32
        for c in range(6):
            g = fit_geometry((int(records.width[row, c]), int(records.height[row, c])), (64, 32))
            want = adjust_intrinsic(records.intrinsic[row, c], g)
            np.testing.assert_allclose(got["cam_intrinsic"][c], want, rtol=1e-6)
        np.testing.assert_allclose(got["cam_to_plan"], records.cam_to_plan[row], rtol=1e-6)
    # CAM_BACK (800x450 -> 64x32): scale 0.08, 36 rows, 4 cropped; the others 0.2, 36 rows
    assert got["cam_intrinsic"][3, 0, 0] == pytest.approx(1266.417203046554 * 0.5 * 0.08)
    assert got["cam_intrinsic"][3, 1, 2] == pytest.approx(491.50706579294757 * 0.5 * 0.08 - 4)

    # the batch form writes the same into preallocated arrays
    images = np.zeros((3, 6, 3, 32, 64), np.uint8)
    intrinsic = np.zeros((3, 6, 3, 3), np.float32)
    cam_to_plan = np.zeros((3, 6, 4, 4), np.float32)
    loader.load_into([1, 0, 1], images, intrinsic, cam_to_plan)
    for b, row in enumerate((1, 0, 1)):
        want = loader.load(row)
        np.testing.assert_array_equal(images[b], want["images"])
        np.testing.assert_array_equal(intrinsic[b], want["cam_intrinsic"])
        np.testing.assert_array_equal(cam_to_plan[b], want["cam_to_plan"])
    with pytest.raises(InputError, match="images must be uint8 of shape"):
        loader.load_into([0, 1], images, intrinsic, cam_to_plan)
    with pytest.raises(InputError, match="out of range"):
        loader.load(2)


def test_camera_loader_errors(tmp_path):
    records, _ = _records(tmp_path)
    # a file deleted from the dataroot
    gone = records.filename[1, 4]
    (tmp_path / gone).unlink()
    loader = CameraLoader(records, tmp_path, (64, 32))
    loader.load(0)
    with pytest.raises(DatarootError) as err:
        loader.load(1)
    assert "tok_b" in str(err.value) and "CAM_BACK_LEFT" in str(err.value)
    assert Path(gone).name in str(err.value)

    # a sample without one channel: require() names the token and the channel
    filename = records.filename.copy()
    filename[1, 2] = ""
    loader = CameraLoader(_with(records, filename=filename), tmp_path, (64, 32))
    with pytest.raises(CacheError, match=r"sample tok_b: no camera image for CAM_FRONT_LEFT"):
        loader.load(1)

    # a file of another size than the records say
    width = records.width.copy()
    width[0, 0] = 1600
    with pytest.raises(DatarootError, match=r"tok_a camera CAM_FRONT.*320x180 px.*say 1600x180"):
        CameraLoader(_with(records, width=width), tmp_path, (64, 32)).load(0)

    # a cache without any camera image
    empty = _with(records, filename=np.full(records.filename.shape, "", object))
    with pytest.raises(CacheError, match="this cache has no camera records"):
        CameraLoader(empty, tmp_path, (64, 32))

    with pytest.raises(InputError, match="not a folder"):
        CameraLoader(records, tmp_path / "missing", (64, 32))
    with pytest.raises(InputError, match="not a folder"):
        CameraLoader(records, tmp_path / records.filename[0, 0], (64, 32))
    for bad in [(64,), (64, 0), (64.0, 32), "64x32"]:
        with pytest.raises(InputError, match="camera_size"):
            CameraLoader(records, tmp_path, bad)


# --- decode rate ----------------------------------------------------------------------------


def _photo_like(size: tuple[int, int], seed: int) -> np.ndarray:
    """(h, w, 3) uint8 with a photo's mix of smooth regions, edges and sensor noise, so that the
    JPEG has a realistic number of coefficients (about 300 kB for 1600x900 at quality 95)."""
    w, h = size
    rng = np.random.default_rng(seed)
    base = _smooth(size, seed).astype(np.float64)
    ys, xs = np.mgrid[0:h, 0:w]
    for _ in range(40):  # rectangles: edges
        x0, y0 = rng.integers(0, w), rng.integers(0, h)
        sel = (xs >= x0) & (xs < x0 + rng.integers(10, w // 4)) & (ys >= y0)
        sel &= ys < y0 + rng.integers(10, h // 4)
        base[sel] = rng.integers(0, 256, 3)
    base += rng.normal(0, 2, base.shape)
    return np.clip(base, 0, 255).astype(np.uint8)


@pytest.mark.slow
@pytest.mark.parametrize("size", [(1600, 900), (800, 450)])
def test_decode_rate(tmp_path, size):
    """Print images/s of load_image (one thread) for a JPEG of ``size`` -> (704, 256)."""
    path = _save(tmp_path / "photo.jpg", _photo_like(size, seed=4))
    load_image(path, OUT, "tok", "CAM_FRONT")  # warm the file cache
    rates = []
    for _ in range(4):  # the best of 4 rounds of 0.25 s: the least disturbed by other work
        n, t0 = 0, time.perf_counter()
        while (elapsed := time.perf_counter() - t0) < 0.25:
            load_image(path, OUT, "tok", "CAM_FRONT")
            n += 1
        rates.append(n / elapsed)
    kb = path.stat().st_size / 1000
    print(
        f"\nload_image {size[0]}x{size[1]} JPEG ({kb:.0f} kB) -> 704x256, one thread: "
        f"{max(rates):.0f} images/s (median {np.median(rates):.0f})"
    )


def test_torch_free():
    """The loader runs in processes without torch (data workers, preprocessing)."""
    code = (
        "import sys, riskprep.images, riskworld_model.cameras; "
        "assert 'torch' not in sys.modules, 'torch'"
    )
    subprocess.run(
        [sys.executable, "-c", code], check=True, env=os.environ | {"PYTHONPATH": str(ROOT)}
    )
