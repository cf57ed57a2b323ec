"""Argoverse 2 sensor logs -> canonical logs (riskprep.sources.base), read with pyarrow and json.

Layout: ``ROOT/sensor/<split>/<log_id>/`` with ``annotations.feather`` (cuboids at 10 Hz in the
ego frame of their timestamp), ``city_SE3_egovehicle.feather`` (ego -> city poses) and
``map/log_map_archive_<log_id>____<CITY>_city_<n>.json`` (the log's vector map, city frame). The
``av2`` package is not used.

- Scenes are logs: token, name and log token are the log id; the split is the folder's name
  (train, val, test); the location is ``<CITY>-<log_id>`` (e.g. ``PIT-adcf7d18-...``). Each log
  ships its own map excerpt, so each log is its own location: maps of two logs never mix in one
  map table (their crops and versions differ, and shared lane segments would repeat).
- Keyframes at 2 Hz (nuScenes' rate): the annotated timestamps of a log (the distinct
  ``timestamp_ns`` of ``annotations.feather``, sorted) from the first one on, every
  `KEYFRAME_STRIDE`-th (0, 5, 10, ...). Only the cuboids of keyframes are read. Sample tokens are
  ``<log_id>_<timestamp_ns>``, timestamps in microseconds (``timestamp_ns // 1000``).
- Ego pose of a keyframe: interpolated at its timestamp in ``city_SE3_egovehicle.feather``
  (translation linearly, rotation by slerp; a pose row at that very timestamp is taken as it is).
  The global frame is the city frame, its heights measured from the log's datum (``z_datum`` in
  logs.json: the mean ego height of its keyframes). The rasterizer draws the map on the plane
  z = 0 of the tilted planning frame, as nuScenes' maps and ego poses (z = 0) are: at city
  heights the ego's tilt would shift the map against the boxes (by up to 0.30 m on the test log,
  13 m up and tilted up to 1.3 deg; 2 mm with the datum).
- Boxes: a cuboid (ego frame of its timestamp) is moved into the city frame by the keyframe's ego
  pose: centre ``R_ego t + t_ego``, rotation ``q_ego q``. Size ``[width, length, height]``;
  ``num_lidar_pts`` = ``num_interior_pts``; visibility 0 (not given); no radar points. Annotation
  tokens ``<track_uuid>_<timestamp_ns>``, instance tokens the track uuid; prev / next link the
  track's annotations across keyframes (over gaps). Velocity from past keyframes only: the
  difference to the track's previous keyframe annotation over their time difference, NaN for a
  track's first annotation or a gap longer than `riskprep.states.MAX_TIME_DIFF` (the rule
  `riskprep.states` applies to every source's inputs; the nuScenes table stores the devkit's
  centred ``box_velocity`` instead, which no cache array reads).
- Categories: `AV2_CATEGORIES`, every AV2 sensor category -> a nuScenes category of
  `CATEGORY_GROUPS` (the canonical vocabulary, whose codes the caches store).
- Planning sensor: AV2's ego frame (x forward, y left, origin at the rear axle on the ground) has
  no LIDAR_TOP record here, so every sample carries the nominal sensor `PLANNING_TRANSLATION` /
  `PLANNING_ROTATION` as its ``lidar_translation`` / ``lidar_rotation``: nuScenes' LIDAR_TOP
  position on its rear-axle ego frame, turned by an exact -90 deg yaw so that, as for nuScenes,
  the planning frame (`riskprep.states.planning_frame`) has x right and y forward. The lidar token
  is the stand-in ``<sample token>_nominal_lidar``. No camera records (the cameras table is
  empty).
- Map layers per location (MAP_SCHEMA): ``drivable_area`` (the drivable-area polygons), ``lane``
  (each lane segment's polygon between its left and right boundary, intersection, bike and bus
  segments included), ``ped_crossing`` (edge1 then edge2 reversed), ``road_divider`` (boundaries
  with a yellow marking: `MARK_LAYERS`), ``lane_divider`` (the other marked boundaries: white,
  blue, UNKNOWN; NONE draws nothing), ``road_edge`` (the boundary of the union of the drivable
  areas). A boundary shared by two segments is written once per layer. AV2 has no walkways, stop
  lines or car parks: those layers stay empty and ``logs.json`` names them (``empty_layers``).

Bad input, and what happens to it (every skip is counted in the summary and listed in logs.json):

=====================================  =============================================================
input                                   handling
=====================================  =============================================================
no ``ROOT/sensor/<split>`` folder       error naming the folder (and the splits looked for)
a split folder without logs             error naming the folder
annotations or pose file missing        error naming the log and the file (AV2's test split ships
                                        no annotations: extract train or val)
a feather file unreadable, or without   error naming the log, the file (and the column)
one of the columns read
no ``map/log_map_archive_*.json`` (or   error naming the log (and the files)
more than one), or a name without the
city, or JSON without a map key
keyframe timestamp outside the ego      error naming the log, the timestamp and the pose range
poses, or no usable pose at all         (error naming the log and the file)
a log without any cuboid                scene skipped (``no_annotations``)
pose row with a non-finite value or a   row left out of the interpolation (``pose``: ``bad_pose``)
non-unit quaternion
zero/negative/NaN cuboid size           annotation skipped (``bad_size``)
NaN/inf centre, or a rotation that is   annotation skipped (``bad_pose``)
not a unit quaternion
unknown category                        annotation skipped (``unknown_category``)
a track's second cuboid at one          annotation skipped (``duplicated_annotation``)
timestamp
map polygon with < 3 or line with < 2   element skipped (``map_polygon`` / ``map_line``:
finite points                           ``bad_geometry``)
boundary of an unknown mark type        boundary skipped (``map_line``: ``unknown_mark_type``)
=====================================  =============================================================
"""

