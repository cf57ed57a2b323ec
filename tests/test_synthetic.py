"""The synthetic town dataroot: devkit compatibility, map layers, traffic facts, determinism."""

from __future__ import annotations

import hashlib
import json
import math
from pathlib import Path

import numpy as np
import pytest
from shapely.geometry import Point, Polygon
from shapely.ops import unary_union

from riskprep.synthetic import SynthConfig, write_dataroot
from riskprep.synthetic.config import LOCATIONS, SIM_DT
from riskprep.synthetic.dataroot import generate
from riskprep.synthetic.scenario import (
    EGO_CENTRE_AHEAD,
    EGO_SIZE,
    plan_index,
    scene_plans,
    simulate_scene,
)
from riskprep.synthetic.tables import split_scene_names
from riskprep.synthetic.traffic import MAX_DECEL

VERSION = "v1.0-trainval"
DEFAULT = SynthConfig()

# one worker runs the module: `again` is built once
pytestmark = pytest.mark.xdist_group("synthetic")


@pytest.fixture(scope="module")
def synth(synth_dataroot) -> tuple[Path, dict]:
    return synth_dataroot


@pytest.fixture(scope="module")
def nusc(synth_nusc):
    return synth_nusc


@pytest.fixture(scope="module")
def again(tmp_path_factory) -> dict:
    """The default town written a second time, and what its generation computed on the way: the
    tables (with the true velocities) and, per scene, the plan and the simulated tracks. A
    simulation costs seconds; these are the very calls a test would otherwise repeat."""
    import riskprep.synthetic.dataroot as dataroot

    seen = {"root": tmp_path_factory.mktemp("again"), "tables": [], "plans": [], "tracks": []}

    def recording_generate(*args, **kwargs):
        out = generate(*args, **kwargs)
        seen["tables"].append(out[0])
        return out

    def recording_simulate(town, config, i, plan):
        seen["plans"].append((config, i, plan))
        seen["tracks"].append(simulate_scene(town, config, i, plan))
        return seen["tracks"][-1]

    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(dataroot, "generate", recording_generate)
        mp.setattr(dataroot, "simulate_scene", recording_simulate)
        write_dataroot(seen["root"], DEFAULT)
    assert len(seen["tables"]) == 1 and len(seen["tracks"]) == DEFAULT.scenes
    return seen


@pytest.fixture(scope="module")
def nmap(synth):
    from nuscenes.map_expansion.map_api import NuScenesMap

    return NuScenesMap(dataroot=str(synth[0]), map_name=DEFAULT.location)


def _yaw(q) -> float:
    w, x, y, z = q
    return math.atan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z))


def _ego_poses(nusc, scene) -> tuple[np.ndarray, np.ndarray]:
    """(K, 3) keyframe ego poses x, y, yaw and (K,) timestamps (s) of a scene."""
    poses, ts = [], []
    tok = scene["first_sample_token"]
    while tok:
        sample = nusc.get("sample", tok)
        pose = nusc.get(
            "ego_pose", nusc.get("sample_data", sample["data"]["LIDAR_TOP"])["ego_pose_token"]
        )
        poses.append([*pose["translation"][:2], _yaw(pose["rotation"])])
        ts.append(sample["timestamp"] * 1e-6)
        tok = sample["next"]
    return np.array(poses), np.array(ts)


def _box(x: float, y: float, yaw: float, length: float, width: float) -> Polygon:
    c, s = math.cos(yaw), math.sin(yaw)
    pts = [
        (x + c * u - s * v, y + s * u + c * v)
        for u, v in (
            (length / 2, width / 2),
            (-length / 2, width / 2),
            (-length / 2, -width / 2),
            (length / 2, -width / 2),
        )
    ]
    return Polygon(pts)


def _tree(paths: list[Path]) -> dict[str, str]:
    return {
        str(p.relative_to(paths[0])): hashlib.sha256(p.read_bytes()).hexdigest()
        for p in sorted(paths[0].rglob("*"))
        if p.is_file()
    }


# --------------------------------------------------------------------------- tables


