"""Six nuScenes surround cameras in the synthetic town: the rig, the painted ground and the images.

The rig is the real nuScenes v1.0-mini rig (log n015-2018-07-24-11-22-45+0800, the calibrations
the devkit tutorial prints): mounting positions, orientations and 1600 x 900 intrinsics, each
scene perturbed by millimetres and hundredths of a degree like the lidar; the intrinsics are
scaled to the rendered size (`DEFAULT_SIZE`, 800 x 450, configurable). Each camera fires at its
own time, `FIRE_OFFSET_US` before the LIDAR_TOP keyframe (the trigger follows the lidar sweep), and
gets its own ego pose at that time.

Each image is ray-cast (`riskprep.raster.camera.render_view`) from the town's 3D state at the
camera's timestamp: the ground plane painted by map layer (`GROUND_CLASSES`: road surface, lane
and road dividers as painted lines, crosswalk stripes, stop lines, walkways, carparks, off-road),
every object annotated at that keyframe as a cuboid in its category's colour (`CATEGORY_COLOURS`,
one shade per face), sky above the horizon. JPEGs are encoded at `JPEG_QUALITY` without chroma
subsampling (`riskprep.images.encode_jpeg`, 4:4:4, so that small objects keep their colour): the
same config gives the same bytes.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import shapely
from shapely.geometry import LineString, Polygon

from riskprep.cameras import CAMERAS, homogeneous
from riskprep.geometry import quat_to_matrix
from riskprep.images import encode_jpeg

from .annotate import SceneAnnotations, states_at
from .scenario import SceneTracks
from .tables import yaw_quaternion

NATIVE_SIZE = (1600, 900)
"""Size of a nuScenes camera image, pixels (width, height): the size `RIG`'s intrinsics are for."""
DEFAULT_SIZE = (800, 450)
"""Rendered size of the synthetic images, pixels (width, height)."""
JPEG_QUALITY = 90

RIG: dict[str, tuple[tuple[float, ...], tuple[float, ...], tuple[float, float, float]]] = {
    "CAM_FRONT": (
        (1.70079118954, 0.0159456324149, 1.51095763913),
        (0.4998015430569128, -0.5030316162024876, 0.4997798114386805, -0.49737083824542755),
        (1266.417203046554, 816.2670197447984, 491.50706579294757),
    ),
    "CAM_FRONT_RIGHT": (
        (1.5508477543, -0.493404796419, 1.49574800619),
        (0.2060347966337182, -0.2026940577919598, 0.6824507824531167, -0.6713610884174485),
        (1260.8474446004698, 807.968244525554, 495.3344268742088),
    ),
    "CAM_FRONT_LEFT": (
        (1.52387798135, 0.494631336551, 1.50932822144),
        (0.6757265034669446, -0.6736266522251881, 0.21214015046209478, -0.21122827103904068),
        (1272.5979470598488, 826.6154927353808, 479.75165386361925),
    ),
    "CAM_BACK": (
        (0.0283260309358, 0.00345136761476, 1.57910346144),
        (0.5037872666382278, -0.49740249788611096, -0.4941850223835201, 0.5045496097725578),
        (809.2209905677063, 829.2196003259838, 481.77842384512485),
    ),
    "CAM_BACK_LEFT": (
        (1.03569100218, 0.484795032713, 1.59097014818),
        (0.6924185592174665, -0.7031619420114925, -0.11648342771943819, 0.11203317912370753),
        (1256.7414812095406, 792.1125740759628, 492.7757465151356),
    ),
    "CAM_BACK_RIGHT": (
        (1.0148780988, -0.480568219723, 1.56239545128),
        (0.12280980120078765, -0.132400842670559, -0.7004305821388234, 0.690496031265798),
        (1259.5137405846733, 807.2529053838625, 501.19579884916527),
    ),
}
"""Channel -> (translation m in the ego frame, rotation [w, x, y, z] camera -> ego, (f, cx, cy)
pixels at `NATIVE_SIZE`), real nuScenes values."""

FIRE_OFFSET_US = {
    "CAM_FRONT_LEFT": -43_100,
    "CAM_FRONT": -35_500,
    "CAM_FRONT_RIGHT": -27_600,
    "CAM_BACK_RIGHT": -20_000,
    "CAM_BACK": -10_400,
    "CAM_BACK_LEFT": -500,
}
"""Camera timestamp minus the LIDAR_TOP keyframe timestamp, microseconds (nuScenes-like: the
cameras fire in turn as the lidar sweeps past them)."""

