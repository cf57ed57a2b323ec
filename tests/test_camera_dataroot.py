"""The camera path on a hand-made nuScenes dataroot with real-size images and real calibrations:
dataroot -> canonical logs -> cache camera records -> `RiskCacheDataset(camera_root=...)`.

The dataroot has one scene of two keyframes and the six cameras at 1600 x 900 with the real
nuScenes v1.0-mini rig (translations, rotations and intrinsics of log
n015-2018-07-24-11-22-45+0800, as the devkit tutorial prints them). Each camera fires 10-43 ms
before LIDAR_TOP with an ego pose of its own (the car moves 0.35 m and turns 1 degree in between).
Each image is black but for a white square drawn where a landmark projects; the test computes the
landmark's planning-frame position by hand (pyquaternion) and checks that the loaded 704 x 256
image, its adjusted intrinsics and its camera-to-planning transform put the landmark on the
square. Using the lidar's ego pose instead of the camera's would miss it by 3 to 25 pixels.
"""

from __future__ import annotations

import json
import math
import sys
from pathlib import Path

import numpy as np
import pytest
from PIL import Image
from pyquaternion import Quaternion

from riskprep.build import BuildRequest, build_cache
from riskprep.cameras import CAMERAS
from riskprep.errors import CacheError, DatarootError
from riskprep.sources import open_logs
from riskprep.synthetic.cameras import FIRE_OFFSET_US, RIG
from riskprep.synthetic.config import LOCATIONS
from riskprep.synthetic.mapexp import stub_map
from riskprep.synthetic.standard import (
    CATEGORY_TOKEN,
    attribute_records,
    category_records,
    visibility_records,
)
from riskworld_model.data import RiskCacheDataset

sys.path.insert(0, str(Path(__file__).resolve().parent))
from conftest import SPECS  # noqa: E402

pytestmark = [pytest.mark.slow, pytest.mark.xdist_group("camera_dataroot")]

LIDAR = (
    (0.943713, 0.0, 1.84023),
    tuple(Quaternion(0.7077955, -0.0064922, 0.0106462, -0.7063073).normalised.elements),
)
"""LIDAR_TOP calibration of that log (rotation rounded to 7 digits, then normalized)."""
LANDMARK = np.array([0.8, 0.3, 8.0])
"""Where each camera's landmark is, in that camera's frame, m."""
LOG = "n008-2018-08-28-16-43-51-0400"
SPEED, YAW_RATE = 10.0, math.radians(25.0)
"""Ego motion: m/s along its heading, rad/s."""


def _pose(t_us: int) -> tuple[list[float], list[float]]:
    """Ego pose (translation, rotation) at time ``t_us`` (from 0): a constant-rate turn."""
    t = t_us * 1e-6
    yaw = 0.3 + YAW_RATE * t
    x, y = 600.0 + SPEED * t * math.cos(0.3), 1600.0 + SPEED * t * math.sin(0.3)
    return [x, y, 0.0], list(Quaternion(axis=[0, 0, 1], angle=yaw).elements)


def _matrix(translation, rotation) -> np.ndarray:
    m = np.eye(4)
    m[:3, :3] = Quaternion(rotation).rotation_matrix
    m[:3, 3] = translation
    return m


def _intrinsic(channel: str) -> np.ndarray:
    f, cx, cy = RIG[channel][2]
    return np.array([[f, 0.0, cx], [0.0, f, cy], [0.0, 0.0, 1.0]])


