"""The canonical driving-log format: columnar tables every later stage reads without the devkit.

A source (`Source`) writes, once per dataset version, into a folder ``LOGS``::

    LOGS/scenes.parquet          one row per kept scene (SCENES_SCHEMA)
    LOGS/samples.parquet         one row per keyframe, scene by scene in time order (SAMPLES_SCHEMA)
    LOGS/boxes.parquet           one row per sample annotation, in sample order (BOXES_SCHEMA)
    LOGS/maps/<location>.parquet map geometry in global coordinates (MAP_SCHEMA)
    LOGS/logs.json               source, version, devkit version, counts, skips

`open_logs` reads them back into `CanonicalLogs`, which adds the numpy views the rasterizer and
the labeller use (row lookups, per-sample box slices, integer instance ids).

Conventions (nuScenes): global frame in metres; quaternions ``[w, x, y, z]``; box ``size`` is
``[width, length, height]`` with length along the box x axis; velocities in m/s in the global
frame, NaN where unknown (a single annotation, or a gap longer than the devkit allows).
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Protocol

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from riskprep.geometry import quat_to_matrix

LOGS_SCHEMA_VERSION = 1

GROUPS = ("vehicle", "pedestrian", "cyclist", "static")
"""Actor groups, in the order of their integer codes (0..3)."""

CATEGORY_GROUPS: dict[str, str] = {
    "vehicle.car": "vehicle",
    "vehicle.truck": "vehicle",
    "vehicle.bus.bendy": "vehicle",
    "vehicle.bus.rigid": "vehicle",
    "vehicle.construction": "vehicle",
    "vehicle.emergency.ambulance": "vehicle",
    "vehicle.emergency.police": "vehicle",
    "vehicle.trailer": "vehicle",
    "vehicle.motorcycle": "vehicle",
    "vehicle.bicycle": "cyclist",
    "human.pedestrian.adult": "pedestrian",
    "human.pedestrian.child": "pedestrian",
    "human.pedestrian.construction_worker": "pedestrian",
    "human.pedestrian.personal_mobility": "pedestrian",
    "human.pedestrian.police_officer": "pedestrian",
    "human.pedestrian.stroller": "pedestrian",
    "human.pedestrian.wheelchair": "pedestrian",
    "animal": "pedestrian",
    "movable_object.barrier": "static",
    "movable_object.trafficcone": "static",
    "movable_object.pushable_pullable": "static",
    "movable_object.debris": "static",
    "static_object.bicycle_rack": "static",
}
"""nuScenes category name -> actor group.

