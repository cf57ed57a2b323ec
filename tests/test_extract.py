"""Canonical logs from the real nuScenes mini scenes, checked against nuscenes-devkit itself."""

from __future__ import annotations

import json
import math
import shutil

import numpy as np
import pytest

from riskprep.geometry import lidar_origin_global, sensor_frame
from riskprep.sources import open_logs
from riskprep.sources.base import CATEGORY_GROUPS, GROUPS
from riskprep.sources.nuscenes import DatarootError, NuScenesSource

DATASETS = pytest.mark.parametrize(
    "data",
    [
        pytest.param(("real_logs", "real_nusc"), id="real_mini", marks=pytest.mark.real_data),
        pytest.param(("synth_logs", "synth_nusc"), id="synthetic"),
    ],
)


@pytest.fixture()
def pair(request, data):
    return request.getfixturevalue(data[0]), request.getfixturevalue(data[1])


def test_counts_equal_devkit(real_logs, real_nusc):
    """Every record of the dataroot under test is extracted (counts from its devkit tables)."""
    meta = real_logs.meta
    assert meta["counts"]["scenes"] == len(real_nusc.scene) > 0
    assert meta["counts"]["samples"] == len(real_nusc.sample) > 0
    assert meta["counts"]["boxes"] == len(real_nusc.sample_annotation) > 0
    assert meta["counts"]["instances"] == len(real_nusc.instance) > 0
    assert meta["skip_counts"] == {}
    assert real_logs.boxes.num_rows == len(real_nusc.sample_annotation)
    assert real_logs.samples.num_rows == len(real_nusc.sample)
    assert meta["version"] == "v1.0-mini" and meta["devkit_version"] == "1.2.0"


def test_synthetic_counts_equal_devkit(synth_logs, synth_nusc):
    counts = synth_logs.meta["counts"]
    assert counts["scenes"] == len(synth_nusc.scene) == 8
    assert counts["samples"] == len(synth_nusc.sample) == 8 * 40
    assert counts["boxes"] == len(synth_nusc.sample_annotation)
    assert counts["instances"] == len(synth_nusc.instance)
    assert synth_logs.meta["skip_counts"] == {}


@DATASETS
def test_splits_and_scene_order(pair):
    from nuscenes.utils.splits import create_splits_scenes

    logs, nusc = pair
    splits = create_splits_scenes(verbose=False)
    version = logs.meta["version"]
    names = logs.scenes.column("name").to_pylist()
    assert names == sorted(names)
    for name, split in zip(names, logs.scenes.column("split").to_pylist(), strict=True):
        expected = {
            "v1.0-mini": {"train": "mini_train", "val": "mini_val"},
            "v1.0-trainval": {"train": "train", "val": "val"},
        }[version][split]
        assert name in splits[expected]
    if version == "v1.0-mini":  # every scene of the dataroot, whichever mini splits it holds
        assert set(names) == {scene["name"] for scene in nusc.scene}
        assert set(names) <= set(splits["mini_train"]) | set(splits["mini_val"])
    else:
        assert set(logs.scenes.column("split").to_pylist()) == {"train", "val"}
    # Samples run scene by scene in time order, with their index in the scene.
    for row in range(len(logs.sample_tokens)):
        sample = nusc.get("sample", logs.sample_tokens[row])
        assert logs.timestamps[row] == sample["timestamp"]
        nxt = logs.next_row[row]
        assert (nxt == -1) == (sample["next"] == "")
        if nxt >= 0:
            assert logs.sample_tokens[nxt] == sample["next"]
            assert logs.sample_index[nxt] == logs.sample_index[row] + 1