def write_dataroot(root: Path) -> dict[str, np.ndarray]:
    """Write the dataroot; returns the global position of each (sample index, channel) landmark."""
    version = root / "v1.0-mini"
    version.mkdir(parents=True)
    (root / "maps" / "expansion").mkdir(parents=True)
    for loc in LOCATIONS:
        (root / "maps" / "expansion" / f"{loc}.json").write_text(json.dumps(stub_map(loc)))
    Image.new("L", (1, 1)).save(root / "maps" / "map.png")  # the devkit opens the map mask
    sensors = [{"token": "s-lidar", "channel": "LIDAR_TOP", "modality": "lidar"}] + [
        {"token": f"s-{c}", "channel": c, "modality": "camera"} for c in CAMERAS
    ]
    calib = [
        {
            "token": "c-lidar",
            "sensor_token": "s-lidar",
            "translation": list(LIDAR[0]),
            "rotation": list(LIDAR[1]),
            "camera_intrinsic": [],
        }
    ] + [
        {
            "token": f"c-{c}",
            "sensor_token": f"s-{c}",
            "translation": list(RIG[c][0]),
            "rotation": list(RIG[c][1]),
            "camera_intrinsic": _intrinsic(c).tolist(),
        }
        for c in CAMERAS
    ]
    t0 = 1535489296047917
    samples, sample_data, ego_poses, landmarks = [], [], [], {}
    for k in range(2):
        ts = t0 + k * 500_000
        samples.append(
            {
                "token": f"sample-{k}",
                "timestamp": ts,
                "scene_token": "scene",
                "prev": f"sample-{k - 1}" if k else "",
                "next": "sample-1" if k == 0 else "",
            }
        )
        for channel in ("LIDAR_TOP", *CAMERAS):
            t = ts + (FIRE_OFFSET_US[channel] if channel != "LIDAR_TOP" else 0)
            translation, rotation = _pose(t - t0)
            ego_poses.append(
                {
                    "token": f"pose-{k}-{channel}",
                    "timestamp": t,
                    "translation": translation,
                    "rotation": rotation,
                }
            )
            camera = channel != "LIDAR_TOP"
            name = (
                f"samples/{channel}/{LOG}__{channel}__{t}.jpg"
                if camera
                else f"samples/LIDAR_TOP/{LOG}__LIDAR_TOP__{t}.pcd.bin"
            )
            sample_data.append(
                {
                    "token": f"sd-{k}-{channel}",
                    "sample_token": f"sample-{k}",
                    "ego_pose_token": f"pose-{k}-{channel}",
                    "calibrated_sensor_token": "c-lidar" if not camera else f"c-{channel}",
                    "timestamp": t,
                    "fileformat": "jpg" if camera else "pcd",
                    "is_key_frame": True,
                    "height": 900 if camera else 0,
                    "width": 1600 if camera else 0,
                    "filename": name,
                    "prev": f"sd-{k - 1}-{channel}" if k else "",
                    "next": f"sd-1-{channel}" if k == 0 else "",
                }
            )
            if not camera:
                continue
            cam_to_global = _matrix(translation, rotation) @ _matrix(
                RIG[channel][0], RIG[channel][1]
            )
            landmarks[k, channel] = (cam_to_global @ np.r_[LANDMARK, 1.0])[:3]
            uv = _intrinsic(channel) @ LANDMARK
            u, v = uv[:2] / uv[2]
            image = np.zeros((900, 1600, 3), np.uint8)
            image[int(v) - 7 : int(v) + 7, int(u) - 7 : int(u) + 7] = 255
            (root / name).parent.mkdir(parents=True, exist_ok=True)
            Image.fromarray(image).save(root / name, quality=92)
    car = _pose(250_000)[0]
    tables = {
        "attribute": attribute_records(),
        "category": category_records(),
        "visibility": visibility_records(),
        "sensor": sensors,
        "calibrated_sensor": calib,
        "log": [
            {
                "token": "log",
                "logfile": LOG,
                "vehicle": "n008",
                "date_captured": "2018-08-28",
                "location": "boston-seaport",
            }
        ],
        "map": [
            {
                "token": "map",
                "log_tokens": ["log"],
                "category": "semantic_prior",
                "filename": "maps/map.png",
            }
        ],
        "scene": [
            {
                "token": "scene",
                "log_token": "log",
                "nbr_samples": 2,
                "first_sample_token": "sample-0",
                "last_sample_token": "sample-1",
                "name": "scene-0553",
                "description": "hand-made camera scene",
            }
        ],
        "sample": samples,
        "sample_data": sample_data,
        "ego_pose": ego_poses,
        "instance": [
            {
                "token": "car",
                "category_token": CATEGORY_TOKEN["vehicle.car"],
                "nbr_annotations": 2,
                "first_annotation_token": "ann-0",
                "last_annotation_token": "ann-1",
            }
        ],
        "sample_annotation": [
            {
                "token": f"ann-{k}",
                "sample_token": f"sample-{k}",
                "instance_token": "car",
                "visibility_token": "4",
                "attribute_tokens": [],
                "translation": [car[0] + 12.0, car[1] + 4.0, 0.8],
                "size": [1.9, 4.6, 1.6],
                "rotation": _pose(0)[1],
                "prev": "ann-0" if k else "",
                "next": "ann-1" if k == 0 else "",
                "num_lidar_pts": 50,
                "num_radar_pts": 2,
            }
            for k in range(2)
        ],
    }
    for name, records in tables.items():
        (version / f"{name}.json").write_text(json.dumps(records))
    return landmarks


