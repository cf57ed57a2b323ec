"""The synthetic town's six cameras, checked through nuscenes-devkit: the devkit finds every image
and its boxes, and its own projection (`view_points`) of the 3D boxes and of the lane dividers
falls on pixels of the right colour in the JPEGs the town wrote.

Geometry is the devkit's throughout (its `get_sample_data` box transforms, its intrinsics, its map
API); only the colours come from `riskprep.synthetic.cameras`.
"""

from __future__ import annotations

import hashlib

import numpy as np
import pytest
from matplotlib.path import Path as MplPath
from PIL import Image

from riskprep.cameras import CAMERAS
from riskprep.raster.camera import shaded_colours
from riskprep.synthetic import SynthConfig, write_dataroot
from riskprep.synthetic.cameras import (
    CATEGORY_COLOURS,
    FIRE_OFFSET_US,
    GROUND_CLASSES,
    GROUND_PALETTE,
    NATIVE_SIZE,
    RIG,
)

pytestmark = [pytest.mark.slow, pytest.mark.xdist_group("synth_cameras")]

SIZE = (400, 225)
PAINT = [GROUND_CLASSES.index(c) for c in ("crosswalk", "stop_line", "lane_divider")]


@pytest.fixture(scope="module")
def town(tmp_path_factory):
    from nuscenes.nuscenes import NuScenes

    root = tmp_path_factory.mktemp("camera_town")
    config = SynthConfig(scenes=2, density=0.6, cameras=True, camera_size=SIZE)
    summary = write_dataroot(root, config)
    return root, summary, NuScenes(version=config.version, dataroot=str(root), verbose=False)


def _palette() -> tuple[np.ndarray, np.ndarray]:
    """Every colour an image can hold except the sky, and the category of each (-1: ground)."""
    cats = sorted(CATEGORY_COLOURS)
    colours = [GROUND_PALETTE]
    owner = [np.full(len(GROUND_PALETTE), -1)]
    for i, c in enumerate(cats):
        shades = shaded_colours(np.array(CATEGORY_COLOURS[c], np.uint8))
        colours.append(shades)
        owner.append(np.full(len(shades), i))
    return np.concatenate(colours).astype(np.float64), np.concatenate(owner)


def _nearest(pixels: np.ndarray, palette: np.ndarray) -> np.ndarray:
    d = ((pixels[:, None, :].astype(np.float64) - palette[None]) ** 2).sum(-1)
    return np.argmin(d, axis=1)


def test_devkit_finds_every_camera_image_with_its_calibration(town):
    root, summary, nusc = town
    assert summary["cameras"]["images"] == 2 * 40 * 6
    assert summary["counts"]["sensor"] == 7
    for sample in nusc.sample[::9]:
        lidar = nusc.get("sample_data", sample["data"]["LIDAR_TOP"])
        for channel in CAMERAS:
            path, _, k = nusc.get_sample_data(sample["data"][channel])
            sd = nusc.get("sample_data", sample["data"][channel])
            with Image.open(path) as im:
                assert im.size == SIZE == (sd["width"], sd["height"])
            f, cx, cy = RIG[channel][2]
            sx = SIZE[0] / NATIVE_SIZE[0]
            assert np.allclose(k, [[f * sx, 0, cx * sx], [0, f * sx, cy * sx], [0, 0, 1]])
            # each camera fires at its own time, with its own ego pose
            assert sd["timestamp"] - lidar["timestamp"] == FIRE_OFFSET_US[channel]
            pose = nusc.get("ego_pose", sd["ego_pose_token"])
            assert pose["timestamp"] == sd["timestamp"]


def test_projected_boxes_fall_on_pixels_of_their_colour(town):
    """For every box fully in view, overlapping no other box in the image, big enough to judge
    on a JPEG and still at the camera's timestamp (moving less than 2 mm between the lidar and
    the camera: images show the world when the camera fires, annotations when the lidar does),
    >= 95 % of the pixels inside the devkit's projection of its corners have its colour."""
    from nuscenes.utils.geometry_utils import BoxVisibility, view_points

    _, _, nusc = town
    palette, owner = _palette()
    cats = sorted(CATEGORY_COLOURS)
    h, w = SIZE[1], SIZE[0]
    jj, ii = np.meshgrid(np.arange(w) + 0.5, np.arange(h) + 0.5)
    centres = np.stack([jj.ravel(), ii.ravel()], -1)
    fractions = []
    for sample in nusc.sample[::4]:
        for channel in CAMERAS:
            sd_token = sample["data"][channel]
            path, boxes, k = nusc.get_sample_data(sd_token, box_vis_level=BoxVisibility.NONE)
            dt = abs(FIRE_OFFSET_US[channel]) * 1e-6
            image = np.asarray(Image.open(path).convert("RGB")).reshape(-1, 3)
            hulls = []  # any box may hide another (one filling the view has no corner in it)
            for box in boxes:
                depth = box.corners()[2]
                if (depth <= 0.1).all():  # behind the camera
                    continue
                if (depth <= 0.1).any():  # partly behind the camera: it may hide anything
                    hulls.append((np.ones(len(centres), bool), box, False))
                    continue
                uv = view_points(box.corners(), k, normalize=True)[:2]
                whole = (uv >= 0).all() and (uv[0] < w).all() and (uv[1] < h).all()
                inside = _inside(uv.T, centres)
                hulls.append((inside, box, whole))
            for j, (inside, box, whole) in enumerate(hulls):
                if not whole:
                    continue
                speed = np.linalg.norm(nusc.box_velocity(box.token)[:2])
                others = [o for i, (o, _, _) in enumerate(hulls) if i != j]
                if (
                    inside.sum() < 150
                    or not np.isfinite(speed)
                    or speed * dt > 0.002
                    or any((o & inside).any() for o in others)
                ):
                    continue
                ann = nusc.get("sample_annotation", box.token)
                want = cats.index(ann["category_name"])
                got = owner[_nearest(image[inside], palette)]
                fractions.append(float(np.mean(got == want)))
    assert len(fractions) >= 15, len(fractions)
    assert min(fractions) >= 0.95, sorted(fractions)[:5]