GROUND_CLASSES = (
    "off_road",
    "road",
    "carpark",
    "walkway",
    "crosswalk",
    "stop_line",
    "lane_divider",
    "road_divider",
)
"""Ground texture classes, in code order; later classes are painted over earlier ones."""
GROUND_PALETTE = np.array(
    [
        (92, 110, 70),  # off-road: grass
        (68, 68, 72),  # road surface
        (92, 92, 104),  # carpark
        (150, 148, 140),  # walkway
        (222, 222, 218),  # crosswalk stripe
        (236, 236, 236),  # stop line
        (248, 248, 248),  # lane divider
        (232, 188, 36),  # road divider (yellow)
    ],
    dtype=np.uint8,
)
TEXTURE_RES = 0.1
"""Ground texture resolution, metres per texel."""
LINE_WIDTH = {"lane_divider": 0.2, "road_divider": 0.3}
"""Painted line widths, metres."""
STRIPE_M = 0.5
"""Width of one crosswalk stripe (and of the gap between two), metres."""
MAX_DISTANCE = 250.0
"""Ground farther than this from a camera (along the ray) is drawn as sky, metres."""

CATEGORY_COLOURS: dict[str, tuple[int, int, int]] = {
    "vehicle.car": (40, 90, 200),
    "vehicle.truck": (0, 150, 90),
    "vehicle.bus.bendy": (200, 40, 160),
    "vehicle.bus.rigid": (240, 210, 30),
    "vehicle.construction": (140, 110, 10),
    "vehicle.emergency.ambulance": (255, 180, 180),
    "vehicle.emergency.police": (20, 20, 120),
    "vehicle.trailer": (130, 80, 40),
    "vehicle.motorcycle": (130, 40, 200),
    "vehicle.bicycle": (20, 200, 200),
    "human.pedestrian.adult": (220, 30, 30),
    "human.pedestrian.child": (255, 140, 200),
    "human.pedestrian.construction_worker": (130, 255, 40),
    "human.pedestrian.personal_mobility": (180, 30, 90),
    "human.pedestrian.police_officer": (30, 30, 60),
    "human.pedestrian.stroller": (200, 90, 200),
    "human.pedestrian.wheelchair": (90, 60, 140),
    "animal": (120, 90, 50),
    "movable_object.barrier": (235, 235, 150),
    "movable_object.trafficcone": (255, 110, 0),
    "movable_object.pushable_pullable": (160, 100, 255),
    "movable_object.debris": (100, 100, 60),
    "static_object.bicycle_rack": (50, 120, 120),
}
"""Base RGB of each nuScenes category's cuboids (faces are shaded by
`riskprep.raster.camera.FACE_SHADES`)."""


@dataclass(frozen=True)
class Camera:
    """One camera of one scene: its calibration as the calibrated_sensor table holds it.

    Attributes:
        channel: CAM_* name. translation: (3,) m, camera -> ego. rotation: [w, x, y, z].
        intrinsic: (3, 3) pinhole matrix at ``size``. size: (width, height) pixels.
    """

    channel: str
    translation: tuple[float, float, float]
    rotation: tuple[float, float, float, float]
    intrinsic: np.ndarray
    size: tuple[int, int]


@dataclass(frozen=True)
class Shot:
    """One camera image of a keyframe, as its sample_data and ego_pose records hold it.

    Attributes:
        channel: CAM_* name. keyframe: index in the scene. timestamp: us.
        pose: ego pose (x, y, yaw) at ``timestamp``, rounded as the ego_pose table stores it.
        filename: path relative to the dataroot.
    """

    channel: str
    keyframe: int
    timestamp: int
    pose: tuple[float, float, float]
    filename: str