def _build(root: Path, spec: Path, codebook: Path, out: str):
    return build_cache(
        BuildRequest(
            spec_path=spec,
            dataroot=root / "data",
            version="v1.0-mini",
            out=str(root / out),
            logs=root / "logs",
            codebook=codebook,  # two samples fit no codebook
            progress=False,
        )
    ).cache


@pytest.fixture(scope="module")
def built(tmp_path_factory, toy_cache):
    """(dataroot, cache, landmarks, logs, cache with stored images, its spec)."""
    root = tmp_path_factory.mktemp("camera_root")
    landmarks = write_dataroot(root / "data")
    codebook = Path(toy_cache) / "codebook.json"
    spec = root / "stored.toml"
    spec.write_text(
        f'inherit = "{SPECS / "mini.toml"}"\nname = "mini_images"\n'
        "[cameras]\nstore_images = true\nstored_size = [704, 256]\njpeg_quality = 90\n"
    )
    plain = _build(root, SPECS / "mini.toml", codebook, "out")
    stored = _build(root, spec, codebook, "out")
    return root / "data", plain, landmarks, open_logs(root / "logs"), stored, spec


def test_logs_hold_each_camera_with_its_own_timestamp_and_pose(built):
    logs = built[3]
    cams = logs.cameras
    assert cams.num_rows == 12
    assert cams.column("channel").to_pylist() == list(CAMERAS) * 2
    ts = np.array(cams.column("timestamp").to_pylist()).reshape(2, 6)
    assert (ts - logs.timestamps[:, None] == [FIRE_OFFSET_US[c] for c in CAMERAS]).all()


@pytest.mark.parametrize(
    "source, size",
    [("dataroot", (704, 256)), ("stored", (704, 256)), ("stored", (352, 128))],
)
def test_loaded_images_and_geometry_put_each_landmark_on_its_square(built, source, size):
    """From the dataroot's 1600 x 900 files, from the cache's stored 704 x 256 JPEGs as they are,
    and from those resized again."""
    root, plain, landmarks, logs, stored, _ = built
    if source == "dataroot":
        ds = RiskCacheDataset(plain, camera_root=root, camera_size=size)
    else:
        ds = RiskCacheDataset(stored, stored_images=True, camera_size=size)
    for i in range(len(ds)):
        item = ds[i]
        row = int(item["row"])
        k = int(ds.cache.columns["index_in_scene"][row])
        lidar_to_global = _matrix(logs.ego_t[k], logs.ego_q[k]) @ _matrix(*LIDAR)
        assert item["images"].shape == (6, 3, size[1], size[0])
        assert item["images"].dtype == np.uint8
        for c, channel in enumerate(CAMERAS):
            plan = np.linalg.inv(lidar_to_global) @ np.r_[landmarks[k, channel], 1.0]
            cam = np.linalg.inv(item["cam_to_plan"][c].astype(np.float64)) @ plan
            uv = item["cam_intrinsic"][c].astype(np.float64) @ cam[:3]
            u, v = uv[:2] / uv[2]
            bright = item["images"][c].astype(np.float64).mean(axis=0)
            ii, jj = np.nonzero(bright > 128)
            assert len(ii) >= 4, channel
            # pixel centres at +0.5: the blob's centroid in continuous image coordinates
            assert abs(jj.mean() + 0.5 - u) < 1.0 and abs(ii.mean() + 0.5 - v) < 1.0, (
                channel,
                (u, v),
                (jj.mean() + 0.5, ii.mean() + 0.5),
            )


