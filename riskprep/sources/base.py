"""The canonical driving-log format: columnar tables every later stage reads without the devkit.

A source (`Source`) writes, once per dataset version, into a folder ``LOGS``::

    LOGS/scenes.parquet          one row per kept scene (SCENES_SCHEMA)
    LOGS/samples.parquet         one row per keyframe, scene by scene in time order (SAMPLES_SCHEMA)
    LOGS/boxes.parquet           one row per sample annotation, in sample order (BOXES_SCHEMA)
    LOGS/cameras.parquet         one row per camera keyframe image of a sample, in sample order
                                 and `riskprep.cameras.CAMERAS` order (CAMERAS_SCHEMA; empty
                                 for a dataroot without camera sample_data)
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
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Protocol

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc
import pyarrow.parquet as pq

from riskprep.cameras import CAMERAS
from riskprep.errors import LogsError, UnknownSampleError
from riskprep.geometry import quat_to_matrix
from riskprep.parquet import read_rows, read_table
from riskprep.versions import EXTRACTOR_VERSION, LOGS_SCHEMA_VERSION

GROUPS = ("vehicle", "pedestrian", "cyclist", "static")
"""Actor groups, in the order of their integer codes (0..3)."""

VEHICLE, PEDESTRIAN, CYCLIST, STATIC = (
    GROUPS.index(g) for g in ("vehicle", "pedestrian", "cyclist", "static")
)
DYNAMIC = (VEHICLE, PEDESTRIAN, CYCLIST)


def in_groups(group: np.ndarray, groups: tuple[int, ...]) -> np.ndarray:
    """Boolean mask of the group codes in ``groups`` (a lookup table: np.isin is slow on small
    arrays)."""
    table = np.zeros(len(GROUPS), dtype=bool)
    table[list(groups)] = True
    return table[group]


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

CAMERAS_SCHEMA = pa.schema(
    [
        ("token", pa.string()),  # the camera's keyframe sample_data
        ("sample_token", pa.string()),
        ("channel", pa.string()),  # one of riskprep.cameras.CAMERAS
        ("filename", pa.string()),  # relative to the dataroot
        ("timestamp", pa.int64()),  # the camera's own time, microseconds
        ("width", pa.int32()),
        ("height", pa.int32()),
        ("intrinsic", pa.list_(pa.float64(), 9)),  # row-major 3 x 3 pinhole matrix
        ("translation", _f64_3),  # calibrated_sensor: camera -> ego
        ("rotation", _f64_4),
        ("ego_translation", _f64_3),  # ego pose at the camera's timestamp, global frame
        ("ego_rotation", _f64_4),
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

TABLES = {
    "scenes": SCENES_SCHEMA,
    "samples": SAMPLES_SCHEMA,
    "boxes": BOXES_SCHEMA,
    "cameras": CAMERAS_SCHEMA,
}

ROW_GROUP_ROWS = 8192
"""Rows per parquet row group of the canonical tables, so that a `LogsWindow` decodes little more
than its own rows (logs written before this was set hold one row group per table: a window of
those decodes the whole table, with the same result)."""

QUAT_TOL = 1e-6
"""Largest accepted ``| |q| - 1 |`` of a stored quaternion (nuScenes stores them to ~1e-16)."""


@dataclass(frozen=True)
class Skip:
    """One record left out (or degraded) during extraction, with the reason.

    Attributes:
        kind: what was affected: ``scene``, ``annotation``, ``velocity``, ``camera`` or
            ``map_line``.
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

    Raises:
        LogsError: naming the folder when a write fails (disk full, read-only, not a folder).
    """
    try:
        out.mkdir(parents=True, exist_ok=True)
        (out / "maps").mkdir(exist_ok=True)
        stale = out / "logs.json"
        if stale.exists():
            stale.unlink()
        for name, schema in TABLES.items():
            pq.write_table(
                pa.Table.from_pydict(tables[name], schema=schema),
                out / f"{name}.parquet",
                row_group_size=ROW_GROUP_ROWS,
            )
        for location, columns in sorted(maps.items()):
            table = pa.Table.from_pydict(columns, schema=MAP_SCHEMA)
            pq.write_table(table, out / "maps" / f"{location}.parquet")
        tmp = out / "logs.json.tmp"
        tmp.write_text(
            json.dumps(
                {
                    "schema_version": LOGS_SCHEMA_VERSION,
                    "extractor_version": EXTRACTOR_VERSION,
                    **meta,
                },
                indent=2,
            )
            + "\n"
        )
        tmp.replace(out / "logs.json")
    except OSError as exc:
        where = f" ({exc.filename})" if exc.filename else ""
        raise LogsError(
            f"{out}: could not write the canonical logs{where}: {exc.strerror or exc}; "
            "the folder holds no finished logs"
        ) from exc


def _extract_command(meta: dict[str, Any], root: Path) -> str:
    """The ``riskprep extract`` command that rewrites the logs ``meta`` describes (an AV2 version
    ``av2-sensor-<split>`` was extracted with ``--split <split>``)."""
    dataroot, version = meta.get("dataroot", "DATAROOT"), meta.get("version", "VERSION")
    if meta.get("source") == "av2":
        split = version.removeprefix("av2-sensor").removeprefix("-")
        return f"riskprep extract --source av2 --dataroot {dataroot}" + (
            f" --split {split} --out {root}" if split else f" --out {root}"
        )
    return f"riskprep extract --dataroot {dataroot} --version {version} --out {root}"


def _vec(table: pa.Table, name: str, width: int) -> np.ndarray:
    col = table.column(name).combine_chunks()
    if len(col) == 0:
        return np.zeros((0, width), dtype=np.float64)
    return col.values.to_numpy(zero_copy_only=False).reshape(-1, width).astype(np.float64)


def _str(table: pa.Table, name: str) -> np.ndarray:
    return np.asarray(table.column(name).to_pylist(), dtype=object)


def _codes(values: pa.ChunkedArray, keys: pa.ChunkedArray | pa.Array) -> np.ndarray:
    """(n,) int64 position in ``keys`` of each of ``values`` (first if repeated), -1 if absent."""
    if isinstance(keys, pa.ChunkedArray):
        keys = keys.combine_chunks()
    found = pc.index_in(values, value_set=keys)
    return found.fill_null(-1).to_numpy().astype(np.int64)


def _check_schema(path: Path, table: pa.Table, schema: pa.Schema) -> None:
    """Raise `LogsError` naming the first column of ``table`` that is missing, extra, mistyped
    or has nulls."""
    names = table.schema.names
    for want in schema:
        if want.name not in names:
            raise LogsError(
                f"{path}: column '{want.name}' is missing (see riskprep.sources.base.TABLES)"
            )
        got = table.schema.field(want.name).type
        if got != want.type:
            raise LogsError(f"{path}: column '{want.name}' has type {got}, expected {want.type}")
        if table.column(want.name).null_count:
            rows = np.flatnonzero(table.column(want.name).is_null().to_numpy(zero_copy_only=False))
            _raise(path, table, rows, f"null value in column '{want.name}'")
    extra = [n for n in names if n not in schema.names]
    if extra or names != schema.names:
        raise LogsError(f"{path}: columns {names} differ from {schema.names} (extra: {extra})")


def _raise(path: Path, table: pa.Table, rows: np.ndarray, what: str) -> None:
    """Raise `LogsError`: the file, what is wrong, the count and the first 5 offending tokens."""
    tokens = table.column("token").take(pa.array(rows[:5])).to_pylist()
    first = ", ".join(
        t if t is not None else f"row {r}" for t, r in zip(tokens, rows, strict=False)
    )
    more = ", ..." if len(rows) > 5 else ""
    raise LogsError(
        f"{path}: {what} ({len(rows)} row(s), token(s) {first}{more}); extract the logs again"
    )


def _bad_quat(q: np.ndarray) -> np.ndarray:
    return ~(np.abs(np.sqrt(np.einsum("ij,ij->i", q, q)) - 1.0) <= QUAT_TOL)  # NaN counts as bad


def is_unit_quaternion(q: Any) -> bool:
    """Whether 4 numbers are a finite quaternion of norm 1 within `QUAT_TOL` (as the logs need)."""
    q = np.asarray(q, dtype=np.float64)
    return q.shape == (4,) and not _bad_quat(q[None])[0]


def _repeated(tokens: pa.ChunkedArray) -> np.ndarray:
    """(n,) bool, True where the token occurred in an earlier row."""
    if len(pc.unique(tokens)) == len(tokens):  # the common case, twice as fast as the row codes
        return np.zeros(len(tokens), dtype=bool)
    return _codes(tokens, tokens) != np.arange(len(tokens))


@dataclass(frozen=True)
class LogsWindow:
    """Row ranges ``(start, stop)`` of the canonical tables that hold whole scenes: for each run
    of consecutive scenes, its scene rows, samples, boxes and camera images
    (`CanonicalLogs.window`).

    A build worker opens only the window of its work unit (``open_logs(path, window)``), so that
    its memory does not grow with the size of the logs. Opened so, the logs hold exactly those
    scenes, their runs one after the other, with rows counted from the window's first sample
    (`local`). A unit's samples may lie in scenes far apart (a unit that holds the last train
    samples and the first val ones), hence runs, not one range. Every link of a sample (its history
    and future) stays inside its scene, so a sample's arrays are the same as from the whole logs
    given that an instance token belongs to one scene (nuScenes instances, the tracks of one AV2
    log, the synthetic town's actors): integer instance ids are then numbered in the same order.
    """

    scenes: tuple[tuple[int, int], ...]
    samples: tuple[tuple[int, int], ...]
    boxes: tuple[tuple[int, int], ...]
    cameras: tuple[tuple[int, int], ...]

    def local(self, rows: np.ndarray) -> np.ndarray:
        """Table rows ``rows`` of the whole logs (inside the window) as rows of the logs opened
        with it."""
        rows = np.asarray(rows, dtype=np.int64)
        starts = np.array([a for a, _ in self.samples], dtype=np.int64)
        offsets = np.cumsum([0] + [b - a for a, b in self.samples])[:-1]
        run = np.searchsorted(starts, rows, side="right") - 1
        return rows - starts[run] + offsets[run]


def _read_runs(path: Path, runs: tuple[tuple[int, int], ...]) -> pa.Table:
    """The rows of ``runs`` of the parquet table at ``path``, one run after the other."""
    return pa.concat_tables([read_rows(path, a, b) for a, b in runs])


class CanonicalLogs:
    """Canonical logs opened for reading, with numpy views.

    Opening checks the tables (`_check_schema`, `_validate`): a missing or mistyped column, a
    duplicated token, a dangling reference, a non-finite or non-unit pose, unordered keyframes or
    broken links raise `LogsError` naming the file and the first offending tokens.

    Opened with a `LogsWindow`, the tables hold the window's scenes only and rows count from its
    first sample.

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
        cameras: the cameras table; cam_start, cam_end: (N,) int64, the camera images of sample
            i are its rows cam_start[i]:cam_end[i].
    """

    def __init__(self, root: Path, window: LogsWindow | None = None) -> None:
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
        if self.meta.get("extractor_version") != EXTRACTOR_VERSION:
            raise LogsError(
                f"{meta_path}: written by extractor version {self.meta.get('extractor_version')}, "
                f"this riskprep writes version {EXTRACTOR_VERSION}; extract again: "
                f"{_extract_command(self.meta, root)} "
                f"(or remove {root} and rerun the build)"
            )
        tables = {}
        for name, schema in TABLES.items():
            path = root / f"{name}.parquet"
            if not path.exists():
                raise LogsError(f"{path}: missing canonical table")
            try:
                table = (
                    read_table(path) if window is None else _read_runs(path, getattr(window, name))
                )
            except pa.ArrowException as exc:
                # truncated, not parquet, or unreadable (a null fixed-size list)
                raise LogsError(
                    f"{path}: not a readable parquet table ({exc}); extract the logs again"
                ) from exc
            _check_schema(path, table, schema)
            tables[name] = table
        self.scenes: pa.Table = tables["scenes"]
        self.samples: pa.Table = tables["samples"]
        self.boxes: pa.Table = tables["boxes"]
        self.cameras: pa.Table = tables["cameras"]
        self._maps: dict[str, pa.Table] = {}
        self._index_samples()
        self._index_boxes()
        self._index_cameras()
        self._validate()
        self.box_axis = quat_to_matrix(self.box_q)[..., 0] if len(self.box_q) else np.zeros((0, 3))

    def _index_samples(self) -> None:
        s = self.samples
        self.sample_tokens = _str(s, "token")
        self.sample_row = dict(zip(self.sample_tokens, range(len(self.sample_tokens)), strict=True))
        self.sample_scene = _codes(s.column("scene_token"), self.scenes.column("token")).astype(
            np.int32
        )
        self.sample_index = s.column("index").to_numpy().astype(np.int32)
        self.timestamps = s.column("timestamp").to_numpy().astype(np.int64)
        self.ego_t = _vec(s, "ego_translation", 3)
        self.ego_q = _vec(s, "ego_rotation", 4)
        self.lidar_t = _vec(s, "lidar_translation", 3)
        self.lidar_q = _vec(s, "lidar_rotation", 4)
        self.prev_row = _codes(s.column("prev"), s.column("token"))
        self.next_row = _codes(s.column("next"), s.column("token"))

    def _index_boxes(self) -> None:
        b = self.boxes
        n = len(self.sample_tokens)
        self._box_row = rows = _codes(b.column("sample_token"), self.samples.column("token"))
        self.box_start = np.searchsorted(rows, np.arange(n), side="left").astype(np.int64)
        self.box_end = np.searchsorted(rows, np.arange(n), side="right").astype(np.int64)
        codes = b.column("instance_token").combine_chunks().dictionary_encode()
        self.box_instance = codes.indices.to_numpy(zero_copy_only=False).astype(np.int64)
        self.box_group = _codes(b.column("group"), pa.array(GROUPS)).astype(np.int8)
        self.box_category = _codes(b.column("category"), pa.array(CATEGORIES)).astype(np.int16)
        self.box_xyz = _vec(b, "translation", 3)
        self.box_wlh = _vec(b, "size", 3)
        self.box_q = _vec(b, "rotation", 4)
        self.box_vel = _vec(b, "velocity", 3)
        self.box_lidar_pts = b.column("num_lidar_pts").to_numpy().astype(np.int32)

    def _index_cameras(self) -> None:
        c = self.cameras
        n = len(self.sample_tokens)
        self._cam_row = rows = _codes(c.column("sample_token"), self.samples.column("token"))
        self.cam_start = np.searchsorted(rows, np.arange(n), side="left").astype(np.int64)
        self.cam_end = np.searchsorted(rows, np.arange(n), side="right").astype(np.int64)
        self.cam_channel = _codes(c.column("channel"), pa.array(CAMERAS))

    def _validate(self) -> None:
        """Raise `LogsError` for the first failed consistency check of `_problems`."""
        for name, bad, what in self._problems():
            if bad.any():  # a flat test first: numpy reduces the short row axis slowly
                rows = np.flatnonzero(bad.reshape(len(bad), -1).any(axis=1))
                _raise(self.root / f"{name}.parquet", getattr(self, name), rows, what)

    def _problems(self) -> Iterator[tuple[str, np.ndarray, str]]:
        """Yield ``(table, bad mask (rows or rows x components), what)`` lazily, each check
        assuming the ones before it passed.

        NaN velocities are legal (unknown); NaN box translations or sizes are not (the extractor
        skips those annotations).
        """
        yield "scenes", _repeated(self.scenes.column("token")), "duplicated token"
        yield "samples", _repeated(self.samples.column("token")), "duplicated token"
        yield "samples", self.sample_scene < 0, "scene_token not in scenes.parquet"
        for col, v in (
            ("ego_translation", self.ego_t),
            ("ego_rotation", self.ego_q),
            ("lidar_translation", self.lidar_t),
            ("lidar_rotation", self.lidar_q),
        ):
            yield "samples", ~np.isfinite(v), f"non-finite {col}"
        for col, q in (("ego_rotation", self.ego_q), ("lidar_rotation", self.lidar_q)):
            yield "samples", _bad_quat(q), f"{col} not a unit quaternion"
        scene, rows = self.sample_scene, np.arange(len(self.sample_scene))
        same = scene[1:] == scene[:-1]  # row i + 1 continues the scene of row i
        yield (
            "samples",
            np.r_[False, scene[1:] < scene[:-1]],
            "samples not in scene order (scenes.parquet order)",
        )
        yield (
            "samples",
            np.r_[False, same & (np.diff(self.timestamps) <= 0)],
            "timestamp not after the previous one",
        )
        # first row of the scene
        start = np.maximum.accumulate(np.where(np.r_[True, ~same][: len(rows)], rows, 0))
        yield (
            "samples",
            self.sample_index != rows - start,
            "index not the position in its scene (0..n-1)",
        )
        for col, link, want in (
            ("prev", self.prev_row, np.where(start < rows, rows - 1, -1)),
            ("next", self.next_row, np.where(np.r_[same, False][: len(rows)], rows + 1, -1)),
        ):
            named = pc.not_equal(self.samples.column(col), "").to_numpy(zero_copy_only=False)
            yield (
                "samples",
                (link != want) | ((want < 0) & named),
                f"{col} not the adjacent keyframe of its scene",
            )
        yield "boxes", _repeated(self.boxes.column("token")), "duplicated token"
        yield "boxes", self._box_row < 0, "sample_token not in samples.parquet"
        yield "boxes", np.r_[False, np.diff(self._box_row) < 0], "boxes not in sample order"
        yield "boxes", self.box_group < 0, f"group not one of {', '.join(GROUPS)}"
        yield (
            "boxes",
            self.box_category < 0,
            "category not in riskprep.sources.base.CATEGORY_GROUPS",
        )
        group_of = np.array([GROUPS.index(CATEGORY_GROUPS[c]) for c in CATEGORIES], dtype=np.int8)
        yield (
            "boxes",
            group_of[self.box_category] != self.box_group,
            "group not the one of its category",
        )
        for col, v in (
            ("translation", self.box_xyz),
            ("size", self.box_wlh),
            ("rotation", self.box_q),
        ):
            yield "boxes", ~np.isfinite(v), f"non-finite {col}"
        yield "boxes", ~(self.box_wlh > 0), "size not positive"
        yield "boxes", _bad_quat(self.box_q), "rotation not a unit quaternion"
        yield "boxes", np.isinf(self.box_vel), "infinite velocity (NaN is unknown, inf is not)"
        yield "cameras", _repeated(self.cameras.column("token")), "duplicated token"
        yield "cameras", self._cam_row < 0, "sample_token not in samples.parquet"
        yield "cameras", self.cam_channel < 0, f"channel not one of {', '.join(CAMERAS)}"
        order = self._cam_row * len(CAMERAS) + self.cam_channel
        yield (
            "cameras",
            np.r_[False, np.diff(order) <= 0],
            "cameras not in sample order and channel order, or a channel repeated",
        )
        c = self.cameras
        for col, width in (
            ("intrinsic", 9),
            ("translation", 3),
            ("rotation", 4),
            ("ego_translation", 3),
            ("ego_rotation", 4),
        ):
            yield "cameras", ~np.isfinite(_vec(c, col, width)), f"non-finite {col}"
        for col in ("rotation", "ego_rotation"):
            yield "cameras", _bad_quat(_vec(c, col, 4)), f"{col} not a unit quaternion"
        size = np.stack([c.column(k).to_numpy() for k in ("width", "height")], -1)
        yield "cameras", ~(size.reshape(-1, 2) > 0), "image size not positive"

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
            self._maps[location] = read_table(path)
        return self._maps[location]

    def row_of(self, sample_token: str) -> int:
        """Table row of a sample token.

        Raises:
            UnknownSampleError: naming the token if the logs do not hold it.
        """
        if sample_token not in self.sample_row:
            raise UnknownSampleError(f"sample {sample_token} not in canonical logs {self.root}")
        return self.sample_row[sample_token]

    def sample_location(self, row: int) -> str:
        """Location of the sample at table row ``row``."""
        return self.samples.column("location")[row].as_py()

    @property
    def windowed(self) -> bool:
        """Whether a `LogsWindow` of these logs decodes little more than its rows: every table
        stored in row groups of at most `ROW_GROUP_ROWS` (logs extracted before that setting hold
        one row group per table)."""
        for name in TABLES:
            meta = pq.ParquetFile(self.root / f"{name}.parquet").metadata
            if any(meta.row_group(g).num_rows > ROW_GROUP_ROWS for g in range(meta.num_row_groups)):
                return False
        return True

    def window(self, rows: np.ndarray) -> LogsWindow:
        """The `LogsWindow` of the whole scenes that hold the samples at table rows ``rows``, as
        runs of consecutive scenes."""
        scenes = np.unique(self.sample_scene[np.asarray(rows)])
        breaks = np.flatnonzero(np.diff(scenes) > 1) + 1
        runs = [(int(r[0]), int(r[-1]) + 1) for r in np.split(scenes, breaks)]
        samples = [tuple(int(x) for x in np.searchsorted(self.sample_scene, run)) for run in runs]
        return LogsWindow(
            scenes=tuple(runs),
            samples=tuple(samples),
            boxes=tuple((int(self.box_start[a]), int(self.box_end[b - 1])) for a, b in samples),
            cameras=tuple((int(self.cam_start[a]), int(self.cam_end[b - 1])) for a, b in samples),
        )


def open_logs(path: str | Path, window: LogsWindow | None = None) -> CanonicalLogs:
    """Open a canonical logs folder written by a `Source` (e.g. ``riskprep extract``), whole or
    only the scenes of ``window``."""
    return CanonicalLogs(Path(path), window)
