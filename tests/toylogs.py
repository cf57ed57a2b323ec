"""Hand-built canonical logs for tests whose expected values are computed by hand.

Written through `riskprep.sources.base.write_logs`, so they are real canonical logs, without the
devkit. The LIDAR_TOP calibration is the nominal one (0.94 m ahead, 1.84 m up, -90 deg yaw), so
the planning frame of a keyframe is the ego pose rotated by -90 deg and shifted 0.94 m forward.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from riskprep.sources.base import CAMERAS_SCHEMA, CATEGORY_GROUPS, write_logs

LIDAR_T = [0.94, 0.0, 1.84]
LIDAR_Q = [math.cos(-math.pi / 4), 0.0, 0.0, math.sin(-math.pi / 4)]
DT_US = 500_000


def yaw_quat(yaw: float) -> list[float]:
    return [math.cos(yaw / 2), 0.0, 0.0, math.sin(yaw / 2)]


@dataclass
class ToyActor:
    """An object: category, size (w, l, h) and its global pose (x, y, yaw) per keyframe index."""

    name: str
    category: str
    size: tuple[float, float, float]
    track: dict[int, tuple[float, float, float]]


@dataclass
class ToyScene:
    """A scene: ego poses (x, y, yaw of the rear axle, global) per keyframe and its objects."""

    name: str
    split: str
    ego: list[tuple[float, float, float]]
    actors: list[ToyActor] = field(default_factory=list)


def lidar_of(ego: tuple[float, float, float]) -> np.ndarray:
    """Global (x, y) of the lidar origin of an ego pose."""
    x, y, yaw = ego
    return np.array([x + LIDAR_T[0] * math.cos(yaw), y + LIDAR_T[0] * math.sin(yaw)])


def write_toy_logs(
    out: Path, scenes: list[ToyScene], location: str = "boston-seaport", half_extent: float = 500.0
) -> Path:
    """Write the scenes as canonical logs; the map is one square drivable area with its edge."""
    cols = {
        "cameras": {k: [] for k in CAMERAS_SCHEMA.names},  # toy logs have no cameras
        "scenes": {
            k: []
            for k in (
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
        },
        "samples": {
            k: []
            for k in (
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
        },
        "boxes": {
            k: []
            for k in (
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
        },
    }
    for s_idx, scene in enumerate(scenes):
        tokens = [f"{scene.name}-s{k:03d}" for k in range(len(scene.ego))]
        for k, v in (
            ("token", scene.name),
            ("name", scene.name),
            ("description", "toy"),
            ("log_token", "log"),
            ("location", location),
            ("split", scene.split),
            ("nbr_samples", len(tokens)),
            ("first_sample_token", tokens[0]),
            ("last_sample_token", tokens[-1]),
        ):
            cols["scenes"][k].append(v)
        for k, (x, y, yaw) in enumerate(scene.ego):
            row = {
                "token": tokens[k],
                "scene_token": scene.name,
                "scene_name": scene.name,
                "index": k,
                "timestamp": 10**12 * (s_idx + 1) + k * DT_US,
                "prev": tokens[k - 1] if k else "",
                "next": tokens[k + 1] if k + 1 < len(tokens) else "",
                "location": location,
                "split": scene.split,
                "lidar_token": tokens[k] + "-lidar",
                "ego_translation": [x, y, 0.0],
                "ego_rotation": yaw_quat(yaw),
                "lidar_translation": LIDAR_T,
                "lidar_rotation": LIDAR_Q,
            }
            for c in cols["samples"]:
                cols["samples"][c].append(row[c])
            for actor in scene.actors:
                if k not in actor.track:
                    continue
                ax, ay, ayaw = actor.track[k]
                w, length, h = actor.size
                inst = f"{scene.name}-{actor.name}"
                box = {
                    "token": f"{inst}-{k}",
                    "sample_token": tokens[k],
                    "instance_token": inst,
                    "category": actor.category,
                    "group": CATEGORY_GROUPS[actor.category],
                    "translation": [ax, ay, h / 2],
                    "size": [w, length, h],
                    "rotation": yaw_quat(ayaw),
                    "velocity": [math.nan] * 3,
                    "num_lidar_pts": 10,
                    "num_radar_pts": 0,
                    "visibility": 4,
                    "prev": f"{inst}-{k - 1}" if k - 1 in actor.track else "",
                    "next": f"{inst}-{k + 1}" if k + 1 in actor.track else "",
                }
                for c in cols["boxes"]:
                    cols["boxes"][c].append(box[c])
    e = half_extent
    square = [-e, -e, e, -e, e, e, -e, e, -e, -e]
    maps = {
        location: {
            "layer": ["drivable_area", "road_edge"],
            "token": ["da", "edge"],
            "rings": [[square], [square]],
        }
    }
    write_logs(out, cols, maps, {"source": "toy", "version": "toy", "counts": {}, "skips": []})
    return out


LOCAL = -0.94
"""An ego at the global origin heading north has its planning frame = global shifted 0.94 m
south."""


def moving_scene(name: str, split: str, speed: float, turn: float = 0.0, n: int = 20) -> ToyScene:
    """An ego driving at ``speed`` m/s, turning by ``turn`` rad (clockwise) per keyframe."""
    ego, x, y, yaw = [], 0.0, 0.0, math.pi / 2
    for _ in range(n):
        ego.append((x, y, yaw))
        x, y, yaw = x + 0.5 * speed * math.cos(yaw), y + 0.5 * speed * math.sin(yaw), yaw - turn
    return ToyScene(name, split, ego)


def default_scenes() -> list[ToyScene]:
    """A still val scene with actors that appear, vanish, leave, enter, move and turn; three train
    scenes at 3, 6, 9 m/s turning right, straight and left; a straight val scene with a parked
    car."""
    still = [(0.0, 0.0, math.pi / 2)] * 4
    car = ("vehicle.car", (2.0, 4.0, 1.5))

    def g(x, y, yaw=math.pi / 2):  # planning-frame pose of the still scene -> global pose
        return (x, y - LOCAL, yaw)

    actors = [
        ToyActor("appears", *car, {1: g(10, 10)}),
        ToyActor("vanishes", *car, {0: g(-10, 5)}),
        ToyActor("leaves", *car, {0: g(0, 37), 1: g(0, 44)}),
        ToyActor("enters", *car, {0: g(20, -30), 1: g(20, -20)}),
        ToyActor("moves", *car, {0: g(-20, 20), 1: g(-20, 23), 2: g(-20, 26), 3: g(-20, 29)}),
        ToyActor(
            "turns",
            *car,
            {0: g(12, -5, 0.0), 1: g(14, -5, 0.2), 2: g(16, -4.5, 0.4), 3: g(18, -3.5, 0.6)},
        ),
    ]
    scenes = [ToyScene("scene-still", "val", still, actors)]
    for i in range(3):
        scenes.append(
            moving_scene(f"scene-train-{i}", "train", speed=3.0 + 3 * i, turn=0.04 * (i - 1))
        )
    scenes.append(moving_scene("scene-straight", "val", 10.0))
    scenes[-1].actors.append(
        ToyActor("parked", *car, {k: (0.0, 20.0 - LOCAL, math.pi / 2) for k in range(20)})
    )
    return scenes
