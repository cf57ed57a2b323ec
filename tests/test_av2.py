"""Argoverse 2 sensor logs through the pipeline (riskprep/sources/av2.py), on the real AV2 log of
the reference root, against references computed here from its feather and JSON files: box centres
from the cuboids and the ego poses (own quaternion code), the planning frame's forward axis, the
map layers against shapely at the cell centres, and the cache read by inspect, the dataset and the
evaluator (the GT scores 0). The counts asserted are those of the reference root's one log
(``../shared/data/av2``, or a ``RISKWORLD_AV2_ROOT`` holding that log alone)."""

from __future__ import annotations

import ast
import json
import math
import shutil
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc
import pyarrow.feather as feather
import pytest
import shapely
from conftest import SPECS

from riskprep import cli
from riskprep.build import BuildRequest, build_cache
from riskprep.errors import CodebookError, DatarootError, InputError, LogsError
from riskprep.maps import MapIndex, rasterize_map
from riskprep.raster.grid import RasterGrid
from riskprep.sources import ADAPTERS, SOURCE_NAMES, open_logs
from riskprep.sources import av2 as av2_module
from riskprep.sources.av2 import (
    AV2_CATEGORIES,
    PLANNING_TRANSLATION,
    AV2Source,
    Poses,
)
from riskprep.sources.base import CATEGORY_GROUPS
from riskprep.spec import LINE_LAYERS, MAP_LAYERS, POLYGON_LAYERS, load_spec
from riskprep.states import planning_frame
from riskprep.versions import EXTRACTOR_VERSION

SPEC = load_spec(SPECS / "nuscenes_drf.toml")

AV2_SENSOR_CATEGORIES = """ANIMAL ARTICULATED_BUS BICYCLE BICYCLIST BOLLARD BOX_TRUCK BUS
CONSTRUCTION_BARREL CONSTRUCTION_CONE DOG LARGE_VEHICLE MESSAGE_BOARD_TRAILER
MOBILE_PEDESTRIAN_CROSSING_SIGN MOTORCYCLE MOTORCYCLIST OFFICIAL_SIGNALER PEDESTRIAN
RAILED_VEHICLE REGULAR_VEHICLE SCHOOL_BUS SIGN STOP_SIGN STROLLER TRAFFIC_LIGHT_TRAILER TRUCK
TRUCK_CAB VEHICULAR_TRAILER WHEELCHAIR WHEELED_DEVICE WHEELED_RIDER""".split()
"""The 30 categories of the AV2 sensor dataset (av2-api ``AnnotationCategories``)."""


def rotation_matrix(w: float, x: float, y: float, z: float) -> np.ndarray:
    """The rotation of a unit quaternion, written out here (not `riskprep.geometry`)."""
    return np.array(
        [
            [w * w + x * x - y * y - z * z, 2 * (x * y - w * z), 2 * (x * z + w * y)],
            [2 * (x * y + w * z), w * w - x * x + y * y - z * z, 2 * (y * z - w * x)],
            [2 * (x * z - w * y), 2 * (y * z + w * x), w * w - x * x - y * y + z * z],
        ]
    )