@pytest.mark.slow
@DATASETS
def test_boxes_in_lidar_frame_equal_get_sample_data(pair):
    from pyquaternion import Quaternion

    logs, nusc = pair
    tokens = logs.boxes.column("token").to_pylist()
    worst = 0.0
    for row, token in enumerate(logs.sample_tokens):
        sample = nusc.get("sample", token)
        _, boxes, _ = nusc.get_sample_data(sample["data"]["LIDAR_TOP"])
        frame = sensor_frame(logs.ego_t[row], logs.ego_q[row], logs.lidar_t[row], logs.lidar_q[row])
        sl = slice(logs.box_start[row], logs.box_end[row])
        ours = dict(zip(tokens[sl], range(sl.start, sl.stop), strict=True))
        assert set(ours) == {b.token for b in boxes}
        if not boxes:
            continue
        rows = [ours[box.token] for box in boxes]  # ours in the devkit's order
        centers = frame.points(logs.box_xyz[rows])
        for box, i, center in zip(boxes, rows, centers, strict=True):
            rot = frame.rotation @ Quaternion(logs.box_q[i]).rotation_matrix
            worst = max(
                worst, np.abs(center - box.center).max(), np.abs(rot - box.rotation_matrix).max()
            )
        np.testing.assert_array_equal(logs.box_wlh[rows], np.stack([box.wlh for box in boxes]))
    assert worst < 1e-6


@DATASETS
def test_velocity_rotates_like_devkit_box_and_nan_stays_nan(pair):
    from pyquaternion import Quaternion

    logs, nusc = pair
    tokens = logs.boxes.column("token").to_pylist()
    n_nan = 0
    for row in range(0, len(logs.sample_tokens), 7):
        sample = nusc.get("sample", logs.sample_tokens[row])
        sd = nusc.get("sample_data", sample["data"]["LIDAR_TOP"])
        pose = nusc.get("ego_pose", sd["ego_pose_token"])
        cal = nusc.get("calibrated_sensor", sd["calibrated_sensor_token"])
        frame = sensor_frame(logs.ego_t[row], logs.ego_q[row], logs.lidar_t[row], logs.lidar_q[row])
        for i in range(logs.box_start[row], logs.box_end[row]):
            expected = nusc.box_velocity(tokens[i])
            np.testing.assert_array_equal(np.isnan(logs.box_vel[i]), np.isnan(expected))
            n_nan += int(np.isnan(expected[0]))
            box = nusc.get_box(tokens[i])
            box.velocity = expected
            box.translate(-np.array(pose["translation"]))
            box.rotate(Quaternion(pose["rotation"]).inverse)
            box.translate(-np.array(cal["translation"]))
            box.rotate(Quaternion(cal["rotation"]).inverse)
            np.testing.assert_allclose(
                frame.vectors(logs.box_vel[i]), box.velocity, atol=1e-9, equal_nan=True
            )
    assert n_nan > 0  # the real data has single-annotation instances


@DATASETS
def test_future_lidar_origins_match_devkit_transforms(pair):
    from nuscenes.utils.geometry_utils import transform_matrix
    from pyquaternion import Quaternion

    logs, nusc = pair

    def lidar_to_global(sample_token):
        sd = nusc.get("sample_data", nusc.get("sample", sample_token)["data"]["LIDAR_TOP"])
        pose = nusc.get("ego_pose", sd["ego_pose_token"])
        cal = nusc.get("calibrated_sensor", sd["calibrated_sensor_token"])
        return transform_matrix(
            pose["translation"], Quaternion(pose["rotation"])
        ) @ transform_matrix(cal["translation"], Quaternion(cal["rotation"]))

    for row in range(0, len(logs.sample_tokens) - 6, 11):
        frame = sensor_frame(logs.ego_t[row], logs.ego_q[row], logs.lidar_t[row], logs.lidar_q[row])
        current = np.linalg.inv(lidar_to_global(logs.sample_tokens[row]))
        nxt = row
        for _ in range(6):
            nxt = logs.next_row[nxt]
            if nxt < 0:
                break
            expected = (current @ lidar_to_global(logs.sample_tokens[nxt]))[:3, 3]
            ours = frame.points(
                lidar_origin_global(logs.ego_t[nxt], logs.ego_q[nxt], logs.lidar_t[nxt])
            )
            np.testing.assert_allclose(ours, expected, atol=1e-6)


def test_groups_follow_documented_mapping(real_logs):
    categories = real_logs.boxes.column("category").to_pylist()
    groups = [GROUPS[g] for g in real_logs.box_group]
    assert all(CATEGORY_GROUPS[c] == g for c, g in zip(categories, groups, strict=True))
    assert set(groups) == {"vehicle", "pedestrian", "cyclist", "static"}