def _inside(corners: np.ndarray, centres: np.ndarray, radius: float = 0.0) -> np.ndarray:
    """Which pixel centres lie inside the convex hull of projected corners (tested only within
    their bounding rectangle, for speed)."""
    lo, hi = corners.min(axis=0) - radius - 1, corners.max(axis=0) + radius + 1
    near = np.flatnonzero(((centres >= lo) & (centres <= hi)).all(axis=1))
    out = np.zeros(len(centres), bool)
    out[near] = MplPath(_hull(corners)).contains_points(centres[near], radius=radius)
    return out


def _hull(points: np.ndarray) -> np.ndarray:
    """Convex hull (counter-clockwise) of 2D points, monotone chain."""
    pts = sorted(map(tuple, points))

    def half(seq):
        out = []
        for p in seq:
            while (
                len(out) >= 2
                and np.cross(np.subtract(out[-1], out[-2]), np.subtract(p, out[-2])) <= 0
            ):
                out.pop()
            out.append(p)
        return out

    lower, upper = half(pts), half(reversed(pts))
    return np.array(lower[:-1] + upper[:-1])


def test_projected_lane_dividers_fall_on_painted_pixels(town):
    """Points every 0.25 m along every lane divider of the devkit's map, projected with the
    camera's calibration and ego pose, within 3-12 m of the camera and not behind a box, land on
    painted-line pixels (>= 95 %)."""
    from nuscenes.map_expansion.map_api import NuScenesMap
    from nuscenes.utils.geometry_utils import view_points
    from pyquaternion import Quaternion

    root, _, nusc = town
    nmap = NuScenesMap(dataroot=str(root), map_name="boston-seaport")
    points = []
    for record in nmap.lane_divider:
        line = nmap.extract_line(record["line_token"])
        for s in np.arange(0.0, line.length, 0.25):
            p = line.interpolate(s)
            points.append((p.x, p.y, 0.0))
    points = np.array(points).T
    palette = GROUND_PALETTE.astype(np.float64)
    hits = []
    for sample in nusc.sample[::4]:
        for channel in CAMERAS:
            sd = nusc.get("sample_data", sample["data"][channel])
            cal = nusc.get("calibrated_sensor", sd["calibrated_sensor_token"])
            pose = nusc.get("ego_pose", sd["ego_pose_token"])
            p = points - np.array(pose["translation"])[:, None]
            p = Quaternion(pose["rotation"]).rotation_matrix.T @ p
            p = Quaternion(cal["rotation"]).rotation_matrix.T @ (
                p - np.array(cal["translation"])[:, None]
            )
            near = (p[2] > 3.0) & (np.linalg.norm(p, axis=0) < 12.0)
            if not near.any():
                continue
            uv = view_points(p[:, near], np.array(cal["camera_intrinsic"]), normalize=True)[:2]
            col, row = np.floor(uv).astype(int)
            ok = (col >= 0) & (col < SIZE[0]) & (row >= 0) & (row < SIZE[1])
            path, boxes, k = nusc.get_sample_data(sd["token"])
            image = np.asarray(Image.open(path).convert("RGB"))
            covered = np.zeros(SIZE[::-1], bool)
            jj, ii = np.meshgrid(np.arange(SIZE[0]) + 0.5, np.arange(SIZE[1]) + 0.5)
            centres = np.stack([jj.ravel(), ii.ravel()], -1)
            for box in boxes:
                corners = view_points(box.corners(), k, normalize=True)[:2].T
                if (box.corners()[2] > 0.1).all():
                    covered |= _inside(corners, centres, radius=4.0).reshape(covered.shape)
            col, row = col[ok], row[ok]
            free = ~covered[row, col]
            cls = _nearest(image[row[free], col[free]], palette)
            hits.append(np.isin(cls, PAINT))
    hits = np.concatenate(hits)
    assert len(hits) >= 500, len(hits)
    assert hits.mean() >= 0.95, hits.mean()


def test_a_rerun_writes_byte_identical_images(tmp_path):
    config = SynthConfig(scenes=1, density=0.3, cameras=True, camera_size=(160, 90))

    def digests(root):
        write_dataroot(root, config)
        files = sorted(root.glob("samples/CAM_*/*.jpg"))
        return {f.name: hashlib.sha256(f.read_bytes()).hexdigest() for f in files}

    first, second = digests(tmp_path / "a"), digests(tmp_path / "b")
    assert len(first) == 40 * 6
    assert first == second
