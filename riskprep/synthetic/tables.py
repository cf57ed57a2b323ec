"""The 13 nuScenes tables of the synthetic dataset, built in memory scene by scene.

Tokens are md5 digests of fixed strings in the namespace ``riskworld-synth/<version>/<seed>``.
Scenes are grouped four to a log; a log starts on its own day at noon local time and its scenes
start 40 s apart. Keyframes are 0.5 s apart with a deterministic jitter of up to
`KEYFRAME_JITTER_US`; each has one LIDAR_TOP sample_data with its own ego pose. Every scene has
its own LIDAR_TOP calibration: about [0.94, 0, 1.84] m and -90 deg yaw, perturbed by a fraction
of a degree of yaw, pitch and roll.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from datetime import datetime, timedelta, timezone

import numpy as np

from riskprep.cameras import CAMERAS
from riskprep.errors import InputError

from .annotate import SceneAnnotations
from .config import KEYFRAME_DT, KEYFRAME_JITTER_US, KEYFRAMES, SynthConfig
from .scenario import SceneTracks
from .standard import ATTRIBUTE_TOKEN, CATEGORY_TOKEN
from .tokens import token

LIDAR_SENSOR_TOKEN = "dc8b396651c05aedbb9cdaae573bb567"
"""The real nuScenes LIDAR_TOP sensor token."""
CAMERA_SENSOR_TOKEN = {c: token("riskworld-synth", "sensor", c) for c in CAMERAS}
"""Sensor tokens of the six cameras (synthetic: nuScenes' own are not needed by the devkit)."""
LIDAR_TRANSLATION = (0.943713, 0.0, 1.84023)
"""Nominal LIDAR_TOP position in the ego frame, m."""
SCENES_PER_LOG = 4
SCENE_GAP_S = 40
"""Start-to-start time of consecutive scenes of one log, s."""
FIRST_DAY_UTC = 1533081600
"""2018-08-01 00:00:00 UTC, s."""
_FLEET = {"boston-seaport": ("n008", -4)}
"""Vehicle name and UTC offset (h) per location (Singapore: n015, +8)."""


def yaw_quaternion(yaw: float) -> list[float]:
    """``[w, x, y, z]`` of a rotation by ``yaw`` (rad) about z."""
    return [math.cos(yaw / 2), 0.0, 0.0, math.sin(yaw / 2)]


def quaternion_zyx(yaw: float, pitch: float, roll: float) -> list[float]:
    """``[w, x, y, z]`` of R = Rz(yaw) Ry(pitch) Rx(roll), angles in rad."""
    cy, sy = math.cos(yaw / 2), math.sin(yaw / 2)
    cp, sp = math.cos(pitch / 2), math.sin(pitch / 2)
    cr, sr = math.cos(roll / 2), math.sin(roll / 2)
    return [
        cr * cp * cy + sr * sp * sy,
        sr * cp * cy - cr * sp * sy,
        cr * sp * cy + sr * cp * sy,
        cr * cp * sy - sr * sp * cy,
    ]


def split_scene_names(config: SynthConfig) -> list[tuple[str, str]]:
    """(scene name, split) per scene: names from the devkit's hard-coded split lists, the val
    scenes spread evenly over the scene indices."""
    from nuscenes.utils.splits import create_splits_scenes

    lists = create_splits_scenes()
    mini = config.version == "v1.0-mini"
    train, val = (
        (lists["mini_train"], lists["mini_val"]) if mini else (lists["train"], lists["val"])
    )
    n = config.scenes
    n_val = int(round(n * config.val_fraction))
    if n >= 2:
        n_val = min(max(n_val, 1), n - 1)
    n_val = min(max(n_val, n - len(train)), len(val))
    if n - n_val > len(train):
        raise InputError(f"{n} scenes do not fit the {config.version} split lists")
    val_idx = {int((j + 0.5) * n / n_val) for j in range(n_val)} if n_val else set()
    out, it_t, it_v = [], iter(train), iter(val)
    for i in range(n):
        out.append((next(it_v), "val") if i in val_idx else (next(it_t), "train"))
    return out


@dataclass
class Tables:
    """Records of the 13 tables (lists of dicts, in file order) plus per-scene facts."""

    rows: dict[str, list[dict]] = field(
        default_factory=lambda: {
            k: []
            for k in (
                "calibrated_sensor",
                "ego_pose",
                "instance",
                "log",
                "sample",
                "sample_annotation",
                "sample_data",
                "scene",
            )
        }
    )
    velocity: dict[str, tuple[float, float]] = field(default_factory=dict)
    """Simulated velocity (vx, vy) m/s of every sample annotation, by token (not written)."""

    def add_log(self, config: SynthConfig, index: int) -> tuple[str, int, str]:
        """Append log ``index``; returns its token, start time (us) and logfile name."""
        vehicle, utc_h = _FLEET.get(config.location, ("n015", 8))
        start_s = FIRST_DAY_UTC + index * 86400 + (12 - utc_h) * 3600
        local = datetime.fromtimestamp(start_s, timezone(timedelta(hours=utc_h)))
        logfile = f"{vehicle}-{local:%Y-%m-%d-%H-%M-%S}{utc_h * 100:+05d}"
        tok = token(_ns(config), "log", index)
        self.rows["log"].append(
            {
                "date_captured": f"{local:%Y-%m-%d}",
                "location": config.location,
                "logfile": logfile,
                "token": tok,
                "vehicle": vehicle,
            }
        )
        return tok, start_s * 1_000_000, logfile

    def add_cameras(
        self, config: SynthConfig, index: int, cameras: tuple, shots: list, width: int, height: int
    ) -> None:
        """Append the calibrated_sensor records of one scene's cameras (`cameras.Camera`) and
        the ego_pose and sample_data records of its images (`cameras.Shot`, keyframe-major)."""
        ns = _ns(config)
        calib = {}
        for cam in cameras:
            calib[cam.channel] = tok = token(ns, "calibrated_sensor", index, cam.channel)
            self.rows["calibrated_sensor"].append(
                {
                    "camera_intrinsic": [[float(v) for v in row] for row in cam.intrinsic],
                    "rotation": list(cam.rotation),
                    "sensor_token": CAMERA_SENSOR_TOKEN[cam.channel],
                    "token": tok,
                    "translation": list(cam.translation),
                }
            )
        by_channel: dict[str, list] = {}
        for shot in shots:
            by_channel.setdefault(shot.channel, []).append(shot)
        for channel, seq in by_channel.items():
            toks = [token(ns, "camera", index, shot.keyframe, channel) for shot in seq]
            for j, shot in enumerate(seq):
                pose_tok = token(ns, "ego_pose", index, shot.keyframe, channel)
                x, y, yaw = shot.pose
                self.rows["ego_pose"].append(
                    {
                        "rotation": yaw_quaternion(yaw),
                        "timestamp": shot.timestamp,
                        "token": pose_tok,
                        "translation": [x, y, 0.0],
                    }
                )
                self.rows["sample_data"].append(
                    {
                        "calibrated_sensor_token": calib[channel],
                        "ego_pose_token": pose_tok,
                        "fileformat": "jpg",
                        "filename": shot.filename,
                        "height": height,
                        "is_key_frame": True,
                        "next": toks[j + 1] if j + 1 < len(toks) else "",
                        "prev": toks[j - 1] if j else "",
                        "sample_token": token(ns, "sample", index, shot.keyframe),
                        "timestamp": shot.timestamp,
                        "token": toks[j],
                        "width": width,
                    }
                )

    def add_scene(
        self,
        config: SynthConfig,
        index: int,
        name: str,
        description: str,
        log: tuple[str, int, str],
        timestamps: list[int],
        calibration: tuple[list[float], list[float]],
        ann: SceneAnnotations,
        tracks: SceneTracks,
    ) -> None:
        ns = _ns(config)
        log_tok, _, logfile = log
        scene_tok = token(ns, "scene", index)
        samples = [token(ns, "sample", index, k) for k in range(KEYFRAMES)]
        lidar = [token(ns, "lidar", index, k) for k in range(KEYFRAMES)]
        calib_tok = token(ns, "calibrated_sensor", index)
        self.rows["calibrated_sensor"].append(
            {
                "camera_intrinsic": [],
                "rotation": calibration[1],
                "sensor_token": LIDAR_SENSOR_TOKEN,
                "token": calib_tok,
                "translation": calibration[0],
            }
        )
        self.rows["scene"].append(
            {
                "description": description,
                "first_sample_token": samples[0],
                "last_sample_token": samples[-1],
                "log_token": log_tok,
                "name": name,
                "nbr_samples": KEYFRAMES,
                "token": scene_tok,
            }
        )
        for k, ts in enumerate(timestamps):
            prev, nxt = (samples[k - 1] if k else ""), (samples[k + 1] if k + 1 < KEYFRAMES else "")
            self.rows["sample"].append(
                {
                    "next": nxt,
                    "prev": prev,
                    "scene_token": scene_tok,
                    "timestamp": ts,
                    "token": samples[k],
                }
            )
            pose_tok = token(ns, "ego_pose", index, k)
            x, y, yaw = (float(v) for v in ann.ego_pose[k])
            self.rows["ego_pose"].append(
                {
                    "rotation": yaw_quaternion(round(yaw, 9)),
                    "timestamp": ts,
                    "token": pose_tok,
                    "translation": [round(x, 4), round(y, 4), 0.0],
                }
            )
            self.rows["sample_data"].append(
                {
                    "calibrated_sensor_token": calib_tok,
                    "ego_pose_token": pose_tok,
                    "fileformat": "pcd",
                    "filename": f"samples/LIDAR_TOP/{logfile}__LIDAR_TOP__{ts}.pcd.bin",
                    "height": 0,
                    "is_key_frame": True,
                    "next": lidar[k + 1] if k + 1 < KEYFRAMES else "",
                    "prev": lidar[k - 1] if k else "",
                    "sample_token": samples[k],
                    "timestamp": ts,
                    "token": lidar[k],
                    "width": 0,
                }
            )
        tokens = [
            token(ns, "sample_annotation", index, int(a), int(k))
            for k, a in zip(ann.keyframe, ann.actor, strict=True)
        ]
        by_actor: dict[int, list[int]] = {}
        for j, a in enumerate(ann.actor):
            by_actor.setdefault(int(a), []).append(j)
        prev_of, next_of = {}, {}
        for a, js in by_actor.items():
            for p, q in zip(js[:-1], js[1:], strict=True):
                next_of[p], prev_of[q] = tokens[q], tokens[p]
            self.rows["instance"].append(
                {
                    "category_token": CATEGORY_TOKEN[tracks.categories[a]],
                    "first_annotation_token": tokens[js[0]],
                    "last_annotation_token": tokens[js[-1]],
                    "nbr_annotations": len(js),
                    "token": token(ns, "instance", index, a),
                }
            )
        for j, tok in enumerate(tokens):
            cx, cy, cz = (round(float(v), 3) for v in ann.centre[j])
            self.rows["sample_annotation"].append(
                {
                    "attribute_tokens": [ATTRIBUTE_TOKEN[n] for n in ann.attributes[j]],
                    "instance_token": token(ns, "instance", index, int(ann.actor[j])),
                    "next": next_of.get(j, ""),
                    "num_lidar_pts": int(ann.lidar_pts[j]),
                    "num_radar_pts": int(ann.radar_pts[j]),
                    "prev": prev_of.get(j, ""),
                    "rotation": yaw_quaternion(round(float(ann.yaw[j]), 9)),
                    "sample_token": samples[int(ann.keyframe[j])],
                    "size": [round(float(v), 3) for v in ann.size[j]],
                    "token": tok,
                    "translation": [cx, cy, cz],
                    "visibility_token": str(ann.visibility[j]),
                }
            )
            self.velocity[tok] = (float(ann.velocity[j, 0]), float(ann.velocity[j, 1]))


def keyframe_timestamps(start_us: int, rng: np.random.Generator) -> list[int]:
    """Keyframe times, us: ``KEYFRAME_DT`` apart plus a jitter (none on the first)."""
    jitter = rng.integers(-KEYFRAME_JITTER_US, KEYFRAME_JITTER_US + 1, size=KEYFRAMES)
    jitter[0] = 0
    return [int(start_us + round(k * KEYFRAME_DT * 1e6) + int(jitter[k])) for k in range(KEYFRAMES)]


def lidar_calibration(rng: np.random.Generator) -> tuple[list[float], list[float]]:
    """(translation m, rotation [w, x, y, z]) of one scene's LIDAR_TOP: -90 deg yaw, perturbed."""
    t = [
        round(LIDAR_TRANSLATION[0] + float(rng.normal(0, 0.003)), 6),
        round(float(rng.normal(0, 0.002)), 6),
        round(LIDAR_TRANSLATION[2] + float(rng.normal(0, 0.004)), 6),
    ]
    yaw = math.radians(-90.0 + float(rng.uniform(-0.6, 0.6)))
    pitch, roll = (math.radians(float(v)) for v in rng.uniform(-0.3, 0.3, size=2))
    return t, quaternion_zyx(yaw, pitch, roll)


def _ns(config: SynthConfig) -> str:
    return f"riskworld-synth/{config.version}/{config.seed}"