def test_map_geometry_matches_devkit_records(real_logs, real_mini):
    import shapely
    from nuscenes.map_expansion.map_api import NuScenesMap

    for location in real_logs.locations[:2]:  # the maps of the dataroot under test
        nmap = NuScenesMap(dataroot=str(real_mini), map_name=location)
        table = real_logs.map_table(location)
        layers = table.column("layer").to_pylist()
        tokens = table.column("token").to_pylist()
        rings = table.column("rings").to_pylist()
        assert layers.count("lane") == len(nmap.lane)
        assert layers.count("lane_divider") == len(nmap.lane_divider)
        assert layers.count("drivable_area") == sum(
            len(r["polygon_tokens"]) for r in nmap.drivable_area
        )
        for layer, token, rr in zip(layers, tokens, rings, strict=True):
            if layer == "drivable_area":
                poly = shapely.Polygon(
                    np.reshape(rr[0], (-1, 2)), [np.reshape(h, (-1, 2)) for h in rr[1:]]
                )
                assert math.isclose(poly.area, nmap.extract_polygon(token).area, rel_tol=1e-9)
        edges = [
            shapely.LineString(np.reshape(r[0], (-1, 2)))
            for r, layer in zip(rings, layers, strict=True)
            if layer == "road_edge"
        ]
        union = shapely.unary_union(
            [
                shapely.make_valid(nmap.extract_polygon(t))
                for r in nmap.drivable_area
                for t in r["polygon_tokens"]
            ]
        )
        assert math.isclose(sum(e.length for e in edges), union.boundary.length, rel_tol=1e-9)


# ---------------------------------------------------------------------------------------- bad input


@pytest.fixture()
def broken_root(real_mini, tmp_path):
    """A dataroot to break: writable copies of the metadata tables, links to the map files (a
    downloaded mini's maps are hundreds of MB; the reference dataroot is read-only)."""
    root = tmp_path / "root"
    shutil.copytree(real_mini / "v1.0-mini", root / "v1.0-mini")
    for path in root.rglob("*"):
        path.chmod(0o755 if path.is_dir() else 0o644)
    for src in sorted((real_mini / "maps").rglob("*")):
        dst = root / src.relative_to(real_mini)
        if src.is_dir():
            dst.mkdir(parents=True, exist_ok=True)
        else:
            dst.parent.mkdir(parents=True, exist_ok=True)
            dst.symlink_to(src.resolve())
    return root


def _edit(root, table, fn):
    path = root / "v1.0-mini" / f"{table}.json"
    records = json.loads(path.read_text())
    fn(records)
    path.write_text(json.dumps(records))


def test_missing_table_names_the_file(broken_root, tmp_path):
    (broken_root / "v1.0-mini" / "ego_pose.json").unlink()
    with pytest.raises(DatarootError, match=r"ego_pose\.json: required nuScenes table missing"):
        NuScenesSource(broken_root, "v1.0-mini").extract(tmp_path / "logs", progress=False)


def test_missing_version_folder(real_mini, tmp_path):
    with pytest.raises(DatarootError, match="v1.0-trainval: version folder not found"):
        NuScenesSource(real_mini, "v1.0-trainval").extract(tmp_path / "logs", progress=False)


def _table(root, name: str) -> list[dict]:
    return json.loads((root / "v1.0-mini" / f"{name}.json").read_text())


def test_missing_map_file_names_file_and_scenes(broken_root, tmp_path):
    logs = {r["token"]: r["location"] for r in _table(broken_root, "log")}
    scene = _table(broken_root, "scene")[-1]  # its location's map goes missing
    location = logs[scene["log_token"]]
    (broken_root / "maps" / "expansion" / f"{location}.json").unlink()
    with pytest.raises(
        DatarootError, match=rf"{location}\.json: map expansion file missing .*{scene['name']}"
    ):
        NuScenesSource(broken_root, "v1.0-mini").extract(tmp_path / "logs", progress=False)
    assert not (tmp_path / "logs" / "logs.json").exists()