def test_devkit_loads_the_tables(synth, nusc):
    root, summary = synth
    assert len(nusc.scene) == DEFAULT.scenes and len(nusc.sample) == 40 * DEFAULT.scenes
    assert len(nusc.category) == 23 and len(nusc.visibility) == 4 and len(nusc.attribute) == 8
    assert {v["token"] for v in nusc.visibility} == {"1", "2", "3", "4"}
    for name, n in summary["counts"].items():
        assert len(getattr(nusc, name)) == n, name
    starts = []
    for scene in nusc.scene:
        assert scene["nbr_samples"] == 40
        poses, ts = _ego_poses(nusc, scene)
        assert len(ts) == 40
        dt = np.diff(ts)
        assert np.all(np.abs(dt - 0.5) <= 0.008) and np.std(dt) > 0  # jittered by a few ms
        starts.append(ts[0])
    assert len(set(starts)) == len(starts)
    for sd in nusc.sample_data:
        assert (
            sd["is_key_frame"]
            and sd["filename"].startswith("samples/LIDAR_TOP/")
            and sd["channel"] == "LIDAR_TOP"
        )
        assert nusc.get("ego_pose", sd["ego_pose_token"])["translation"][2] == 0.0
    assert len({sd["ego_pose_token"] for sd in nusc.sample_data}) == len(nusc.sample_data)
    yaws = []
    for cs in nusc.calibrated_sensor:
        assert np.allclose(cs["translation"], [0.94, 0.0, 1.84], atol=0.03)
        yaws.append(math.degrees(_yaw(cs["rotation"])))
        w, x, y, z = cs["rotation"]
        assert abs(x) + abs(y) > 1e-4  # small tilt
    assert np.all(np.abs(np.array(yaws) + 90) < 1.0) and np.all(np.abs(np.array(yaws) + 90) > 1e-6)
    assert len(nusc.calibrated_sensor) == DEFAULT.scenes
    for m in nusc.map:
        assert (root / m["filename"]).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_scene_names_split_into_train_and_val(synth, nusc, tmp_path):
    from nuscenes.utils.splits import create_splits_scenes

    splits = create_splits_scenes()
    names = [s["name"] for s in nusc.scene]
    assert (
        sum(n in splits["train"] for n in names) == 6
        and sum(n in splits["val"] for n in names) == 2
    )
    assert synth[1]["splits"] == {"train": 6, "val": 2}
    mini = SynthConfig(scenes=3, version="v1.0-mini", density=0.1, seed=3)
    write_dataroot(tmp_path, mini)
    scenes = json.loads((tmp_path / "v1.0-mini" / "scene.json").read_text())
    names = [s["name"] for s in scenes]
    assert (
        sum(n in splits["mini_train"] for n in names) == 2
        and sum(n in splits["mini_val"] for n in names) == 1
    )
    with pytest.raises(ValueError):
        SynthConfig(scenes=11, version="v1.0-mini")


def test_annotation_chains(nusc):
    single = 0
    for inst in nusc.instance:
        tok, seen, last = inst["first_annotation_token"], 0, ""
        while tok:
            ann = nusc.get("sample_annotation", tok)
            assert ann["instance_token"] == inst["token"] and ann["prev"] == last
            last, tok, seen = tok, ann["next"], seen + 1
        assert seen == inst["nbr_annotations"] and last == inst["last_annotation_token"]
        single += seen == 1
    assert single >= DEFAULT.scenes  # at least one single-annotation instance per scene
    per_scene = {}
    for inst in nusc.instance:
        if inst["nbr_annotations"] == 1:
            sample = nusc.get(
                "sample",
                nusc.get("sample_annotation", inst["first_annotation_token"])["sample_token"],
            )
            per_scene[sample["scene_token"]] = True
    assert len(per_scene) == DEFAULT.scenes