The paper's occupancy groups are vehicle, pedestrian and cyclist, and its VRUs are pedestrians
and bicycles; so ``vehicle.bicycle`` is the cyclist group while motorcycles move with traffic and
count as vehicles. Animals move unpredictably on foot and join the pedestrians. Movable and static
objects (barriers, cones, debris, pushables, bicycle racks) form the ``static`` group: they are
obstacles in the static-map channel, not actors. A category not listed here is skipped and counted.
"""

CATEGORIES = tuple(sorted(CATEGORY_GROUPS))
"""Category names in code order (sorted by name; never the position in a category table)."""

_f64_3 = pa.list_(pa.float64(), 3)
_f64_4 = pa.list_(pa.float64(), 4)

SCENES_SCHEMA = pa.schema(
    [
        ("token", pa.string()),
        ("name", pa.string()),
        ("description", pa.string()),
        ("log_token", pa.string()),
        ("location", pa.string()),
        ("split", pa.string()),  # train | val | test | unassigned
        ("nbr_samples", pa.int32()),
        ("first_sample_token", pa.string()),
        ("last_sample_token", pa.string()),
    ]
)

SAMPLES_SCHEMA = pa.schema(
    [
        ("token", pa.string()),
        ("scene_token", pa.string()),
        ("scene_name", pa.string()),
        ("index", pa.int32()),  # position in the scene, 0-based
        ("timestamp", pa.int64()),  # microseconds
        ("prev", pa.string()),
        ("next", pa.string()),
        ("location", pa.string()),
        ("split", pa.string()),
        ("lidar_token", pa.string()),  # the LIDAR_TOP keyframe sample_data
        ("ego_translation", _f64_3),  # ego pose of that sample_data, global frame
        ("ego_rotation", _f64_4),
        ("lidar_translation", _f64_3),  # calibrated_sensor: LIDAR_TOP -> ego
        ("lidar_rotation", _f64_4),
    ]
)

BOXES_SCHEMA = pa.schema(
    [
        ("token", pa.string()),
        ("sample_token", pa.string()),
        ("instance_token", pa.string()),
        ("category", pa.string()),
        ("group", pa.string()),
        ("translation", _f64_3),  # box centre, global frame
        ("size", _f64_3),  # width, length, height
        ("rotation", _f64_4),  # global frame, [w, x, y, z]
        ("velocity", _f64_3),  # devkit box_velocity, global frame; NaN = unknown
        ("num_lidar_pts", pa.int32()),
        ("num_radar_pts", pa.int32()),
        ("visibility", pa.int8()),  # 1..4 (v0-40 .. v80-100); 0 = not given
        ("prev", pa.string()),
        ("next", pa.string()),
    ]
)

MAP_SCHEMA = pa.schema(
    [
        ("layer", pa.string()),
        ("token", pa.string()),
        # Polygons: ring 0 is the exterior, further rings are holes. Lines: one ring, the polyline.
        # Each ring is flat [x0, y0, x1, y1, ...] in global metres.
        ("rings", pa.list_(pa.list_(pa.float64()))),
    ]
)

TABLES = {"scenes": SCENES_SCHEMA, "samples": SAMPLES_SCHEMA, "boxes": BOXES_SCHEMA}


class LogsError(RuntimeError):
    """Canonical logs are missing, from another schema version, or inconsistent."""


@dataclass(frozen=True)
class Skip:
    """One record left out (or degraded) during extraction, with the reason.

    Attributes:
        kind: what was affected: ``scene``, ``annotation``, ``velocity`` or ``map_line``.
        record: the token (or file) of the record at fault.
        reason: a short machine-readable reason, e.g. ``broken_sample_chain``.
        detail: human-readable detail.
    """

    kind: str
    record: str
    reason: str
    detail: str = ""


@dataclass
class ExtractSummary:
    """What an extraction wrote, for the console summary and ``logs.json``."""

    counts: dict[str, int]
    skips: list[Skip] = field(default_factory=list)
    seconds: float = 0.0
    peak_rss_mb: float = 0.0

    def skip_counts(self) -> dict[str, int]:
        out: dict[str, int] = {}
        for s in self.skips:
            key = f"{s.kind}:{s.reason}"
            out[key] = out.get(key, 0) + 1
        return dict(sorted(out.items()))

    def format(self) -> str:
        lines = ["rows: " + ", ".join(f"{k}={v}" for k, v in self.counts.items())]
        counts = self.skip_counts()
        lines.append("skips: " + (", ".join(f"{k}={v}" for k, v in counts.items()) or "none"))
        for s in self.skips[:20]:
            lines.append(f"  {s.kind} {s.record}: {s.reason} {s.detail}".rstrip())
        if len(self.skips) > 20:
            lines.append(f"  ... {len(self.skips) - 20} more in logs.json")
        lines.append(f"time: {self.seconds:.2f} s, peak RSS: {self.peak_rss_mb:.0f} MB")
        return "\n".join(lines)


class Source(Protocol):
    """A dataset adapter that writes canonical logs."""

    def extract(self, out: Path, progress: bool = True) -> ExtractSummary:
        """Write the canonical logs into ``out`` and return the summary."""
        ...


def write_logs(
    out: Path,
    tables: dict[str, dict[str, list[Any]]],
    maps: dict[str, dict[str, list[Any]]],
    meta: dict[str, Any],
) -> None:
    """Write tables (column dicts), per-location map tables and ``logs.json`` into ``out``.

    ``logs.json`` is written last, so a folder without it is an unfinished extraction.
    """
    out.mkdir(parents=True, exist_ok=True)
    (out / "maps").mkdir(exist_ok=True)
    stale = out / "logs.json"
    if stale.exists():
        stale.unlink()
    for name, schema in TABLES.items():
        pq.write_table(pa.Table.from_pydict(tables[name], schema=schema), out / f"{name}.parquet")
    for location, columns in sorted(maps.items()):
        table = pa.Table.from_pydict(columns, schema=MAP_SCHEMA)
        pq.write_table(table, out / "maps" / f"{location}.parquet")
    tmp = out / "logs.json.tmp"
    tmp.write_text(json.dumps({"schema_version": LOGS_SCHEMA_VERSION, **meta}, indent=2) + "\n")
    tmp.replace(out / "logs.json")


def _vec(table: pa.Table, name: str, width: int) -> np.ndarray:
    col = table.column(name).combine_chunks()
    if len(col) == 0:
        return np.zeros((0, width), dtype=np.float64)
    return col.values.to_numpy(zero_copy_only=False).reshape(-1, width).astype(np.float64)


def _str(table: pa.Table, name: str) -> np.ndarray:
    return np.asarray(table.column(name).to_pylist(), dtype=object)


class CanonicalLogs:
    """Canonical logs opened for reading, with numpy views.

    Attributes:
        root: the logs folder.
        meta: the content of ``logs.json``.
        scenes, samples, boxes: the pyarrow tables.
        sample_tokens: (N,) object array of sample tokens, table order.
        sample_scene: (N,) int32 scene row of each sample.
        sample_index: (N,) int32 position of the sample in its scene.
        timestamps: (N,) int64 microseconds.
        ego_t, ego_q: (N, 3) / (N, 4) float64 ego pose (global).
        lidar_t, lidar_q: (N, 3) / (N, 4) float64 LIDAR_TOP calibration (sensor -> ego).
        prev_row, next_row: (N,) int64 row of the previous / next keyframe in the scene, -1 if none.
        box_start, box_end: (N,) int64, boxes of sample i are rows box_start[i]:box_end[i].
        box_instance: (M,) int64 integer instance id (codes of instance_token).
        box_group: (M,) int8 group code, index into `GROUPS`.
        box_category: (M,) int16 category code, index into `CATEGORIES`.
        box_xyz, box_wlh, box_q, box_vel: (M, 3/3/4/3) float64 global-frame box columns.
        box_axis: (M, 3) float64 global direction of each box's length (heading) axis.
        box_lidar_pts: (M,) int32.
    """

    def __init__(self, root: Path) -> None:
        self.root = root
        meta_path = root / "logs.json"
        if not meta_path.exists():
            raise LogsError(f"{root}: no logs.json (missing or unfinished extraction)")
        self.meta = json.loads(meta_path.read_text())
        if self.meta.get("schema_version") != LOGS_SCHEMA_VERSION:
            raise LogsError(
                f"{meta_path}: logs schema version {self.meta.get('schema_version')} "
                f"!= {LOGS_SCHEMA_VERSION}; extract again"
            )
        tables = {}
        for name, schema in TABLES.items():
            path = root / f"{name}.parquet"
            if not path.exists():
                raise LogsError(f"{path}: missing canonical table")
            table = pq.read_table(path)
            if not table.schema.equals(schema):
                raise LogsError(f"{path}: schema differs from riskprep.sources.base.{name.upper()}")
            tables[name] = table
        self.scenes: pa.Table = tables["scenes"]
        self.samples: pa.Table = tables["samples"]
        self.boxes: pa.Table = tables["boxes"]
        self._maps: dict[str, pa.Table] = {}
        self._index_samples()
        self._index_boxes()

    def _index_samples(self) -> None:
        s = self.samples
        self.sample_tokens = _str(s, "token")
        self.sample_row = {t: i for i, t in enumerate(self.sample_tokens)}
        scene_tokens = _str(self.scenes, "token")
        scene_row = {t: i for i, t in enumerate(scene_tokens)}
        self.sample_scene = np.array([scene_row[t] for t in _str(s, "scene_token")], dtype=np.int32)
        self.sample_index = s.column("index").to_numpy().astype(np.int32)
        self.timestamps = s.column("timestamp").to_numpy().astype(np.int64)
        self.ego_t = _vec(s, "ego_translation", 3)
        self.ego_q = _vec(s, "ego_rotation", 4)
        self.lidar_t = _vec(s, "lidar_translation", 3)
        self.lidar_q = _vec(s, "lidar_rotation", 4)
        self.prev_row = np.array([self.sample_row.get(t, -1) for t in _str(s, "prev")], np.int64)
        self.next_row = np.array([self.sample_row.get(t, -1) for t in _str(s, "next")], np.int64)

    def _index_boxes(self) -> None:
        b = self.boxes
        n = len(self.sample_tokens)
        rows = np.array([self.sample_row[t] for t in _str(b, "sample_token")], dtype=np.int64)
        if len(rows) and np.any(np.diff(rows) < 0):
            raise LogsError(f"{self.root / 'boxes.parquet'}: boxes are not in sample order")
        self.box_start = np.searchsorted(rows, np.arange(n), side="left").astype(np.int64)
        self.box_end = np.searchsorted(rows, np.arange(n), side="right").astype(np.int64)
        codes = b.column("instance_token").combine_chunks().dictionary_encode()
        self.box_instance = codes.indices.to_numpy(zero_copy_only=False).astype(np.int64)
        group_code = {g: i for i, g in enumerate(GROUPS)}
        self.box_group = np.array([group_code[g] for g in _str(b, "group")], dtype=np.int8)
        category_code = {c: i for i, c in enumerate(CATEGORIES)}
        self.box_category = np.array([category_code[c] for c in _str(b, "category")], dtype=np.int16)
        self.box_xyz = _vec(b, "translation", 3)
        self.box_wlh = _vec(b, "size", 3)
        self.box_q = _vec(b, "rotation", 4)
        self.box_axis = quat_to_matrix(self.box_q)[..., 0] if len(self.box_q) else np.zeros((0, 3))
        self.box_vel = _vec(b, "velocity", 3)
        self.box_lidar_pts = b.column("num_lidar_pts").to_numpy().astype(np.int32)

    @property
    def locations(self) -> list[str]:
        """Locations with map geometry, sorted."""
        return sorted(p.stem for p in (self.root / "maps").glob("*.parquet"))

    def map_table(self, location: str) -> pa.Table:
        """The map geometry table (MAP_SCHEMA) of one location, read once and cached."""
        if location not in self._maps:
            path = self.root / "maps" / f"{location}.parquet"
            if not path.exists():
                raise LogsError(f"{path}: no map geometry for location '{location}'")
            self._maps[location] = pq.read_table(path)
        return self._maps[location]

    def sample_location(self, row: int) -> str:
        """Location of the sample at table row ``row``."""
        return self.samples.column("location")[row].as_py()



def open_logs(path: str | Path) -> CanonicalLogs:
    """Open a canonical logs folder written by a `Source` (e.g. ``riskprep extract``)."""
    return CanonicalLogs(Path(path))