def test_stored_images_are_deterministic_checked_and_counted(built, tmp_path):
    import shutil

    from riskprep import RiskCache

    root, plain, _, _, stored, spec = built
    cache = RiskCache(stored)
    assert cache.manifest["cameras"] == {
        "channels": list(CAMERAS),
        "images": 12,
        "samples_with_all": 2,
        "stored_images": True,
    }
    assert not (Path(plain) / "images").exists()
    from riskprep.inspection import format_report, inspect_cache

    assert "cameras: 12 images, 2 samples with all 6; images stored in the cache: yes" in (
        format_report(inspect_cache(stored))
    )
    images = Path(stored) / "images" / "0.parquet"
    again = _build(root.parent, spec, Path(plain) / "codebook.json", "again")
    assert (Path(again) / "images" / "0.parquet").read_bytes() == images.read_bytes()
    # a flipped byte inside a JPEG fails the page checksum, naming the file
    copy = tmp_path / Path(stored).name
    shutil.copytree(stored, copy)
    data = bytearray((copy / "images" / "0.parquet").read_bytes())
    data[len(data) // 3] ^= 0xFF
    (copy / "images" / "0.parquet").write_bytes(bytes(data))
    with pytest.raises(CacheError, match="0.parquet"):
        RiskCacheDataset(copy, stored_images=True)[0]
    with pytest.raises(CacheError, match="0.parquet"):
        RiskCache(copy).verify()


def test_a_missing_image_names_the_sample_and_the_file(built, tmp_path):
    import shutil

    root, cache = built[:2]
    copy = tmp_path / "data"
    shutil.copytree(root, copy)
    victim = sorted((copy / "samples" / "CAM_BACK").glob("*.jpg"))[0]
    victim.unlink()
    ds = RiskCacheDataset(cache, camera_root=copy)
    with pytest.raises(DatarootError) as err:
        for i in range(len(ds)):
            ds[i]
    assert victim.name in str(err.value)
    assert "sample-" in str(err.value)


def test_a_cache_without_camera_records_gives_one_clear_error(toy_cache, tmp_path):
    from riskprep.inspection import format_report, inspect_cache

    text = format_report(inspect_cache(toy_cache))
    assert "cameras: none (the dataroot has no CAM_* sample_data)" in text
    assert "Privileged inputs (cache manifest): `command` (gt_future" in text
    with pytest.raises(CacheError, match="no camera records"):
        RiskCacheDataset(toy_cache, camera_root=tmp_path)


def test_stored_images_asked_of_a_cache_without_them(built):
    with pytest.raises(CacheError, match="stores no camera images"):
        RiskCacheDataset(built[1], stored_images=True)


def test_the_streaming_dataset_loads_the_same_images(built):
    from riskworld_model.data import StreamingRiskDataset

    root, plain = built[:2]
    mapped = RiskCacheDataset(plain, camera_root=root)
    streamed = list(StreamingRiskDataset(plain, camera_root=root, shuffle=False))
    assert len(streamed) == len(mapped) == 2
    for item in streamed:
        want = mapped[int(np.flatnonzero(mapped.rows == item["row"])[0])]
        for name in ("images", "cam_intrinsic", "cam_to_plan"):
            np.testing.assert_array_equal(item[name], want[name])