def test_bad_records_are_counted_skips(broken_root, tmp_path):
    scenes = {
        s["name"]: s for s in json.loads((broken_root / "v1.0-mini" / "scene.json").read_text())
    }
    samples = json.loads((broken_root / "v1.0-mini" / "sample.json").read_text())
    by_scene = {}
    for s in samples:
        by_scene.setdefault(s["scene_token"], []).append(s)
    # scene-0553: a next pointer that does not resolve -> the scene is skipped.
    broken_chain = next(s for s in by_scene[scenes["scene-0553"]["token"]] if s["next"])
    # scene-0757: one sample's LIDAR_TOP ego pose has a NaN translation -> the scene is skipped.
    bad_pose_sample = by_scene[scenes["scene-0757"]["token"]][5]["token"]
    sds = json.loads((broken_root / "v1.0-mini" / "sample_data.json").read_text())
    bad_pose_token = next(
        sd["ego_pose_token"] for sd in sds if sd["sample_token"] == bad_pose_sample
    )

    def break_next(records):
        for r in records:
            if r["token"] == broken_chain["token"]:
                r["next"] = "0" * 32

    def nan_pose(records):
        for r in records:
            if r["token"] == bad_pose_token:
                r["translation"][0] = float("nan")

    anns = json.loads((broken_root / "v1.0-mini" / "sample_annotation.json").read_text())
    keep = {s["token"] for s in samples if s["scene_token"] == scenes["scene-0061"]["token"]}
    victims = [a for a in anns if a["sample_token"] in keep and a["prev"] and a["next"]][:3]
    zero_size, nan_trans, bad_link = (v["token"] for v in victims)

    def break_annotations(records):
        for r in records:
            if r["token"] == zero_size:
                r["size"][1] = 0.0
            elif r["token"] == nan_trans:
                r["translation"][2] = float("nan")
            elif r["token"] == bad_link:
                r["next"] = "f" * 32

    _edit(broken_root, "sample", break_next)
    _edit(broken_root, "ego_pose", nan_pose)
    _edit(broken_root, "sample_annotation", break_annotations)

    summary = NuScenesSource(broken_root, "v1.0-mini").extract(tmp_path / "logs", progress=False)
    counts = summary.skip_counts()
    assert counts == {
        "annotation:bad_pose": 1,
        "annotation:bad_size": 1,
        "scene:broken_sample_chain": 1,
        "scene:no_lidar_pose": 1,
        "velocity:broken_annotation_chain": 1,
    }
    by_record = {(s.kind, s.record): s for s in summary.skips}
    assert ("scene", "scene-0553") in by_record and ("scene", "scene-0757") in by_record
    assert bad_pose_sample in by_record[("scene", "scene-0757")].detail
    assert {("annotation", zero_size), ("annotation", nan_trans), ("velocity", bad_link)} <= set(
        by_record
    )
    logs = open_logs(tmp_path / "logs")
    assert logs.meta["skip_counts"] == counts and len(logs.meta["skips"]) == 5
    assert set(logs.scenes.column("name").to_pylist()) == set(scenes) - {
        "scene-0553",
        "scene-0757",
    }
    tokens = logs.boxes.column("token").to_pylist()
    assert zero_size not in tokens and nan_trans not in tokens
    assert np.isnan(logs.box_vel[tokens.index(bad_link)]).all()
    # Nothing else lost: every annotation of kept samples is there but the two bad ones.
    kept_samples = set(logs.sample_tokens)
    expected = sum(1 for a in anns if a["sample_token"] in kept_samples) - 2
    assert len(tokens) == expected
    assert "skips:" in summary.format() and "scene-0553" in summary.format()


def test_cli_extract_prints_summary(real_mini, real_nusc, tmp_path, capsys):
    from riskprep.cli import main

    assert (
        main(
            [
                "extract",
                "--dataroot",
                str(real_mini),
                "--version",
                "v1.0-mini",
                "--out",
                str(tmp_path / "logs"),
                "--no-progress",
            ]
        )
        == 0
    )
    out = capsys.readouterr().out
    nusc = real_nusc
    counts = (
        f"scenes={len(nusc.scene)}, samples={len(nusc.sample)}, "
        f"boxes={len(nusc.sample_annotation)}, instances={len(nusc.instance)}"
    )
    assert counts in out and "peak RSS" in out
    assert (
        main(
            [
                "extract",
                "--dataroot",
                str(tmp_path / "nowhere"),
                "--version",
                "v1.0-mini",
                "--out",
                str(tmp_path / "x"),
            ]
        )
        == 1
    )
    assert "version folder not found" in capsys.readouterr().err