def test_annotation_fields_are_plausible(nusc):
    anns = nusc.sample_annotation
    pts = np.array([a["num_lidar_pts"] for a in anns])
    size = np.array([a["size"] for a in anns])
    z = np.array([a["translation"][2] for a in anns])
    assert np.allclose(z, size[:, 2] / 2, atol=1e-3)
    assert all(abs(a["rotation"][1]) + abs(a["rotation"][2]) == 0 for a in anns)  # yaw only
    dist = []
    for a in anns:
        sample = nusc.get("sample", a["sample_token"])
        pose = nusc.get(
            "ego_pose", nusc.get("sample_data", sample["data"]["LIDAR_TOP"])["ego_pose_token"]
        )
        dist.append(math.dist(a["translation"][:2], pose["translation"][:2]))
    dist = np.array(dist)
    assert dist.max() < DEFAULT.annotation_range_m + 3.0
    assert np.median(pts[dist < 20]) > 5 * np.median(pts[dist > 50])
    assert 0 < (pts == 0).mean() < 0.3
    assert {a["visibility_token"] for a in anns} == {"1", "2", "3", "4"}
    names = {a["name"] for a in nusc.attribute}
    used = {nusc.get("attribute", t)["name"] for a in anns for t in a["attribute_tokens"]}
    assert (
        {
            "vehicle.moving",
            "vehicle.parked",
            "vehicle.stopped",
            "pedestrian.moving",
            "pedestrian.standing",
            "cycle.with_rider",
        }
        <= used
        <= names
    )
    for a in anns:
        cat = a["category_name"]
        attrs = {nusc.get("attribute", t)["name"].split(".")[0] for t in a["attribute_tokens"]}
        if cat.startswith("movable_object"):
            assert not attrs
        elif cat in ("vehicle.bicycle", "vehicle.motorcycle"):
            assert attrs == {"cycle"}
        elif cat.startswith("vehicle"):
            assert attrs == {"vehicle"}
        else:
            assert attrs == {"pedestrian"}


@pytest.mark.slow
def test_box_velocity_nan_and_matches_simulation(nusc, again):
    truth = again["tables"][0].velocity  # of generate(DEFAULT)
    errors, nan_single, gaps = [], 0, 0
    for a in nusc.sample_annotation:
        v = nusc.box_velocity(a["token"])
        if not a["prev"] and not a["next"]:
            assert np.all(np.isnan(v))
            nan_single += 1
            continue
        if not (a["prev"] and a["next"]):
            continue
        t = nusc.get("sample", a["sample_token"])["timestamp"]
        tp = nusc.get("sample", nusc.get("sample_annotation", a["prev"])["sample_token"])[
            "timestamp"
        ]
        tn = nusc.get("sample", nusc.get("sample_annotation", a["next"])["sample_token"])[
            "timestamp"
        ]
        if tn - tp > 3.0e6:
            assert np.all(np.isnan(v))
            gaps += 1
        elif tn - t < 0.51e6 and t - tp < 0.51e6:
            errors.append(np.hypot(*(v[:2] - np.array(truth[a["token"]]))))
    errors = np.array(errors)
    assert nan_single >= DEFAULT.scenes and gaps >= DEFAULT.scenes
    assert len(errors) > 1000
    assert np.percentile(errors, 95) < 0.5 and np.median(errors) < 0.05 and errors.max() < 4.0


# --------------------------------------------------------------------------- map


def test_map_layers(synth, nmap):
    for layer in (
        "drivable_area",
        "road_segment",
        "road_block",
        "lane",
        "lane_connector",
        "ped_crossing",
        "walkway",
        "stop_line",
        "carpark_area",
        "road_divider",
        "lane_divider",
        "traffic_light",
    ):
        assert len(getattr(nmap, layer)) > 0, layer
    inter = [r["is_intersection"] for r in nmap.road_segment]
    assert any(inter) and not all(inter)
    types = {r["stop_line_type"] for r in nmap.stop_line}
    assert {"PED_CROSSING", "TRAFFIC_LIGHT"} <= types
    for r in nmap.stop_line:
        for t in r["ped_crossing_tokens"]:
            nmap.get("ped_crossing", t)
        for t in r["traffic_light_tokens"]:
            nmap.get("traffic_light", t)
    for rec in nmap.lane + nmap.lane_connector:
        assert rec["token"] in nmap.arcline_path_3 and rec["token"] in nmap.connectivity
    holes = sum(
        len(nmap.get("polygon", p)["holes"])
        for r in nmap.drivable_area
        for p in r["polygon_tokens"]
    )
    assert holes >= 1
    div = nmap.extract_line(nmap.road_divider[0]["line_token"])
    assert div.length > 50 and div.is_simple
    assert nmap.extract_polygon(nmap.lane[0]["polygon_token"]).is_valid
    x, y = np.array(div.coords).mean(axis=0)
    recs = nmap.get_records_in_patch(
        (x - 60, y - 60, x + 60, y + 60), nmap.non_geometric_layers, mode="intersect"
    )
    assert all(
        recs[k] for k in ("lane", "road_divider", "lane_divider", "walkway", "drivable_area")
    )
    lane = nmap.get_closest_lane(x, y - 2.0)
    assert lane and nmap.get_outgoing_lane_ids(lane)
    assert any(nmap.get_next_roads(x, y - 2.0).values())
    assert len(nmap.discretize_centerlines(1.0)) == len(nmap.lane) + len(nmap.lane_connector)
    carparks = [nmap.extract_polygon(a["polygon_token"]) for a in nmap.carpark_area]
    # two 5.5 m slot rows and an aisle
    assert carparks and all(p.is_valid and p.area > 100.0 for p in carparks)
    from nuscenes.map_expansion.map_api import NuScenesMap

    for loc in LOCATIONS:
        if loc != DEFAULT.location:
            assert len(NuScenesMap(dataroot=str(synth[0]), map_name=loc).lane) == 0