from __future__ import annotations

import json
import math
import re
import resource
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa
import pyarrow.feather as feather
import shapely
from tqdm import tqdm

from riskprep.errors import DatarootError, InputError
from riskprep.geometry import quat_to_matrix
from riskprep.sources.base import (
    BOXES_SCHEMA,
    CAMERAS_SCHEMA,
    CATEGORY_GROUPS,
    QUAT_TOL,
    SAMPLES_SCHEMA,
    SCENES_SCHEMA,
    ExtractSummary,
    Skip,
    write_logs,
)
from riskprep.spec import MAP_LAYERS
from riskprep.states import MAX_TIME_DIFF
from riskprep.versions import sources_digest

SPLITS = ("train", "val", "test")
"""AV2's split folders under ``ROOT/sensor/``, which are also the canonical splits."""

VERSION = "av2-sensor"
"""The logs' version string: ``av2-sensor`` (every split folder) or ``av2-sensor-<split>``."""

KEYFRAME_STRIDE = 5
"""Keyframes are every 5th annotated timestamp (10 Hz cuboids -> 2 Hz keyframes)."""

PLANNING_TRANSLATION = (0.943713, 0.0, 1.84023)
"""Nominal planning sensor -> ego (m): nuScenes' LIDAR_TOP on its rear-axle ego frame, so that the
4.084 x 1.85 m ego footprint 0.5 m ahead of it covers the same part of the car."""

PLANNING_ROTATION = (math.sqrt(0.5), 0.0, 0.0, -math.sqrt(0.5))
"""Nominal planning sensor -> ego rotation ``[w, x, y, z]``: an exact -90 deg yaw, so the sensor's
x is the ego's right and its y the ego's forward (nuScenes' LIDAR_TOP convention)."""

AV2_CATEGORIES: dict[str, str] = {
    "ANIMAL": "animal",
    "ARTICULATED_BUS": "vehicle.bus.bendy",
    "BICYCLE": "vehicle.bicycle",  # ridden or not, as nuScenes' bicycle
    "BICYCLIST": "vehicle.bicycle",  # the rider; AV2 boxes the bicycle apart
    "BOLLARD": "movable_object.barrier",  # a post placed to channel traffic
    "BOX_TRUCK": "vehicle.truck",
    "BUS": "vehicle.bus.rigid",
    "CONSTRUCTION_BARREL": "movable_object.barrier",  # a drum redirecting traffic at works
    "CONSTRUCTION_CONE": "movable_object.trafficcone",
    "DOG": "animal",
    "LARGE_VEHICLE": "vehicle.construction",  # fire trucks, RVs: nuScenes' large special vehicles
    "MESSAGE_BOARD_TRAILER": "movable_object.barrier",  # a parked trailer sign: an obstacle
    "MOBILE_PEDESTRIAN_CROSSING_SIGN": "movable_object.trafficcone",  # a portable in-road marker
    "MOTORCYCLE": "vehicle.motorcycle",
    "MOTORCYCLIST": "vehicle.motorcycle",  # the rider; moves with the motorcycle
    "OFFICIAL_SIGNALER": "human.pedestrian.police_officer",  # a person directing traffic
    "PEDESTRIAN": "human.pedestrian.adult",  # AV2 does not tell children apart
    "RAILED_VEHICLE": "vehicle.bus.bendy",  # trams and trains: long, articulated, fixed path
    "REGULAR_VEHICLE": "vehicle.car",
    "SCHOOL_BUS": "vehicle.bus.rigid",
    "SIGN": "movable_object.barrier",  # a fixed obstacle beside or on the road
    "STOP_SIGN": "movable_object.barrier",  # a fixed obstacle beside or on the road
    "STROLLER": "human.pedestrian.stroller",
    "TRAFFIC_LIGHT_TRAILER": "movable_object.barrier",  # a parked trailer signal: an obstacle
    "TRUCK": "vehicle.truck",
    "TRUCK_CAB": "vehicle.truck",  # a tractor unit without its trailer
    "VEHICULAR_TRAILER": "vehicle.trailer",
    "WHEELCHAIR": "human.pedestrian.wheelchair",
    "WHEELED_DEVICE": "human.pedestrian.personal_mobility",  # skateboards, scooters, segways
    "WHEELED_RIDER": "human.pedestrian.personal_mobility",  # the person riding one
}
"""Every AV2 sensor-dataset category (30) -> its nuScenes category (a key of `CATEGORY_GROUPS`).
Signs, trailers of signs and bollards are static obstacles (nuScenes annotates none of them)."""