class RawLog:
    """The one log of a root, read here straight from its files (pyarrow and json)."""

    def __init__(self, root: Path) -> None:
        [self.folder] = sorted((root / "sensor").glob("*/*"))
        self.log_id = self.folder.name
        self.cuboids = feather.read_table(self.folder / "annotations.feather").to_pylist()
        self.poses = feather.read_table(self.folder / "city_SE3_egovehicle.feather").to_pylist()
        [path] = (self.folder / "map").glob("log_map_archive_*.json")
        self.map = json.loads(path.read_text())
        stamps = sorted({c["timestamp_ns"] for c in self.cuboids})
        self.keyframes = stamps[::5]
        by_time = {p["timestamp_ns"]: p for p in self.poses}
        # every keyframe is a pose row of this log: no interpolation in the reference
        self.pose = {t: by_time[t] for t in self.keyframes}
        self.datum = float(np.mean([self.pose[t]["tz_m"] for t in self.keyframes]))

    def ego(self, t: int) -> tuple[np.ndarray, np.ndarray]:
        """Rotation matrix and translation (global frame: datum subtracted) at keyframe ``t``."""
        p = self.pose[t]
        return (
            rotation_matrix(p["qw"], p["qx"], p["qy"], p["qz"]),
            np.array([p["tx_m"], p["ty_m"], p["tz_m"] - self.datum]),
        )

    def centre(self, cuboid: dict) -> np.ndarray:
        r, t = self.ego(cuboid["timestamp_ns"])
        return r @ np.array([cuboid["tx_m"], cuboid["ty_m"], cuboid["tz_m"]]) + t


@pytest.fixture(scope="module")
def raw(av2_root) -> RawLog:
    return RawLog(av2_root)


def _copy_log(raw: RawLog, root: Path) -> Path:
    """The log's annotations, poses and map (not its ground-height raster) in ``root``."""
    folder = root / "sensor" / "val" / raw.log_id
    (folder / "map").mkdir(parents=True)
    for name in ("annotations.feather", "city_SE3_egovehicle.feather"):
        shutil.copy(raw.folder / name, folder / name)
    for path in (raw.folder / "map").glob("log_map_archive_*.json"):
        shutil.copy(path, folder / "map" / path.name)
    return folder