def test_two_lanes_each_way(nmap):
    lanes = [
        (
            nmap.extract_polygon(r["polygon_token"]),
            nmap.arcline_path_3[r["token"]][0]["start_pose"][2],
        )
        for r in nmap.lane
    ]
    for rec in nmap.road_divider:
        line = nmap.extract_line(rec["line_token"])
        (x0, y0), (x1, y1) = line.coords[0], line.coords[-1]
        d = np.array([x1 - x0, y1 - y0]) / line.length
        n = np.array([-d[1], d[0]])
        mid = np.array(line.interpolate(0.43, normalized=True).coords[0])  # not on a piece boundary
        found = []
        for off in (-5.25, -1.75, 1.75, 5.25):
            p = Point(*(mid + off * n))
            hit = [yaw for poly, yaw in lanes if poly.contains(p)]
            assert len(hit) == 1, (rec["token"], off)
            found.append(hit[0])
        forward = math.atan2(d[1], d[0])
        for off, yaw in zip((-5.25, -1.75, 1.75, 5.25), found, strict=True):
            want = forward if off < 0 else forward + math.pi  # right-hand traffic
            assert abs((yaw - want + math.pi) % (2 * math.pi) - math.pi) < 1e-3


def test_ego_stays_on_drivable_area(nusc, nmap):
    drivable = unary_union(
        [nmap.extract_polygon(p) for r in nmap.drivable_area for p in r["polygon_tokens"]]
    )
    for scene in nusc.scene:
        poses, _ = _ego_poses(nusc, scene)
        for x, y, yaw in poses:
            assert drivable.contains(
                _box(
                    x + EGO_CENTRE_AHEAD * math.cos(yaw),
                    y + EGO_CENTRE_AHEAD * math.sin(yaw),
                    yaw,
                    EGO_SIZE[1],
                    EGO_SIZE[0],
                )
            )
        x, y, yaw = poses[len(poses) // 2]
        mask = nmap.get_map_mask((x, y, 40, 40), math.degrees(yaw), ["drivable_area"], (80, 80))[0]
        assert mask[38:42, 38:42].all()


# --------------------------------------------------------------------------- traffic


def test_ego_turns_and_stops(nusc):
    left = right = stop = 0
    speeds = []
    for scene in nusc.scene:
        poses, ts = _ego_poses(nusc, scene)
        turn = math.degrees(np.unwrap(poses[:, 2])[-1] - poses[0, 2])
        v = np.hypot(*np.diff(poses[:, :2], axis=0).T) / np.diff(ts)
        speeds.append(v)
        left += turn > 60
        right += turn < -60
        stop += v.min() < 0.2
    assert left >= 1 and right >= 1 and stop >= 1
    v = np.concatenate(speeds)
    assert v.max() < 14.5 and np.mean(v > 1.0) > 0.5


def test_no_ego_actor_overlap(nusc):
    for sample in nusc.sample:
        pose = nusc.get(
            "ego_pose", nusc.get("sample_data", sample["data"]["LIDAR_TOP"])["ego_pose_token"]
        )
        x, y, _ = pose["translation"]
        yaw = _yaw(pose["rotation"])
        ego = _box(
            x + EGO_CENTRE_AHEAD * math.cos(yaw),
            y + EGO_CENTRE_AHEAD * math.sin(yaw),
            yaw,
            EGO_SIZE[1],
            EGO_SIZE[0],
        )
        for tok in sample["anns"]:
            a = nusc.get("sample_annotation", tok)
            w, length, _ = a["size"]
            box = _box(a["translation"][0], a["translation"][1], _yaw(a["rotation"]), length, w)
            assert not ego.intersects(box), (sample["token"], a["category_name"])


def test_box_overlap_matches_shapely():
    from riskprep.geometry import box_corners_xy
    from riskprep.synthetic.scenario import boxes_overlap

    rng = np.random.default_rng(0)
    centres = rng.uniform(-4, 4, size=(400, 2))
    length, width, yaw = rng.uniform(0.4, 6, 400), rng.uniform(0.4, 3, 400), rng.uniform(-4, 4, 400)
    ego = box_corners_xy(np.zeros((1, 2)), 4.0, 2.0, np.array([0.3]))[0]
    boxes = box_corners_xy(centres, length, width, yaw)
    want = np.array([Polygon(ego).intersects(Polygon(b)) for b in boxes])
    assert 50 < want.sum() < 350 and np.array_equal(boxes_overlap(ego, boxes), want)


def test_each_split_spreads_over_the_plans(nusc):
    # 6 train scenes take plans 0, 1, 2, 4, 5, 6 (j * 8 // 6); 2 val scenes plans 0 and 4
    assert [plan_index(0, j, 6) for j in range(6)] == [0, 1, 2, 4, 5, 6]
    # cycles from 8 on
    assert [plan_index(0, j, 12) for j in range(12)] == [0, 1, 2, 3, 4, 5, 6, 7, 0, 1, 2, 3]
    assert plan_index(3, 1, 2) == 7
    from nuscenes.utils.splits import create_splits_scenes

    val = set(create_splits_scenes()["val"])
    val_plans = [
        s["description"].split("(")[1].split(")")[0] for s in nusc.scene if s["name"] in val
    ]
    assert val_plans == ["left on green", "jaywalker ahead"]


@pytest.mark.slow
def test_no_vehicle_brakes_beyond_the_emergency_limit(again):
    # The no-collision clamp of the car-following model must never have to bite: merges wait at
    # the line, lane changes need room, jaywalkers do not step out in front of a car that cannot
    # stop.
    plans = scene_plans([split for _, split in split_scene_names(DEFAULT)], DEFAULT.seed)
    # the default town's simulation, scene by scene: simulate_scene(town, DEFAULT, i, plans[i])
    assert again["plans"] == [(DEFAULT, i, plan) for i, plan in enumerate(plans)]
    for i, tracks in enumerate(again["tracks"]):
        vehicles = np.array([k == "vehicle" for k in tracks.kinds])
        decel = -np.diff(tracks.speed[:, vehicles], axis=0) / SIM_DT
        assert np.nanmax(decel) <= MAX_DECEL + 1e-9, f"scene {i}: {np.nanmax(decel):.1f} m/s^2"


def test_risk_summary(synth):
    summary = synth[1]
    assert summary["cut_ins"] > 0 and summary["crossing_pedestrians"] > 0
    assert summary["dropped_overlapping_actors"] == 0
    assert (
        summary["ego"]["left_turns"] >= 1
        and summary["ego"]["right_turns"] >= 1
        and summary["ego"]["stops"] >= 1
    )


@pytest.mark.slow
def test_density_one_is_nuscenes_like():
    _, _, summary = generate(SynthConfig(density=1.0, seed=1))  # write_dataroot's summary
    assert 30.0 <= summary["mean_actors_within_50m"] <= 50.0
    assert summary["cut_ins"] > 0


@pytest.mark.slow
def test_deterministic(synth, again, tmp_path):
    root, _ = synth
    write_dataroot(tmp_path / "other", SynthConfig(seed=1))
    a, b, c = _tree([root]), _tree([again["root"]]), _tree([tmp_path / "other"])
    assert a == b
    assert a.keys() == c.keys()
    assert a[f"{VERSION}/sample_annotation.json"] != c[f"{VERSION}/sample_annotation.json"]
