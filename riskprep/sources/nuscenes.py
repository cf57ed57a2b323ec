"""nuscenes-devkit adapter: a nuScenes dataroot -> canonical logs (riskprep.sources.base).

The devkit is loaded once, in this process only; later stages read the parquet tables.

Bad input, and what happens to it (every skip is counted in the summary and listed in logs.json):

=====================================  =============================================================
input                                   handling
=====================================  =============================================================
dataroot or version folder missing      error naming the folder
one of the 13 tables missing            error naming the file
map expansion file missing              error naming the file and the scenes at that location
scene whose sample chain is broken      scene skipped (``broken_sample_chain``: a next/prev token
                                        that does not resolve, a sample of another scene, or a chain
                                        length different from nbr_samples)
sample without LIDAR_TOP / ego pose /   scene skipped (``no_lidar_pose``), naming the sample
calibration, or with a non-finite pose
or a non-unit quaternion
zero/negative/NaN box size              annotation skipped (``bad_size``)
NaN/inf translation, or a rotation      annotation skipped (``bad_pose``)
that is not a unit quaternion
unknown category                        annotation skipped (``unknown_category``)
annotation prev/next that does not      annotation kept, velocity NaN (``broken_annotation_chain``)
resolve
camera keyframe without a usable        camera record skipped (``camera``: ``bad_camera_record``,
calibration or ego pose (non-finite,    naming the sample_data); a sample without CAM_* keyframes
non-unit quaternion, no intrinsic)      simply has no camera records (no skip)
map line with fewer than two nodes      line skipped (``map_line``: ``empty_line``)
=====================================  =============================================================
"""

from __future__ import annotations

import math
import resource
import time
from pathlib import Path
from typing import Any

import numpy as np
from tqdm import tqdm

from riskprep.cameras import CAMERAS
from riskprep.errors import DatarootError
from riskprep.sources.base import (
    CAMERAS_SCHEMA,
    CATEGORY_GROUPS,
    ExtractSummary,
    Skip,
    is_unit_quaternion,
    write_logs,
)
from riskprep.spec import LINE_LAYERS, POLYGON_LAYERS
from riskprep.versions import sources_digest

REQUIRED_TABLES = (
    "attribute",
    "calibrated_sensor",
    "category",
    "ego_pose",
    "instance",
    "log",
    "map",
    "sample",
    "sample_annotation",
    "sample_data",
    "scene",
    "sensor",
    "visibility",
)
"""The 13 JSON tables nuscenes-devkit 1.2.0 requires in ``<dataroot>/<version>/``."""

MAP_LOCATIONS = (
    "singapore-onenorth",
    "singapore-hollandvillage",
    "singapore-queenstown",
    "boston-seaport",
)

SPLIT_NAMES = {
    "mini": {"mini_train": "train", "mini_val": "val"},
    "trainval": {"train": "train", "val": "val"},
    "test": {"test": "test"},
}
"""devkit split (``create_splits_scenes``) -> canonical split, by version suffix."""


def check_dataroot(dataroot: Path, version: str) -> None:
    """Raise `DatarootError` naming the first missing folder or table."""
    folder = dataroot / version
    if not folder.is_dir():
        raise DatarootError(
            f"{folder}: version folder not found (dataroot {dataroot}, version {version})"
        )
    for table in REQUIRED_TABLES:
        path = folder / f"{table}.json"
        if not path.exists():
            raise DatarootError(f"{path}: required nuScenes table missing")


def version_splits(version: str) -> dict[str, str]:
    """Scene name -> canonical split of a version string (``v1.0-mini``, ``v1.0-trainval``, ...)."""
    from nuscenes.utils.splits import create_splits_scenes

    suffix = version.rsplit("-", 1)[-1]
    if suffix not in SPLIT_NAMES:
        raise DatarootError(f"version '{version}': suffix must be one of {sorted(SPLIT_NAMES)}")
    splits = create_splits_scenes(verbose=False)
    out: dict[str, str] = {}
    for devkit_name, canonical in SPLIT_NAMES[suffix].items():
        for scene in splits[devkit_name]:
            out[scene] = canonical
    return out