MARK_LAYERS: dict[str, str | None] = {
    "DASH_SOLID_YELLOW": "road_divider",
    "DASHED_YELLOW": "road_divider",
    "DOUBLE_DASH_YELLOW": "road_divider",
    "DOUBLE_SOLID_YELLOW": "road_divider",
    "SOLID_DASH_YELLOW": "road_divider",
    "SOLID_YELLOW": "road_divider",
    "DASH_SOLID_WHITE": "lane_divider",
    "DASHED_WHITE": "lane_divider",
    "DOUBLE_DASH_WHITE": "lane_divider",
    "DOUBLE_SOLID_WHITE": "lane_divider",
    "SOLID_DASH_WHITE": "lane_divider",
    "SOLID_WHITE": "lane_divider",
    "SOLID_BLUE": "lane_divider",
    "UNKNOWN": "lane_divider",
    "NONE": None,
}
"""AV2 lane mark type -> the map layer its boundary is drawn in (None: not drawn).

Yellow markings separate opposing traffic (or mark a one-way road's left edge) in the US cities of
AV2, like nuScenes' road dividers between road segments of opposite direction; every other marking
(white, blue and UNKNOWN: the issue's "mark type not NONE") is a lane divider."""

ANNOTATION_COLUMNS = (
    "timestamp_ns",
    "track_uuid",
    "category",
    "length_m",
    "width_m",
    "height_m",
    "qw",
    "qx",
    "qy",
    "qz",
    "tx_m",
    "ty_m",
    "tz_m",
    "num_interior_pts",
)
POSE_COLUMNS = ("timestamp_ns", "qw", "qx", "qy", "qz", "tx_m", "ty_m", "tz_m")
MAP_KEYS = ("lane_segments", "drivable_areas", "pedestrian_crossings")
_MAP_NAME = re.compile(r"log_map_archive_.+____([A-Za-z]+)_city_\d+\.json")


def av2_version(split: str | None) -> str:
    """The logs' version string of a split selection (None: every split folder)."""
    return VERSION if split is None else f"{VERSION}-{split}"


def split_of_version(version: str) -> str | None:
    """The split a version string selects (`av2_version` backwards).

    Raises:
        InputError: for a string that is not ``av2-sensor`` or ``av2-sensor-<split>``.
    """
    choices = [av2_version(s) for s in (None, *SPLITS)]
    if version not in choices:
        raise InputError(f"AV2 version {version!r} must be one of {', '.join(choices)}")
    return None if version == VERSION else version.removeprefix(f"{VERSION}-")


@dataclass(frozen=True)
class LogFiles:
    """The files of one AV2 log (checked to exist)."""

    log_id: str
    split: str
    annotations: Path
    poses: Path
    map: Path
    city: str

    @property
    def location(self) -> str:
        return f"{self.city}-{self.log_id}"


def log_folders(root: Path, split: str | None) -> list[tuple[str, Path]]:
    """``(split, log folder)`` of every log, split by split in `SPLITS` order, logs by name.

    Raises:
        DatarootError: naming the folder that is missing or holds no log.
    """
    sensor = root / "sensor"
    splits = SPLITS if split is None else (split,)
    present = [s for s in splits if (sensor / s).is_dir()]
    if not present:
        raise DatarootError(
            f"{sensor / (split or '<split>')}: no AV2 split folder (looked for "
            f"{', '.join(splits)}; an AV2 sensor root holds sensor/<split>/<log_id>/)"
        )
    out = []
    for s in present:
        logs = sorted(p for p in (sensor / s).iterdir() if p.is_dir())
        if not logs:
            raise DatarootError(f"{sensor / s}: split folder holds no log folder")
        out += [(s, p) for p in logs]
    return out