def scene_cameras(rng: np.random.Generator, size: tuple[int, int]) -> tuple[Camera, ...]:
    """The six cameras of one scene: `RIG` moved by ~3 mm and turned by ~0.05 deg (in the ego
    frame), intrinsics scaled from `NATIVE_SIZE` to ``size``."""
    sx, sy = size[0] / NATIVE_SIZE[0], size[1] / NATIVE_SIZE[1]
    out = []
    for channel in CAMERAS:
        t, q, (f, cx, cy) = RIG[channel]
        dt = rng.normal(0.0, 0.003, size=3)
        turn = _small_rotation(np.radians(rng.normal(0.0, 0.05, size=3)))
        rot = _qmul(turn, np.asarray(q))
        k = np.array([[f * sx, 0.0, cx * sx], [0.0, f * sy, cy * sy], [0.0, 0.0, 1.0]])
        out.append(
            Camera(
                channel,
                tuple(round(float(a + b), 6) for a, b in zip(t, dt, strict=True)),
                tuple(round(float(v), 12) for v in rot / np.linalg.norm(rot)),
                np.round(k, 6),
                size,
            )
        )
    return tuple(out)


def _small_rotation(angles: np.ndarray) -> np.ndarray:
    """[w, x, y, z] of a rotation by the vector ``angles`` (rad; axis * angle)."""
    theta = float(np.linalg.norm(angles))
    if theta == 0.0:
        return np.array([1.0, 0.0, 0.0, 0.0])
    axis = angles / theta
    return np.r_[math.cos(theta / 2), math.sin(theta / 2) * axis]