def _finite(values: Any) -> bool:
    return all(isinstance(v, (int, float)) and math.isfinite(v) for v in values)


class NuScenesSource:
    """Canonical logs from a nuScenes dataroot through nuscenes-devkit.

    Args:
        dataroot: folder holding ``<version>/`` and ``maps/``.
        version: e.g. ``v1.0-mini`` or ``v1.0-trainval``.
    """

    def __init__(self, dataroot: str | Path, version: str) -> None:
        self.dataroot = Path(dataroot)
        self.version = version

    def extract(self, out: Path, progress: bool = True) -> ExtractSummary:
        """Load the devkit once, convert every scene, write the canonical logs into ``out``."""
        import nuscenes
        from nuscenes.nuscenes import NuScenes

        t0 = time.perf_counter()
        check_dataroot(self.dataroot, self.version)
        split_of = version_splits(self.version)
        nusc = NuScenes(version=self.version, dataroot=str(self.dataroot), verbose=False)
        skips: list[Skip] = []
        scene_cols: dict[str, list[Any]] = {k: [] for k in _SCENE_COLS}
        sample_cols: dict[str, list[Any]] = {k: [] for k in _SAMPLE_COLS}
        box_cols: dict[str, list[Any]] = {k: [] for k in _BOX_COLS}
        camera_cols: dict[str, list[Any]] = {k: [] for k in CAMERAS_SCHEMA.names}
        visibility_level = {
            v["token"]: int(v["token"]) for v in nusc.visibility if v["token"].isdigit()
        }

        scenes = sorted(nusc.scene, key=lambda s: s["name"])
        locations_needed: dict[str, list[str]] = {}
        for scene in tqdm(scenes, desc="extract scenes", unit="scene", disable=not progress):
            location = nusc.get("log", scene["log_token"])["location"]
            split = split_of.get(scene["name"], "unassigned")
            chain = _sample_chain(nusc, scene, skips)
            if chain is None:
                continue
            poses = _sample_poses(nusc, chain, scene, skips)
            if poses is None:
                continue
            locations_needed.setdefault(location, []).append(scene["name"])
            for k, v in (
                ("token", scene["token"]),
                ("name", scene["name"]),
                ("description", scene.get("description", "")),
                ("log_token", scene["log_token"]),
                ("location", location),
                ("split", split),
                ("nbr_samples", len(chain)),
                ("first_sample_token", chain[0]["token"]),
                ("last_sample_token", chain[-1]["token"]),
            ):
                scene_cols[k].append(v)
            for index, (sample, pose) in enumerate(zip(chain, poses, strict=True)):
                row = {
                    "token": sample["token"],
                    "scene_token": scene["token"],
                    "scene_name": scene["name"],
                    "index": index,
                    "timestamp": int(sample["timestamp"]),
                    "prev": sample["prev"],
                    "next": sample["next"],
                    "location": location,
                    "split": split,
                    **pose,
                }
                for k in _SAMPLE_COLS:
                    sample_cols[k].append(row[k])
                for ann_token in sample["anns"]:
                    box = _box_row(nusc, ann_token, visibility_level, skips)
                    if box is not None:
                        for k in _BOX_COLS:
                            box_cols[k].append(box[k])
                for camera in _camera_rows(nusc, sample, skips):
                    for k, v in camera.items():
                        camera_cols[k].append(v)

        maps = {}
        for location in sorted(locations_needed):
            maps[location] = _map_columns(
                self.dataroot, location, locations_needed[location], skips
            )

        counts = {
            "scenes": len(scene_cols["token"]),
            "samples": len(sample_cols["token"]),
            "boxes": len(box_cols["token"]),
            "instances": len(set(box_cols["instance_token"])),
            "camera_images": len(camera_cols["token"]),
            "map_locations": len(maps),
            "map_records": sum(len(m["token"]) for m in maps.values()),
        }
        summary = ExtractSummary(counts=counts, skips=skips)
        meta = {
            "source": "nuscenes",
            "dataroot": str(self.dataroot.resolve()),
            "version": self.version,
            "devkit_version": _devkit_version(nuscenes),
            "extractor_sources": sources_digest("sources"),
            "counts": counts,
            "skip_counts": summary.skip_counts(),
            "skips": [s.__dict__ for s in skips],
        }
        tables = {
            "scenes": scene_cols,
            "samples": sample_cols,
            "boxes": box_cols,
            "cameras": camera_cols,
        }
        write_logs(out, tables, maps, meta)
        summary.seconds = time.perf_counter() - t0
        summary.peak_rss_mb = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0
        return summary