def log_files(split: str, folder: Path) -> LogFiles:
    """The files of the log in ``folder``.

    Raises:
        DatarootError: naming the log and the missing file, or the map files at fault.
    """
    log_id = folder.name
    for name in ("annotations.feather", "city_SE3_egovehicle.feather"):
        if not (folder / name).is_file():
            hint = " (AV2's test split ships no annotations)" if split == "test" else ""
            raise DatarootError(f"log {log_id}: {folder / name} missing{hint}")
    maps = sorted((folder / "map").glob("log_map_archive_*.json"))
    if len(maps) != 1:
        found = ", ".join(p.name for p in maps) or "none"
        raise DatarootError(
            f"log {log_id}: needs one map {folder / 'map'}/log_map_archive_*.json, found {found}"
        )
    match = _MAP_NAME.fullmatch(maps[0].name)
    if match is None:
        raise DatarootError(
            f"log {log_id}: {maps[0]}: not an AV2 map name "
            "(log_map_archive_<log_id>____<CITY>_city_<n>.json)"
        )
    return LogFiles(
        log_id,
        split,
        folder / "annotations.feather",
        folder / "city_SE3_egovehicle.feather",
        maps[0],
        match.group(1),
    )


def _read_columns(path: Path, log_id: str, columns: tuple[str, ...]) -> dict[str, np.ndarray]:
    """The named columns of a feather file as numpy arrays (strings as object arrays)."""
    try:
        table = feather.read_table(path)
    except (pa.ArrowException, OSError) as exc:
        raise DatarootError(f"log {log_id}: {path}: not a readable feather file ({exc})") from exc
    missing = [c for c in columns if c not in table.column_names]
    if missing:
        raise DatarootError(f"log {log_id}: {path}: column(s) {', '.join(missing)} missing")
    return {c: table.column(c).to_numpy(zero_copy_only=False) for c in columns}


def _unit(q: np.ndarray) -> np.ndarray:
    """(n,) bool: finite quaternions of norm 1 within `QUAT_TOL`."""
    return np.abs(np.linalg.norm(q, axis=1) - 1.0) <= QUAT_TOL