def _qmul(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Hamilton product ``a * b`` of [w, x, y, z] quaternions (rotate by b, then by a)."""
    w1, x1, y1, z1 = a
    w2, x2, y2, z2 = b
    return np.array(
        [
            w1 * w2 - x1 * x2 - y1 * y2 - z1 * z2,
            w1 * x2 + x1 * w2 + y1 * z2 - z1 * y2,
            w1 * y2 - x1 * z2 + y1 * w2 + z1 * x2,
            w1 * z2 + x1 * y2 - y1 * x2 + z1 * w2,
        ]
    )


@dataclass(frozen=True)
class GroundTexture:
    """The town's ground classes (codes of `GROUND_CLASSES`) on a global grid: texel (r, c)
    covers x in [x0 + c res, x0 + (c + 1) res), y in [y0 + r res, y0 + (r + 1) res)."""

    codes: np.ndarray
    origin: tuple[float, float]
    res: float


def ground_texture(map_obj: dict, res: float = TEXTURE_RES, margin: float = 20.0) -> GroundTexture:
    """Paint a map-expansion object (the town's) onto a ground texture."""
    from riskprep.raster.polygons import fill_polygons

    nodes = {n["token"]: (n["x"], n["y"]) for n in map_obj["node"]}
    xy = np.array(list(nodes.values()), dtype=np.float64)
    x0, y0 = np.floor(xy.min(axis=0) - margin)
    x1, y1 = np.ceil(xy.max(axis=0) + margin)
    w, h = int(round((x1 - x0) / res)), int(round((y1 - y0) / res))
    polygons = {p["token"]: p for p in map_obj["polygon"]}
    lines = {ln["token"]: ln["node_tokens"] for ln in map_obj["line"]}

    def shape(token: str) -> Polygon:
        p = polygons[token]
        holes = [[nodes[n] for n in hole["node_tokens"]] for hole in p.get("holes", [])]
        return Polygon([nodes[n] for n in p["exterior_node_tokens"]], holes)

    codes = np.zeros((h, w), dtype=np.uint8)  # row 0 at y1 (fill_polygons), flipped at the end

    def paint(shapes: list, value: int) -> None:
        parts = [
            g
            for s in shapes
            for g in shapely.get_parts(s)
            if g.geom_type == "Polygon" and not g.is_empty
        ]
        if not parts:
            return
        rings = [np.asarray(r.coords, dtype=np.float64) for g in parts for r in _rings(g)]
        ring_start = np.r_[0, np.cumsum([len(r) for r in rings])].astype(np.int64)
        poly_start = np.r_[0, np.cumsum([1 + len(g.interiors) for g in parts])].astype(np.int64)
        fill_polygons(codes, np.concatenate(rings), ring_start, poly_start, value, x0, y1, res)

    code = GROUND_CLASSES.index
    paint([shape(t) for r in map_obj["drivable_area"] for t in r["polygon_tokens"]], code("road"))
    for layer, cls in (("carpark_area", "carpark"), ("walkway", "walkway")):
        paint([shape(r["polygon_token"]) for r in map_obj[layer]], code(cls))
    paint([_stripes(shape(r["polygon_token"])) for r in map_obj["ped_crossing"]], code("crosswalk"))
    paint([shape(r["polygon_token"]) for r in map_obj["stop_line"]], code("stop_line"))
    for layer in ("lane_divider", "road_divider"):
        band = LINE_WIDTH[layer] / 2
        paint(
            [
                LineString([nodes[n] for n in lines[r["line_token"]]]).buffer(band, cap_style=2)
                for r in map_obj[layer]
            ],
            code(layer),
        )
    return GroundTexture(np.ascontiguousarray(codes[::-1]), (float(x0), float(y0)), res)


def _rings(g: Polygon) -> list:
    return [g.exterior, *g.interiors]


def _stripes(crossing: Polygon) -> shapely.Geometry:
    """The painted part of a crosswalk: stripes `STRIPE_M` wide across its long axis (parallel to
    the traffic), alternating with gaps of the same width."""
    rect = np.asarray(crossing.minimum_rotated_rectangle.exterior.coords)[:4]
    edges = np.diff(np.r_[rect, rect[:1]], axis=0)
    along = edges[int(np.argmax(np.hypot(*edges.T)))]
    length = float(np.hypot(*along))
    u = along / length
    v = np.array([-u[1], u[0]])
    s0 = float((rect @ u).min())
    t0, t1 = float((rect @ v).min()), float((rect @ v).max())
    bands = []
    for k in range(int(length / (2 * STRIPE_M)) + 1):
        a, b = s0 + 2 * k * STRIPE_M, s0 + (2 * k + 1) * STRIPE_M
        bands.append(Polygon([a * u + t0 * v, b * u + t0 * v, b * u + t1 * v, a * u + t1 * v]))
    return crossing.intersection(shapely.union_all(bands))


def camera_to_world(camera: Camera, pose: tuple[float, float, float]) -> np.ndarray:
    """(4, 4) camera frame -> global frame, for an ego pose (x, y, yaw) on the ground."""
    ego = homogeneous(quat_to_matrix(np.asarray(yaw_quaternion(pose[2]))), np.r_[pose[:2], 0.0])
    cal = homogeneous(quat_to_matrix(np.asarray(camera.rotation)), np.asarray(camera.translation))
    return ego @ cal


def render_scene(
    out: Path,
    logfile: str,
    texture: GroundTexture,
    cameras: tuple[Camera, ...],
    tracks: SceneTracks,
    ann: SceneAnnotations,
    timestamps: list[int],
) -> list[Shot]:
    """Render and write the JPEGs of every keyframe and camera of one scene under
    ``out/samples/CAM_*/``; returns their shots (keyframe-major, `CAMERAS` order)."""
    from riskprep.raster.camera import render_view

    palette = np.array([CATEGORY_COLOURS[c] for c in tracks.categories], np.uint8).reshape(-1, 3)
    start = timestamps[0]
    shots = []
    for k, ts in enumerate(timestamps):
        actors = ann.actor[ann.keyframe == k]
        times = [ts + FIRE_OFFSET_US[c.channel] for c in cameras]
        st = states_at(tracks, (np.array(times) - start) * 1e-6)
        for j, (camera, t_cam) in enumerate(zip(cameras, times, strict=True)):
            x, y, yaw = st.x[j, actors], st.y[j, actors], st.yaw[j, actors]
            live = np.isfinite(x) & np.isfinite(y) & np.isfinite(yaw)
            a = actors[live]
            sizes = tracks.sizes[a]
            centres = np.stack([x[live], y[live], sizes[:, 2] / 2], -1)
            ex, ey, eyaw = (float(v) for v in st.ego_pose[j])
            pose = (round(ex, 4), round(ey, 4), round(eyaw, 9))
            rgb, _, _ = render_view(
                camera.intrinsic,
                camera_to_world(camera, pose),
                camera.size[0],
                camera.size[1],
                texture.codes,
                texture.origin,
                texture.res,
                GROUND_PALETTE,
                centres,
                sizes.astype(np.float64),
                yaw[live].astype(np.float64),
                palette[a],
                MAX_DISTANCE,
            )
            name = f"samples/{camera.channel}/{logfile}__{camera.channel}__{t_cam}.jpg"
            path = out / name
            path.parent.mkdir(parents=True, exist_ok=True)
            path.write_bytes(encode_jpeg(rgb, JPEG_QUALITY))
            shots.append(Shot(camera.channel, k, int(t_cam), pose, name))
    return shots