_SCENE_COLS = (
    "token",
    "name",
    "description",
    "log_token",
    "location",
    "split",
    "nbr_samples",
    "first_sample_token",
    "last_sample_token",
)
_SAMPLE_COLS = (
    "token",
    "scene_token",
    "scene_name",
    "index",
    "timestamp",
    "prev",
    "next",
    "location",
    "split",
    "lidar_token",
    "ego_translation",
    "ego_rotation",
    "lidar_translation",
    "lidar_rotation",
)
_BOX_COLS = (
    "token",
    "sample_token",
    "instance_token",
    "category",
    "group",
    "translation",
    "size",
    "rotation",
    "velocity",
    "num_lidar_pts",
    "num_radar_pts",
    "visibility",
    "prev",
    "next",
)


def _devkit_version(module: Any) -> str:
    from importlib.metadata import PackageNotFoundError, version

    try:
        return version("nuscenes-devkit")
    except PackageNotFoundError:
        return getattr(module, "__version__", "unknown")


def _lookup(nusc: Any, table: str, token: str) -> dict[str, Any] | None:
    try:
        return nusc.get(table, token)
    except KeyError:
        return None


def _sample_chain(
    nusc: Any, scene: dict[str, Any], skips: list[Skip]
) -> list[dict[str, Any]] | None:
    """The scene's samples in time order, or None (and a skip) if the prev/next chain is broken."""

    def broken(detail: str) -> None:
        skips.append(Skip("scene", scene["name"], "broken_sample_chain", detail))

    chain: list[dict[str, Any]] = []
    token = scene["first_sample_token"]
    prev = ""
    while token:
        sample = _lookup(nusc, "sample", token)
        if sample is None:
            broken(f"sample token {token} does not resolve")
            return None
        if sample["scene_token"] != scene["token"]:
            broken(f"sample {token} belongs to scene {sample['scene_token']}")
            return None
        if sample["prev"] != prev:
            broken(f"sample {token}: prev is {sample['prev']!r}, expected {prev!r}")
            return None
        chain.append(sample)
        if len(chain) > scene["nbr_samples"]:
            broken(f"chain longer than nbr_samples={scene['nbr_samples']}")
            return None
        prev, token = token, sample["next"]
    if len(chain) != scene["nbr_samples"] or chain[-1]["token"] != scene["last_sample_token"]:
        broken(
            f"chain of {len(chain)} samples ends at {chain[-1]['token'] if chain else '-'}, "
            f"scene says {scene['nbr_samples']} ending at {scene['last_sample_token']}"
        )
        return None
    return chain