def quat_multiply(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Hamilton products ``a b`` of quaternions ``[w, x, y, z]``: (n, 4) x (n, 4) -> (n, 4)."""
    aw, ax, ay, az = a.T
    bw, bx, by, bz = b.T
    return np.stack(
        [
            aw * bw - ax * bx - ay * by - az * bz,
            aw * bx + ax * bw + ay * bz - az * by,
            aw * by - ax * bz + ay * bw + az * bx,
            aw * bz + ax * by - ay * bx + az * bw,
        ],
        axis=1,
    )


def slerp(q0: np.ndarray, q1: np.ndarray, f: np.ndarray) -> np.ndarray:
    """Spherical interpolation between unit quaternions (n, 4) at fractions ``f`` (n,), along the
    shorter arc; ``f = 0`` gives ``q0`` exactly."""
    dot = np.einsum("ij,ij->i", q0, q1)
    q1 = np.where(dot[:, None] < 0, -q1, q1)
    dot = np.abs(dot)
    theta = np.arccos(np.clip(dot, -1.0, 1.0))
    near = theta < 1e-9  # equal rotations: the limit of the weights is (1 - f, f)
    sin = np.where(near, 1.0, np.sin(theta))
    w0 = np.where(near, 1.0 - f, np.sin((1.0 - f) * theta) / sin)
    w1 = np.where(near, f, np.sin(f * theta) / sin)
    out = w0[:, None] * q0 + w1[:, None] * q1
    return np.where((f == 0)[:, None], q0, out)


@dataclass(frozen=True)
class Poses:
    """The usable ego poses (ego -> city) of one log, in time order.

    Attributes:
        log_id: the log.
        timestamps: (n,) int64 nanoseconds, increasing.
        translation: (n, 3) metres.
        rotation: (n, 4) unit quaternions ``[w, x, y, z]``.
    """

    log_id: str
    timestamps: np.ndarray
    translation: np.ndarray
    rotation: np.ndarray

    def at(self, ts: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Translation (k, 3) and rotation (k, 4) at timestamps ``ts`` (k,) int64 ns: linear and
        slerp between the two poses around each, a pose row at that very timestamp as it is.

        Raises:
            DatarootError: naming the log when a timestamp is outside the poses' time range.
        """
        t = self.timestamps
        outside = (ts < t[0]) | (ts > t[-1])
        if outside.any():
            raise DatarootError(
                f"log {self.log_id}: keyframe timestamp {int(ts[outside][0])} ns is outside its "
                f"ego poses ({int(t[0])} .. {int(t[-1])} ns, city_SE3_egovehicle.feather)"
            )
        hi = np.searchsorted(t, ts, side="left")  # the first pose at or after ts
        exact = t[hi] == ts
        lo = np.where(exact, hi, hi - 1)
        span = np.where(exact, 1, t[hi] - t[lo])
        f = np.where(exact, 0.0, (ts - t[lo]) / span)  # integer differences: exact in float64
        trans = self.translation[lo] + f[:, None] * (self.translation[hi] - self.translation[lo])
        return trans, slerp(self.rotation[lo], self.rotation[hi], f)


def read_poses(path: Path, log_id: str, skips: list[Skip]) -> Poses:
    """The log's ego poses, time-sorted; rows with a non-finite value or a non-unit quaternion are
    left out and counted."""
    cols = _read_columns(path, log_id, POSE_COLUMNS)
    ts = cols["timestamp_ns"].astype(np.int64)
    trans = np.stack([cols[k] for k in ("tx_m", "ty_m", "tz_m")], 1).astype(np.float64)
    rot = np.stack([cols[k] for k in ("qw", "qx", "qy", "qz")], 1).astype(np.float64)
    good = np.isfinite(trans).all(1) & _unit(rot)
    if not good.any():
        raise DatarootError(f"log {log_id}: {path}: no finite ego pose")
    for i in np.flatnonzero(~good):
        skips.append(
            Skip(
                "pose",
                f"{log_id}_{ts[i]}",
                "bad_pose",
                f"translation {trans[i].tolist()} rotation {rot[i].tolist()}",
            )
        )
    order = np.argsort(ts[good], kind="stable")
    return Poses(log_id, ts[good][order], trans[good][order], rot[good][order])


@dataclass(frozen=True)
class Cuboids:
    """The kept keyframe cuboids of one log, in sample order (keyframe, then track uuid), in the
    global frame (the city frame, heights from the log's datum). Arrays (m,) unless noted."""

    keyframe: np.ndarray  # int64 index into the log's keyframes
    track: np.ndarray  # object, track uuid
    category: np.ndarray  # object, canonical category
    translation: np.ndarray  # (m, 3)
    size: np.ndarray  # (m, 3) width, length, height
    rotation: np.ndarray  # (m, 4)
    points: np.ndarray  # int64 num_interior_pts


def _cuboid_skips(
    cols: dict[str, np.ndarray], rows: np.ndarray, size: np.ndarray, skips: list[Skip]
) -> np.ndarray:
    """(len(rows),) bool of the rows kept: a bad size, a bad pose or an unknown category is
    skipped and counted (in that order of checks, as for nuScenes)."""
    trans = np.stack([cols[k][rows] for k in ("tx_m", "ty_m", "tz_m")], 1)
    rot = np.stack([cols[k][rows] for k in ("qw", "qx", "qy", "qz")], 1)
    bad_size = ~(np.isfinite(size).all(1) & (size > 0).all(1))
    bad_pose = ~bad_size & ~(np.isfinite(trans).all(1) & _unit(rot))
    unknown = ~bad_size & ~bad_pose & ~np.isin(cols["category"][rows], list(AV2_CATEGORIES))
    for i in np.flatnonzero(bad_size | bad_pose | unknown):
        token = f"{cols['track_uuid'][rows[i]]}_{cols['timestamp_ns'][rows[i]]}"
        if bad_size[i]:
            skips.append(Skip("annotation", token, "bad_size", f"size {size[i].tolist()}"))
        elif bad_pose[i]:
            detail = f"translation {trans[i].tolist()} rotation {rot[i].tolist()}"
            skips.append(Skip("annotation", token, "bad_pose", detail))
        else:
            skips.append(
                Skip("annotation", token, "unknown_category", str(cols["category"][rows[i]]))
            )
    return ~(bad_size | bad_pose | unknown)


def read_cuboids(
    cols: dict[str, np.ndarray],
    keyframes: np.ndarray,
    poses: tuple[np.ndarray, np.ndarray],
    skips: list[Skip],
) -> Cuboids:
    """The valid cuboids of the annotation columns ``cols`` at ``keyframes`` (int64 ns), moved into
    the global frame by the keyframes' ego ``poses`` (translations, rotations)."""
    ts = cols["timestamp_ns"].astype(np.int64)
    rows = np.flatnonzero(np.isin(ts, keyframes))
    size = np.stack([cols[k][rows] for k in ("width_m", "length_m", "height_m")], 1)
    keep = _cuboid_skips(cols, rows, size.astype(np.float64), skips)
    rows, size = rows[keep], size[keep]
    track = cols["track_uuid"][rows].astype(str)
    keyframe = np.searchsorted(keyframes, ts[rows])
    _, track_code = np.unique(track, return_inverse=True)
    order = np.lexsort((np.arange(len(rows)), track_code, keyframe))
    repeated = np.r_[
        False,
        (keyframe[order][1:] == keyframe[order][:-1])
        & (track_code[order][1:] == track_code[order][:-1]),
    ]
    for i in order[repeated]:
        token = f"{track[i]}_{ts[rows[i]]}"
        skips.append(Skip("annotation", token, "duplicated_annotation", "a second cuboid"))
    order = order[~repeated]
    rows, size, track, keyframe = rows[order], size[order], track[order], keyframe[order]
    local = np.stack([cols[k][rows] for k in ("tx_m", "ty_m", "tz_m")], 1).astype(np.float64)
    q = np.stack([cols[k][rows] for k in ("qw", "qx", "qy", "qz")], 1).astype(np.float64)
    ego_t, ego_q = poses[0][keyframe], poses[1][keyframe]
    centre = np.einsum("nij,nj->ni", quat_to_matrix(ego_q), local) + ego_t
    return Cuboids(
        keyframe=keyframe.astype(np.int64),
        track=track.astype(object),
        category=np.array([AV2_CATEGORIES[c] for c in cols["category"][rows]], dtype=object),
        translation=centre,
        size=size.astype(np.float64),
        rotation=quat_multiply(ego_q, q),
        points=cols["num_interior_pts"][rows].astype(np.int64),
    )


def track_links(cuboids: Cuboids) -> tuple[np.ndarray, np.ndarray]:
    """(m,) row of each cuboid's previous and next annotation of its track (-1: none)."""
    m = len(cuboids.keyframe)
    _, track = np.unique(cuboids.track.astype(str), return_inverse=True)
    order = np.lexsort((cuboids.keyframe, track))
    same = np.r_[False, track[order][1:] == track[order][:-1]]
    prev, nxt = np.full(m, -1), np.full(m, -1)
    prev[order[same]] = order[np.flatnonzero(same) - 1]
    nxt[order[np.flatnonzero(same) - 1]] = order[same]
    return prev, nxt


def past_velocity(cuboids: Cuboids, prev: np.ndarray, keyframe_ns: np.ndarray) -> np.ndarray:
    """(m, 3) city-frame velocity from each cuboid's previous annotation of its track, NaN for the
    first or after a gap longer than `MAX_TIME_DIFF`."""
    has = prev >= 0
    dt = np.zeros(len(prev))
    dt[has] = (keyframe_ns[cuboids.keyframe[has]] - keyframe_ns[cuboids.keyframe[prev[has]]]) * 1e-9
    ok = has & (dt > 0) & (dt <= MAX_TIME_DIFF)
    vel = np.full((len(prev), 3), np.nan)
    vel[ok] = (cuboids.translation[ok] - cuboids.translation[prev[ok]]) / dt[ok, None]
    return vel


def keyframe_times(timestamps: np.ndarray) -> np.ndarray:
    """(k,) int64 ns: every `KEYFRAME_STRIDE`-th distinct annotated timestamp from the first."""
    return np.unique(timestamps.astype(np.int64))[::KEYFRAME_STRIDE]


def _points(raw: Any) -> np.ndarray:
    """(n, 2) float64 x, y of a list of ``{"x", "y", "z"}`` points ((0, 2) where unreadable)."""
    try:
        pts = [[float(p["x"]), float(p["y"])] for p in raw]
    except (TypeError, KeyError, ValueError):
        pts = []
    return np.array(pts, dtype=np.float64).reshape(-1, 2)


def _usable(pts: np.ndarray, least: int) -> bool:
    return len(pts) >= least and bool(np.isfinite(pts).all())


def _closed(pts: np.ndarray) -> list[float]:
    """A ring as flat ``[x0, y0, ...]``, its first vertex repeated at the end."""
    return np.vstack([pts, pts[:1]]).ravel().tolist()


class _MapRows:
    """MAP_SCHEMA columns of one location, with its skips."""

    def __init__(self, location: str, skips: list[Skip]) -> None:
        self.location, self.skips = location, skips
        self.cols: dict[str, list[Any]] = {"layer": [], "token": [], "rings": []}
        self.seen: set[tuple[str, bytes]] = set()

    def polygon(self, layer: str, token: str, pts: np.ndarray) -> np.ndarray | None:
        if not _usable(pts, 3):
            self.skips.append(
                Skip("map_polygon", f"{self.location}:{token}", "bad_geometry", layer)
            )
            return None
        self._add(layer, token, _closed(pts))
        return pts

    def line(self, layer: str, token: str, pts: np.ndarray) -> None:
        """A polyline, once per layer however many segments share it (either direction)."""
        if not _usable(pts, 2):
            self.skips.append(Skip("map_line", f"{self.location}:{token}", "bad_geometry", layer))
            return
        key = (layer, min(pts.tobytes(), pts[::-1].tobytes()))
        if key not in self.seen:
            self.seen.add(key)
            self._add(layer, token, pts.ravel().tolist())

    def _add(self, layer: str, token: str, ring: list[float]) -> None:
        self.cols["layer"].append(layer)
        self.cols["token"].append(token)
        self.cols["rings"].append([ring])


def _boundary(rows: _MapRows, lane_id: str, side: str, segment: dict[str, Any]) -> None:
    mark = segment.get(f"{side}_lane_mark_type")
    token = f"lane-{lane_id}-{side}"
    if mark not in MARK_LAYERS:
        rows.skips.append(
            Skip("map_line", f"{rows.location}:{token}", "unknown_mark_type", str(mark))
        )
    elif MARK_LAYERS[mark] is not None:
        rows.line(MARK_LAYERS[mark], token, _points(segment.get(f"{side}_lane_boundary", [])))


def road_edges(polygons: list[np.ndarray]) -> list[np.ndarray]:
    """The boundary of the union of ``polygons`` (repaired with shapely.make_valid) as (n, 2)
    polylines, one per boundary ring or piece."""
    shapes = [shapely.make_valid(shapely.Polygon(p)) for p in polygons]
    parts = shapely.get_parts(shapely.unary_union(shapes).boundary)
    return [np.asarray(part.coords, dtype=np.float64)[:, :2] for part in parts]


def map_columns(files: LogFiles, skips: list[Skip]) -> dict[str, list[Any]]:
    """The MAP_SCHEMA rows of one log's map (its location): see the module docstring."""
    try:
        data = json.loads(files.map.read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise DatarootError(f"log {files.log_id}: {files.map}: not readable JSON ({exc})") from exc
    missing = [k for k in MAP_KEYS if not isinstance(data.get(k), dict)]
    if missing:
        raise DatarootError(f"log {files.log_id}: {files.map}: no {', '.join(missing)}")
    rows = _MapRows(files.location, skips)
    drivable = []
    for area_id, area in data["drivable_areas"].items():
        kept = rows.polygon(
            "drivable_area", f"drivable-{area_id}", _points(area.get("area_boundary", []))
        )
        if kept is not None:
            drivable.append(kept)
    for lane_id, segment in data["lane_segments"].items():
        left = _points(segment.get("left_lane_boundary", []))
        right = _points(segment.get("right_lane_boundary", []))
        rows.polygon("lane", f"lane-{lane_id}", np.vstack([left, right[::-1]]))
        for side in ("left", "right"):
            _boundary(rows, lane_id, side, segment)
    for crossing_id, crossing in data["pedestrian_crossings"].items():
        edges = _points(crossing.get("edge1", [])), _points(crossing.get("edge2", []))
        rows.polygon(
            "ped_crossing", f"crossing-{crossing_id}", np.vstack([edges[0], edges[1][::-1]])
        )
    for i, edge in enumerate(road_edges(drivable) if drivable else []):
        rows.line("road_edge", f"road_edge-{i}", edge)
    return rows.cols


@dataclass(frozen=True)
class _LogTables:
    """The canonical rows of one log: column name -> values, per table."""

    scene: dict[str, Any]
    samples: dict[str, list[Any]]
    boxes: dict[str, list[Any]]
    datum: float  # the city height (m) that is z = 0 of the log's global frame


def _sample_columns(files: LogFiles, keyframes: np.ndarray, poses) -> dict[str, list[Any]]:
    tokens = [f"{files.log_id}_{int(t)}" for t in keyframes]
    n = len(tokens)
    return {
        "token": tokens,
        "scene_token": [files.log_id] * n,
        "scene_name": [files.log_id] * n,
        "index": list(range(n)),
        "timestamp": [int(t) // 1000 for t in keyframes],
        "prev": ["", *tokens[:-1]],
        "next": [*tokens[1:], ""],
        "location": [files.location] * n,
        "split": [files.split] * n,
        "lidar_token": [f"{t}_nominal_lidar" for t in tokens],
        "ego_translation": poses[0].tolist(),
        "ego_rotation": poses[1].tolist(),
        "lidar_translation": [list(PLANNING_TRANSLATION)] * n,
        "lidar_rotation": [list(PLANNING_ROTATION)] * n,
    }


def _box_columns(files: LogFiles, cuboids: Cuboids, keyframes: np.ndarray) -> dict[str, list[Any]]:
    tokens = [
        f"{t}_{int(keyframes[k])}" for t, k in zip(cuboids.track, cuboids.keyframe, strict=True)
    ]
    prev, nxt = track_links(cuboids)
    m = len(tokens)
    return {
        "token": tokens,
        "sample_token": [f"{files.log_id}_{int(keyframes[k])}" for k in cuboids.keyframe],
        "instance_token": cuboids.track.tolist(),
        "category": cuboids.category.tolist(),
        "group": [CATEGORY_GROUPS[c] for c in cuboids.category],
        "translation": cuboids.translation.tolist(),
        "size": cuboids.size.tolist(),
        "rotation": cuboids.rotation.tolist(),
        "velocity": past_velocity(cuboids, prev, keyframes).tolist(),
        "num_lidar_pts": cuboids.points.tolist(),
        "num_radar_pts": [0] * m,
        "visibility": [0] * m,
        "prev": [tokens[i] if i >= 0 else "" for i in prev],
        "next": [tokens[i] if i >= 0 else "" for i in nxt],
    }


def extract_log(files: LogFiles, skips: list[Skip]) -> _LogTables | None:
    """The canonical rows of one log, or None (and a skip) for a log without any cuboid."""
    cols = _read_columns(files.annotations, files.log_id, ANNOTATION_COLUMNS)
    keyframes = keyframe_times(cols["timestamp_ns"])
    if len(keyframes) == 0:
        skips.append(Skip("scene", files.log_id, "no_annotations", str(files.annotations)))
        return None
    trans, rot = read_poses(files.poses, files.log_id, skips).at(keyframes)
    datum = float(np.mean(trans[:, 2]))
    poses = (trans - np.array([0.0, 0.0, datum]), rot)
    cuboids = read_cuboids(cols, keyframes, poses, skips)
    samples = _sample_columns(files, keyframes, poses)
    scene = {
        "token": files.log_id,
        "name": files.log_id,
        "description": f"Argoverse 2 sensor log, city {files.city}",
        "log_token": files.log_id,
        "location": files.location,
        "split": files.split,
        "nbr_samples": len(keyframes),
        "first_sample_token": samples["token"][0],
        "last_sample_token": samples["token"][-1],
    }
    return _LogTables(scene, samples, _box_columns(files, cuboids, keyframes), datum)


class AV2Source:
    """Canonical logs from an Argoverse 2 sensor root (see the module docstring).

    Args:
        root: folder holding ``sensor/<split>/<log_id>/``.
        split: one of `SPLITS`, or None for every split folder present.
    """

    def __init__(self, root: str | Path, split: str | None = None) -> None:
        if split is not None and split not in SPLITS:
            raise InputError(f"AV2 split {split!r} must be one of {', '.join(SPLITS)}")
        self.root = Path(root)
        self.split = split

    @classmethod
    def from_version(cls, root: str | Path, version: str) -> AV2Source:
        """The source of a version string (`av2_version`), as the build names logs."""
        return cls(root, split_of_version(version))

    def extract(self, out: Path, progress: bool = True) -> ExtractSummary:
        """Convert every log, write the canonical logs into ``out``."""
        t0 = time.perf_counter()
        folders = log_folders(self.root, self.split)
        files = [log_files(split, folder) for split, folder in folders]  # fail before any work
        skips: list[Skip] = []
        tables: dict[str, dict[str, list[Any]]] = {
            name: {k: [] for k in schema.names}
            for name, schema in (
                ("scenes", SCENES_SCHEMA),
                ("samples", SAMPLES_SCHEMA),
                ("boxes", BOXES_SCHEMA),
                ("cameras", CAMERAS_SCHEMA),
            )
        }
        maps, datums = {}, {}
        for log in tqdm(files, desc="extract logs", unit="log", disable=not progress):
            rows = extract_log(log, skips)
            if rows is None:
                continue
            for k, v in rows.scene.items():
                tables["scenes"][k].append(v)
            for name, cols in (("samples", rows.samples), ("boxes", rows.boxes)):
                for k, v in cols.items():
                    tables[name][k] += v
            maps[log.location] = map_columns(log, skips)
            datums[log.log_id] = rows.datum
        summary = ExtractSummary(counts=_counts(tables, maps), skips=skips)
        layers = {layer for cols in maps.values() for layer in cols["layer"]}
        meta = {
            "source": "av2",
            "dataroot": str(self.root.resolve()),
            "version": av2_version(self.split),
            "extractor_sources": sources_digest("sources"),
            "counts": summary.counts,
            "empty_layers": [layer for layer in MAP_LAYERS if layer not in layers],
            "z_datum": datums,
            "skip_counts": summary.skip_counts(),
            "skips": [s.__dict__ for s in skips],
        }
        write_logs(out, tables, maps, meta)
        summary.seconds = time.perf_counter() - t0
        summary.peak_rss_mb = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0
        return summary


def _counts(tables: dict[str, dict[str, list[Any]]], maps: dict[str, Any]) -> dict[str, int]:
    return {
        "scenes": len(tables["scenes"]["token"]),
        "samples": len(tables["samples"]["token"]),
        "boxes": len(tables["boxes"]["token"]),
        "instances": len(set(tables["boxes"]["instance_token"])),
        "camera_images": 0,
        "map_locations": len(maps),
        "map_records": sum(len(m["token"]) for m in maps.values()),
    }