def test_scenes_keyframes_and_tokens(av2_logs, raw):
    assert av2_logs.meta["source"] == "av2" and av2_logs.meta["version"] == "av2-sensor"
    assert av2_logs.meta["skip_counts"] == {}
    assert av2_logs.scenes.column("name").to_pylist() == [raw.log_id]
    assert av2_logs.scenes.column("split").to_pylist() == ["val"]
    [location] = av2_logs.locations
    assert location == f"PIT-{raw.log_id}" == av2_logs.sample_location(0)
    # every 5th distinct annotated timestamp from the first: 2 Hz
    assert len(raw.keyframes) == 32
    assert av2_logs.timestamps.tolist() == [t // 1000 for t in raw.keyframes]
    assert av2_logs.sample_tokens.tolist() == [f"{raw.log_id}_{t}" for t in raw.keyframes]
    assert np.allclose(np.diff(av2_logs.timestamps) * 1e-6, 0.5, atol=0.01)
    assert set(av2_logs.samples.column("split").to_pylist()) == {"val"}
    assert av2_logs.cameras.num_rows == 0
    assert av2_logs.meta["empty_layers"] == ["walkway", "stop_line", "carpark_area"]


def test_ego_poses_at_pose_rows_and_between_them(av2_logs, raw):
    for row, t in enumerate(raw.keyframes):  # each keyframe coincides with a pose row
        r, trans = raw.ego(t)
        q = raw.pose[t]
        assert np.array_equal(av2_logs.ego_t[row], trans)
        assert av2_logs.ego_q[row].tolist() == [q["qw"], q["qx"], q["qy"], q["qz"]]
    # between two pose rows, by hand: halfway, slerp is the normalized sum and the translation
    # the mean; a timestamp outside the poses names the log
    a, b = raw.poses[100], raw.poses[101]
    stamps = np.array([a["timestamp_ns"], b["timestamp_ns"]], dtype=np.int64)
    trans = np.array([[p[k] for k in ("tx_m", "ty_m", "tz_m")] for p in (a, b)])
    rot = np.array([[p[k] for k in ("qw", "qx", "qy", "qz")] for p in (a, b)])
    poses = Poses(raw.log_id, stamps, trans, rot)
    assert (stamps[1] - stamps[0]) % 2 == 0
    mid = np.array([stamps[0] + (stamps[1] - stamps[0]) // 2])
    t_mid, q_mid = poses.at(mid)
    assert np.allclose(t_mid[0], trans.mean(0), atol=1e-9)
    assert np.allclose(q_mid[0], rot.sum(0) / np.linalg.norm(rot.sum(0)), atol=1e-12)
    with pytest.raises(DatarootError, match=f"log {raw.log_id}: keyframe timestamp"):
        poses.at(stamps[:1] - 1)


def test_box_centres_are_the_cuboids_moved_by_the_ego_pose(av2_logs, raw):
    keyframe = set(raw.keyframes)
    cuboids = {f"{c['track_uuid']}_{c['timestamp_ns']}": c for c in raw.cuboids}
    want = [k for k, c in cuboids.items() if c["timestamp_ns"] in keyframe]
    tokens = av2_logs.boxes.column("token").to_pylist()
    assert sorted(tokens) == sorted(want) and len(tokens) == 2464
    worst = 0.0
    for i, token in enumerate(tokens):
        c = cuboids[token]
        worst = max(worst, float(np.abs(av2_logs.box_xyz[i] - raw.centre(c)).max()))
        r, _ = raw.ego(c["timestamp_ns"])
        heading = r @ rotation_matrix(c["qw"], c["qx"], c["qy"], c["qz"])[:, 0]
        assert np.allclose(av2_logs.box_axis[i], heading, atol=1e-9)
        assert av2_logs.box_wlh[i].tolist() == [c["width_m"], c["length_m"], c["height_m"]]
        assert av2_logs.box_lidar_pts[i] == c["num_interior_pts"]
    assert worst <= 1e-6
    categories = av2_logs.boxes.column("category").to_pylist()
    assert categories == [AV2_CATEGORIES[cuboids[t]["category"]] for t in tokens]


def test_velocities_from_the_previous_annotation_of_the_track_only(av2_logs, raw):
    b = av2_logs.boxes
    tokens = b.column("token").to_pylist()
    row = {t: i for i, t in enumerate(tokens)}
    prev, nxt = b.column("prev").to_pylist(), b.column("next").to_pylist()
    instance = b.column("instance_token").to_pylist()
    stamp = [int(t.rsplit("_", 1)[1]) for t in tokens]
    for i, p in enumerate(prev):
        if not p:  # a track's first annotation: unknown, never zero
            assert np.isnan(av2_logs.box_vel[i]).all()
            continue
        j = row[p]
        assert instance[j] == instance[i] and stamp[j] < stamp[i] and nxt[j] == tokens[i]
        dt = (stamp[i] - stamp[j]) * 1e-9
        past = (av2_logs.box_xyz[i] - av2_logs.box_xyz[j]) / dt
        assert np.allclose(av2_logs.box_vel[i], past, atol=1e-9), tokens[i]
    assert sum(not p for p in prev) == len(set(instance)) == 143


def test_a_box_straight_ahead_lands_at_plus_y(av2_logs, raw):
    assert np.allclose(
        rotation_matrix(*av2_logs.lidar_q[0]), [[0, 1, 0], [-1, 0, 0], [0, 0, 1]], atol=1e-15
    )
    for row, t in enumerate(raw.keyframes):
        r, trans = raw.ego(t)
        frame = planning_frame(av2_logs, row)
        ahead, left = frame.points(np.array([r @ [10.0, 0, 0] + trans, r @ [0, 3.0, 0] + trans]))
        assert np.allclose(ahead, [0, 10 - PLANNING_TRANSLATION[0], -PLANNING_TRANSLATION[2]])
        assert np.allclose(left[:2], [-3, -PLANNING_TRANSLATION[0]])
    # a real cuboid ahead of the ego: near x = 0, at +y
    ahead = [c for c in raw.cuboids if c["timestamp_ns"] in raw.pose and c["tx_m"] > 5]
    c = min(ahead, key=lambda c: abs(c["ty_m"]))
    row = raw.keyframes.index(c["timestamp_ns"])
    xy = planning_frame(av2_logs, row).points(raw.centre(c)[None])[0]
    assert abs(xy[0] - -c["ty_m"]) < 1e-6 and xy[1] > 4 and abs(xy[0]) < 1


def test_category_table_lists_every_av2_category_once():
    tree = ast.parse(Path(av2_module.__file__).read_text())
    [table] = [
        node.value
        for node in ast.walk(tree)
        if isinstance(node, ast.AnnAssign) and getattr(node.target, "id", "") == "AV2_CATEGORIES"
    ]
    keys = [k.value for k in table.keys]
    assert sorted(keys) == sorted(AV2_SENSOR_CATEGORIES) and len(keys) == 30 == len(set(keys))
    assert set(AV2_CATEGORIES.values()) <= set(CATEGORY_GROUPS)
    groups = {k: CATEGORY_GROUPS[v] for k, v in AV2_CATEGORIES.items()}
    assert groups["REGULAR_VEHICLE"] == groups["BUS"] == groups["MOTORCYCLIST"] == "vehicle"
    assert groups["PEDESTRIAN"] == groups["WHEELED_RIDER"] == groups["DOG"] == "pedestrian"
    assert groups["BICYCLE"] == groups["BICYCLIST"] == "cyclist"
    assert groups["BOLLARD"] == groups["SIGN"] == groups["CONSTRUCTION_CONE"] == "static"


def test_the_sources_page_lists_the_category_table():
    page = (Path(__file__).resolve().parents[1] / "docs" / "sources.md").read_text()
    rows = [line.split("|")[1:4] for line in page.splitlines() if line.startswith("| ")]
    table = {a.strip(): (b.strip(), c.strip()) for a, b, c in rows if a.strip() in AV2_CATEGORIES}
    assert table == {k: (v, CATEGORY_GROUPS[v]) for k, v in AV2_CATEGORIES.items()}


def test_unknown_categories_and_non_finite_boxes_and_poses_are_skipped_and_counted(
    raw, av2_logs, tmp_path
):
    folder = _copy_log(raw, tmp_path)
    # the pose row of keyframe 3 is NaN: that keyframe's pose is interpolated between its
    # neighbours (100 Hz apart)
    poses = feather.read_table(folder / "city_SE3_egovehicle.feather")
    bad = pc.equal(poses.column("timestamp_ns"), raw.keyframes[3])
    qw = pc.if_else(bad, math.nan, poses.column("qw"))
    poses = poses.set_column(poses.column_names.index("qw"), "qw", qw)
    feather.write_feather(poses, folder / "city_SE3_egovehicle.feather")
    table = feather.read_table(folder / "annotations.feather")
    keyframe = pc.is_in(table.column("timestamp_ns"), pa.array(raw.keyframes))
    track = table.column("track_uuid")[0].as_py()
    saucer = pc.and_(pc.equal(table.column("track_uuid"), track), keyframe)
    category = pc.if_else(saucer, "FLYING_SAUCER", table.column("category"))
    nan_row = int(np.flatnonzero(keyframe.to_numpy(zero_copy_only=False) & ~saucer.to_numpy())[0])
    tx = table.column("tx_m").to_numpy().copy()
    tx[nan_row] = math.nan
    table = table.set_column(table.column_names.index("category"), "category", category)
    table = table.set_column(table.column_names.index("tx_m"), "tx_m", pa.array(tx))
    feather.write_feather(table, folder / "annotations.feather")
    summary = AV2Source(tmp_path).extract(tmp_path / "logs", progress=False)
    n_saucer = int(pc.sum(saucer).as_py())
    assert summary.skip_counts() == {
        "annotation:bad_pose": 1,
        "annotation:unknown_category": n_saucer,
        "pose:bad_pose": 1,
    }
    assert summary.counts["boxes"] == 2464 - n_saucer - 1 and n_saucer > 0
    logs = open_logs(tmp_path / "logs")
    assert logs.meta["skip_counts"] == summary.skip_counts()
    assert track not in set(logs.boxes.column("instance_token").to_pylist())
    moved = np.abs(logs.ego_t - av2_logs.ego_t).max(1)
    # the others move by the datum's change alone (a 32nd of keyframe 3's height change)
    assert 0 < moved[3] < 0.02 and np.delete(moved, 3).max() < 1e-6


def test_missing_files_and_maps_name_the_log(raw, tmp_path):
    folder = _copy_log(raw, tmp_path)
    shutil.rmtree(folder / "map")
    with pytest.raises(DatarootError, match=f"log {raw.log_id}: needs one map .*found none"):
        AV2Source(tmp_path).extract(tmp_path / "logs", progress=False)
    (folder / "annotations.feather").unlink()
    with pytest.raises(DatarootError) as err:
        AV2Source(tmp_path).extract(tmp_path / "logs", progress=False)
    assert f"log {raw.log_id}: {folder / 'annotations.feather'} missing" in str(err.value)
    with pytest.raises(DatarootError, match="sensor/train: no AV2 split folder"):
        AV2Source(tmp_path, "train").extract(tmp_path / "logs", progress=False)
    with pytest.raises(InputError, match="must be one of train, val, test"):
        AV2Source(tmp_path, "mini")


def test_two_extractions_are_byte_identical(av2_root, av2_logs_dir, tmp_path):
    assert (
        cli.main(
            [
                "extract",
                "--source",
                "av2",
                "--dataroot",
                str(av2_root),
                "--out",
                str(tmp_path / "a"),
            ]
            + ["--no-progress"]
        )
        == 0
    )
    files = sorted(p.relative_to(av2_logs_dir) for p in av2_logs_dir.rglob("*") if p.is_file())
    assert len(files) == 6  # 4 tables, 1 map, logs.json
    for rel in files:
        assert (tmp_path / "a" / rel).read_bytes() == (av2_logs_dir / rel).read_bytes(), rel


def test_extract_and_build_options(av2_root, tmp_path, capsys):
    assert set(ADAPTERS) == set(SOURCE_NAMES) == {"nuscenes", "av2"}
    assert ADAPTERS["av2"].default_version == av2_module.VERSION
    assert ADAPTERS["av2"].options("av2-sensor-val") == "--source av2 --split val"
    assert ADAPTERS["nuscenes"].options("v1.0-mini") == "--version v1.0-mini"
    common = ["--dataroot", str(av2_root), "--out", str(tmp_path / "logs")]
    for argv, message in (
        (["--source", "av2", "--version", "v1.0-mini"], "--version is for --source nuscenes"),
        ([], "--version is required with --source nuscenes"),
        (["--version", "v1.0-mini", "--split", "val"], "--split is for --source av2"),
    ):
        assert cli.main(["extract", *argv, *common]) == 1
        assert message in capsys.readouterr().err
    # the val log alone has no train split to fit a codebook on: the error says what to pass
    build = ["build", "--source", "av2", "--dataroot", str(av2_root), "--splits", "val"]
    build += ["--spec", str(SPECS / "mini.toml"), "--out", str(tmp_path), "--no-progress"]
    assert cli.main(build) == 1
    err = capsys.readouterr().err
    assert "no train split to fit the codebook on (its splits: val)" in err
    assert "--codebook FILE" in err
    # extracted first, into OUT/logs/<dataroot name>-<version>
    logs = tmp_path / "logs" / f"{av2_root.name}-av2-sensor"
    assert open_logs(logs).meta["source"] == "av2"
    request = dict(spec_path=SPECS / "mini.toml", dataroot=av2_root, out=str(tmp_path))
    with pytest.raises(CodebookError, match="pass --codebook FILE"):
        build_cache(
            BuildRequest(**request, version="av2-sensor-val", splits=("val",), source="av2")
        )
    with pytest.raises(InputError, match="BuildRequest.source must be one of nuscenes, av2"):
        BuildRequest(**request, version="v", source="waymo")


def _oracle(raw: RawLog) -> dict[str, shapely.Geometry | shapely.STRtree]:
    """The map of the JSON, built here: per polygon layer the prepared union of its polygons, per
    line layer an STRtree of its lines' segments (exact distances, each to a small envelope)."""

    def xy(points) -> np.ndarray:
        return np.array([[p["x"], p["y"]] for p in points])

    polygons: dict[str, list] = {layer: [] for layer in POLYGON_LAYERS}
    lines: dict[str, list] = {layer: [] for layer in LINE_LAYERS}
    areas = [shapely.Polygon(xy(a["area_boundary"])) for a in raw.map["drivable_areas"].values()]
    polygons["drivable_area"] = areas
    for lane in raw.map["lane_segments"].values():
        left, right = xy(lane["left_lane_boundary"]), xy(lane["right_lane_boundary"])
        polygons["lane"].append(shapely.Polygon(np.vstack([left, right[::-1]])))
        for side in ("left", "right"):
            mark = lane[f"{side}_lane_mark_type"]
            if mark != "NONE":
                layer = "road_divider" if "YELLOW" in mark else "lane_divider"
                lines[layer].append(xy(lane[f"{side}_lane_boundary"]))
    for crossing in raw.map["pedestrian_crossings"].values():
        ring = np.vstack([xy(crossing["edge1"]), xy(crossing["edge2"])[::-1]])
        polygons["ped_crossing"].append(shapely.Polygon(ring))
    edges = shapely.get_parts(shapely.union_all(areas).boundary)
    lines["road_edge"] = [np.asarray(e.coords)[:, :2] for e in edges]
    out: dict[str, shapely.Geometry | shapely.STRtree] = {}
    for layer, shapes in polygons.items():
        if shapes:
            out[layer] = shapely.union_all(shapes)
            shapely.prepare(out[layer])
    for layer, polylines in lines.items():
        if polylines:
            pairs = np.concatenate([np.stack([c[:-1], c[1:]], 1) for c in polylines])
            out[layer] = shapely.STRtree(shapely.linestrings(pairs))
    return out


def test_map_layers_of_every_sample_match_shapely_at_the_cell_centres(av2_logs, raw):
    grid = RasterGrid.from_spec(SPEC.grid)
    cx, cy = grid.centers()
    oracle = _oracle(raw)
    index = MapIndex(av2_logs.map_table(av2_logs.locations[0]))
    checked = 0
    for row in range(len(av2_logs.sample_tokens)):
        frame = planning_frame(av2_logs, row)
        raster = rasterize_map(index, frame, grid, SPEC)
        # cell centres on the ground (z = 0) back into the global frame
        a, b = frame.rotation[:2, :2], frame.translation[:2]
        gx, gy = np.linalg.solve(a, (np.stack([cx.ravel(), cy.ravel()]) - b[:, None]))
        for layer in MAP_LAYERS:
            exact = np.zeros(gx.shape, bool)
            if layer in POLYGON_LAYERS and layer in oracle:
                exact = shapely.contains_xy(oracle[layer], gx, gy)
            elif layer in oracle:  # within the line half width of a segment
                near = oracle[layer].query(
                    shapely.points(gx, gy), predicate="dwithin", distance=SPEC.map.line_half_width
                )
                exact[near[0]] = True
            ours = raster.layer(layer).ravel() > 0
            if not exact.any():
                assert not ours.any(), (layer, row)
                continue
            iou = (ours & exact).sum() / (ours | exact).sum()
            assert iou >= 0.99, (layer, row, iou)
            checked += 1
    assert checked >= 32 * 5
    assert set(oracle) == set(MAP_LAYERS) - {"walkway", "stop_line", "carpark_area"}


@pytest.mark.parametrize("split", [None, "val"])
def test_logs_of_another_extractor_version_name_the_av2_extract_command(
    av2_logs_dir, tmp_path, split
):
    copy = tmp_path / "logs"
    shutil.copytree(av2_logs_dir, copy)
    meta = json.loads((copy / "logs.json").read_text())
    version = "av2-sensor" + (f"-{split}" if split else "")
    stale = {**meta, "version": version, "extractor_version": EXTRACTOR_VERSION + 1}
    (copy / "logs.json").write_text(json.dumps(stale))
    with pytest.raises(LogsError) as err:
        open_logs(copy)
    want = f"riskprep extract --source av2 --dataroot {meta['dataroot']}" + (
        f" --split {split}" if split else ""
    )
    assert f"{want} --out {copy} " in str(err.value)


@pytest.mark.slow
def test_the_cache_reads_in_inspect_the_dataset_and_the_evaluator(av2_cache, raw, tmp_path):
    from riskprep.inspection import format_report, inspect_cache
    from riskprep.metrics import evaluate_predictions
    from riskworld_model.data import RiskCacheDataset

    report = inspect_cache(av2_cache)
    assert report["samples"] == 32 and report["source"]["version"] == "av2-sensor"
    assert report["source"]["name"] == "av2" and report["source"]["devkit_version"] is None
    source_line = format_report(report).splitlines()[2]
    assert source_line.startswith("source av2 ") and "devkit" not in source_line
    dataset = RiskCacheDataset(av2_cache, split="val")  # what the network reads
    assert len(dataset) == 32 and dataset[31]["token"] == f"{raw.log_id}_{raw.keyframes[31]}"
    dataset = RiskCacheDataset(av2_cache, fields=("ego_fut", "ego_fut_mask"))
    # the GT future of a sample: the nominal sensor's origin at the next keyframes, in the
    # current planning frame, from the poses read here
    origin = np.array(PLANNING_TRANSLATION)
    sensor = rotation_matrix(math.sqrt(0.5), 0, 0, -math.sqrt(0.5))
    for i in (0, 13, 25):
        item = dataset[i]
        r0, t0 = raw.ego(raw.keyframes[i])
        future = [raw.ego(t) for t in raw.keyframes[i + 1 : i + 7]]
        want = [sensor.T @ (r0.T @ (r @ origin + t - t0) - origin) for r, t in future]
        assert np.allclose(item["ego_fut"][:, :2], np.array(want)[:, :2], atol=1e-6)
        assert item["ego_fut_mask"].all()
    out = tmp_path / "pred"
    argv = ["baselines", "--cache", av2_cache, "--out", str(out), "--names", "gt,go_straight"]
    assert cli.main(argv) == 0
    gt = evaluate_predictions(av2_cache, out / "gt.parquet", "vad")
    assert gt["n_samples"] == gt["n_protocol"] == 26
    assert gt["L2"]["avg"] == 0 and gt["CR"]["avg"] == 0
    argv = ["eval-plan", "--cache", av2_cache, "--pred", str(out / "go_straight.parquet")]
    assert cli.main([*argv, "--json"]) == 0
    assert cli.main(["inspect", av2_cache]) == 0


@pytest.mark.slow
def test_render_of_an_av2_sample_draws_its_drivable_area(av2_logs_dir, tmp_path, monkeypatch):
    import riskprep.render

    drawn = {}
    original = riskprep.render.render_channels

    def spy(risk, layers, spec, out, title):
        drawn["layers"] = layers
        return original(risk, layers, spec, out, title)

    monkeypatch.setattr(riskprep.render, "render_channels", spy)
    png = tmp_path / "av2.png"
    argv = ["render", "--logs", str(av2_logs_dir), "--sample", "12", "--out", str(png)]
    assert cli.main([*argv, "--spec", str(SPECS / "mini.toml")]) == 0
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    layers = drawn["layers"]
    assert layers[MAP_LAYERS.index("drivable_area")].sum() > 0
    assert layers[MAP_LAYERS.index("lane")].sum() > 0


def _bench_parser():
    import argparse

    import bench_common

    p = argparse.ArgumentParser(prog="bench_build")
    bench_common.add_source_options(p, av2=True)
    return p


def test_bench_sources_include_the_av2_root(av2_root, tmp_path, capsys):
    import bench_common

    p = _bench_parser()
    args = p.parse_args(["--av2-root", str(av2_root), "--source", "av2"])
    assert bench_common.chosen_sources(p, args) == ("av2",)
    [(name, data)] = list(bench_common.data_sources(args, ("av2",), tmp_path))
    assert name == "av2" and isinstance(data, bench_common.AV2Data)
    assert data.fields == {
        "source": "av2",
        "dataroot": av2_root.resolve().name,
        "version": "av2-sensor",
    }
    assert open_logs(data.logs).meta["dataroot"] == str(av2_root.resolve())
    assert bench_common.extract_logs(data, reuse=True) == (None, 0.0)  # the logs are reused
    # without a root, both leaves it out after a skipped line; av2 alone is a usage error
    args = p.parse_args(["--source", "both"])
    args.av2_root = args.dataroot = None
    capsys.readouterr()
    assert bench_common.chosen_sources(p, args) == ("synthetic",)
    lines = [json.loads(t) for t in capsys.readouterr().out.splitlines()]
    assert {"bench": "bench_build", "source": "av2", "skipped": bench_common.AV2.missing} in lines
    args.source = "av2"
    with pytest.raises(SystemExit):
        bench_common.chosen_sources(p, args)


def test_bench_report_adds_the_av2_rows_after_the_table(tmp_path):
    import bench_report

    def build(**source) -> list[str]:
        line = {"workers": 2, "samples": 32, "samples_per_s": 71.9, "target_samples_per_s": 100}
        line |= {"work_units_samples_per_s": 89.2, "ms_per_sample": 22.4}
        size = {"bytes_per_sample": 89_447, "target_bytes_per_sample": 150_000}
        return [
            json.dumps({"bench": "build", **source, **line}),
            json.dumps({"bench": "cache_size", **source, **size}),
        ]

    av2 = {"source": "av2", "dataroot": "av2", "version": "av2-sensor"}
    real = {"source": "real", "dataroot": "nuscenes_mini_real", "version": "v1.0-mini"}
    machine = json.dumps({"bench": "machine", "cpu": "C", "logical_cpus": 2, "usable_cpus": 2})
    jsonl = tmp_path / "bench.jsonl"
    jsonl.write_text(
        "\n".join([machine, *build(source="synthetic"), *build(**real), *build(**av2)])
    )
    [run] = bench_report.read_runs([jsonl])
    # the AV2 logs are no full data source: its rows follow the table's, its missing figures are
    # the build ones only
    assert bench_report.table_sources([run]) == bench_report.expected_sources(run)
    assert [s.kind for s in bench_report.table_sources([run])] == ["synthetic", "real"]
    assert not [n for s, n in bench_report.missing(run) if s is not None and s.kind == "av2"]
    rows = bench_report.partial_rows([run])
    assert rows == [
        (
            "AV2 `av2` av2-sensor: cache build, 2 workers, logs -> zarr, 32 samples",
            "72 samples/s end to end (89 in the work units; 22 ms per sample on one worker)",
            ">= 100",
        ),
        ("AV2 `av2` av2-sensor: stored bytes per sample, default spec", "89 KB", "<= 150 KB"),
    ]
    text = bench_report.report([run], "CMD")
    assert text.endswith("\n".join(f"| {a} | {b} | {c} |" for a, b, c in rows))
    assert "reference Argoverse 2 sensor root `av2`" in " ".join(text.split())