def _sample_poses(
    nusc: Any, chain: list[dict[str, Any]], scene: dict[str, Any], skips: list[Skip]
) -> list[dict[str, Any]] | None:
    """Ego pose and LIDAR_TOP calibration per sample, or None (and a skip) if any is unusable."""
    poses = []
    for sample in chain:
        sd_token = sample.get("data", {}).get("LIDAR_TOP")
        sd = _lookup(nusc, "sample_data", sd_token) if sd_token else None
        pose = _lookup(nusc, "ego_pose", sd["ego_pose_token"]) if sd else None
        cal = _lookup(nusc, "calibrated_sensor", sd["calibrated_sensor_token"]) if sd else None
        ok = pose is not None and cal is not None
        if ok:
            values = [
                *pose["translation"],
                *pose["rotation"],
                *cal["translation"],
                *cal["rotation"],
            ]
            ok = (
                len(values) == 14
                and _finite(values)
                and is_unit_quaternion(pose["rotation"])
                and is_unit_quaternion(cal["rotation"])
            )
        if not ok:
            what = (
                "LIDAR_TOP sample_data"
                if sd is None
                else "a finite ego pose and calibration with unit quaternions"
            )
            skips.append(
                Skip(
                    "scene",
                    scene["name"],
                    "no_lidar_pose",
                    f"sample {sample['token']} has no {what}",
                )
            )
            return None
        poses.append(
            {
                "lidar_token": sd_token,
                "ego_translation": [float(v) for v in pose["translation"]],
                "ego_rotation": [float(v) for v in pose["rotation"]],
                "lidar_translation": [float(v) for v in cal["translation"]],
                "lidar_rotation": [float(v) for v in cal["rotation"]],
            }
        )
    return poses


def _box_row(
    nusc: Any, token: str, visibility_level: dict[str, int], skips: list[Skip]
) -> dict[str, Any] | None:
    ann = nusc.get("sample_annotation", token)
    size, trans, rot = ann["size"], ann["translation"], ann["rotation"]
    category = ann["category_name"]
    if len(size) != 3 or not _finite(size) or min(size) <= 0:
        skips.append(Skip("annotation", token, "bad_size", f"size {size}"))
        return None
    if len(trans) != 3 or not _finite(trans) or not is_unit_quaternion(rot):
        skips.append(Skip("annotation", token, "bad_pose", f"translation {trans} rotation {rot}"))
        return None
    group = CATEGORY_GROUPS.get(category)
    if group is None:
        skips.append(Skip("annotation", token, "unknown_category", category))
        return None
    links_ok = all(
        not t or _lookup(nusc, "sample_annotation", t) is not None
        for t in (ann["prev"], ann["next"])
    )
    if links_ok:
        velocity = [float(v) for v in nusc.box_velocity(token)]
    else:
        skips.append(
            Skip(
                "velocity",
                token,
                "broken_annotation_chain",
                f"prev {ann['prev']!r} next {ann['next']!r}",
            )
        )
        velocity = [math.nan] * 3
    return {
        "token": token,
        "sample_token": ann["sample_token"],
        "instance_token": ann["instance_token"],
        "category": category,
        "group": group,
        "translation": [float(v) for v in trans],
        "size": [float(v) for v in size],
        "rotation": [float(v) for v in rot],
        "velocity": velocity,
        "num_lidar_pts": int(ann.get("num_lidar_pts", 0)),
        "num_radar_pts": int(ann.get("num_radar_pts", 0)),
        "visibility": visibility_level.get(ann.get("visibility_token", ""), 0),
        "prev": ann["prev"] if links_ok else "",
        "next": ann["next"] if links_ok else "",
    }


def _camera_rows(nusc: Any, sample: dict[str, Any], skips: list[Skip]) -> list[dict[str, Any]]:
    """The CAMERAS_SCHEMA rows of a sample's CAM_* keyframes, in `CAMERAS` order; a record with
    an unusable calibration or ego pose is skipped and counted."""
    rows = []
    for channel in CAMERAS:
        sd_token = sample.get("data", {}).get(channel)
        if not sd_token:
            continue
        sd = _lookup(nusc, "sample_data", sd_token)
        pose = _lookup(nusc, "ego_pose", sd["ego_pose_token"]) if sd else None
        cal = _lookup(nusc, "calibrated_sensor", sd["calibrated_sensor_token"]) if sd else None
        k = np.asarray(cal.get("camera_intrinsic", []) if cal else [], dtype=np.float64)
        values = [*pose["translation"], *pose["rotation"]] if pose else []
        values += [*cal["translation"], *cal["rotation"]] if cal else []
        ok = (
            pose is not None
            and cal is not None
            and k.shape == (3, 3)
            and len(values) == 14
            and _finite([*values, *k.ravel().tolist()])
            and is_unit_quaternion(pose["rotation"])
            and is_unit_quaternion(cal["rotation"])
            and sd["width"] > 0
            and sd["height"] > 0
            and bool(sd["filename"])
        )
        if not ok:
            skips.append(
                Skip(
                    "camera",
                    sd_token,
                    "bad_camera_record",
                    f"{channel} of sample {sample['token']}: needs an ego pose, a calibration "
                    "with a 3x3 intrinsic and unit quaternions, a file name and a size",
                )
            )
            continue
        rows.append(
            {
                "token": sd_token,
                "sample_token": sample["token"],
                "channel": channel,
                "filename": sd["filename"],
                "timestamp": int(sd["timestamp"]),
                "width": int(sd["width"]),
                "height": int(sd["height"]),
                "intrinsic": k.ravel().tolist(),
                "translation": [float(v) for v in cal["translation"]],
                "rotation": [float(v) for v in cal["rotation"]],
                "ego_translation": [float(v) for v in pose["translation"]],
                "ego_rotation": [float(v) for v in pose["rotation"]],
            }
        )
    return rows


def _rings_of(polygon: Any) -> list[list[float]]:
    rings = [polygon.exterior, *polygon.interiors]
    return [np.asarray(r.coords, dtype=np.float64)[:, :2].reshape(-1).tolist() for r in rings]


def _map_columns(
    dataroot: Path, location: str, scenes: list[str], skips: list[Skip]
) -> dict[str, list[Any]]:
    """Polygons (with holes) and polylines of one location, plus road edges.

    Road edges are the boundary of the union of the drivable-area polygons (invalid polygons are
    repaired with shapely.make_valid for the union only), one line per boundary ring.
    """
    import shapely
    from nuscenes.map_expansion.map_api import NuScenesMap

    path = dataroot / "maps" / "expansion" / f"{location}.json"
    if location not in MAP_LOCATIONS:
        raise DatarootError(
            f"location '{location}' (scenes {', '.join(scenes)}) is not a nuScenes map"
        )
    if not path.exists():
        raise DatarootError(
            f"{path}: map expansion file missing (needed by scenes {', '.join(scenes)})"
        )
    nmap = NuScenesMap(dataroot=str(dataroot), map_name=location)
    cols: dict[str, list[Any]] = {"layer": [], "token": [], "rings": []}

    def add(layer: str, token: str, rings: list[list[float]]) -> None:
        cols["layer"].append(layer)
        cols["token"].append(token)
        cols["rings"].append(rings)

    drivable = []
    for layer in POLYGON_LAYERS:
        for record in getattr(nmap, layer):
            tokens = (
                record["polygon_tokens"] if layer == "drivable_area" else [record["polygon_token"]]
            )
            for ptoken in tokens:
                polygon = nmap.extract_polygon(ptoken)
                if polygon.is_empty:
                    skips.append(
                        Skip("map_polygon", f"{location}:{ptoken}", "empty_polygon", layer)
                    )
                    continue
                add(layer, ptoken, _rings_of(polygon))
                if layer == "drivable_area":
                    drivable.append(polygon if polygon.is_valid else shapely.make_valid(polygon))
    for layer in ("road_divider", "lane_divider"):
        for record in getattr(nmap, layer):
            line = nmap.extract_line(record["line_token"])
            if line.is_empty or len(line.coords) < 2:
                skips.append(Skip("map_line", f"{location}:{record['token']}", "empty_line", layer))
                continue
            add(layer, record["token"], [np.asarray(line.coords)[:, :2].reshape(-1).tolist()])
    if drivable:
        boundary = shapely.unary_union(drivable).boundary
        parts = getattr(boundary, "geoms", [boundary])
        for i, part in enumerate(parts):
            add(
                "road_edge", f"road_edge-{i}", [np.asarray(part.coords)[:, :2].reshape(-1).tolist()]
            )
    assert set(cols["layer"]) <= set(POLYGON_LAYERS) | set(LINE_LAYERS)
    return cols
