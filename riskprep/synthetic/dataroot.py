"""Write the synthetic town as a nuScenes dataroot that nuscenes-devkit 1.2.0 loads::

    out/<version>/{attribute,calibrated_sensor,category,ego_pose,instance,log,map,sample,
                   sample_annotation,sample_data,scene,sensor,visibility}.json
    out/maps/<token>.png                  placeholders named by the map table (1x1 grey PNGs)
    out/maps/expansion/<location>.json    the town (map expansion v1.3); empty stubs for the
                                          other three locations
    out/samples/CAM_*/<logfile>__CAM_*__<timestamp>.jpg
                                          the six cameras' keyframe images (``cameras=True``)

JSON is written with sorted keys, one record per line, so that one config always gives the
same bytes. The ``samples/`` lidar files are referenced but not written.
"""

from __future__ import annotations

import json
import struct
import sys
import time
import zlib
from collections import Counter
from pathlib import Path

import numpy as np

from .annotate import annotate_scene
from .cameras import ground_texture, render_scene, scene_cameras
from .config import LOCATIONS, SynthConfig
from .mapexp import stub_map, town_map
from .scenario import PLANS, scene_plans, simulate_scene
from .standard import attribute_records, category_records, visibility_records
from .tables import (
    CAMERA_SENSOR_TOKEN,
    LIDAR_SENSOR_TOKEN,
    SCENE_GAP_S,
    SCENES_PER_LOG,
    Tables,
    keyframe_timestamps,
    lidar_calibration,
    split_scene_names,
)
from .tokens import token
from .town import build_town

# the default of write_dataroot (frozen, so one shared instance is safe)
DEFAULT_CONFIG = SynthConfig()


def _dumps(obj) -> str:
    return json.dumps(obj, sort_keys=True, separators=(",", ":"))


def _write_table(path: Path, records: list[dict]) -> None:
    text = "[\n" + ",\n".join(_dumps(r) for r in records) + "\n]\n" if records else "[]\n"
    path.write_text(text)


def _write_map(path: Path, obj: dict) -> None:
    parts = []
    for key in sorted(obj):
        val = obj[key]
        if isinstance(val, list) and val and isinstance(val[0], dict):
            body = "[\n" + ",\n".join(_dumps(r) for r in val) + "\n]"
        elif isinstance(val, dict) and val:
            body = (
                "{\n" + ",\n".join(f"{json.dumps(k)}:{_dumps(val[k])}" for k in sorted(val)) + "\n}"
            )
        else:
            body = _dumps(val)
        parts.append(f"{json.dumps(key)}:{body}")
    path.write_text("{\n" + ",\n".join(parts) + "\n}\n")


def _png(width: int = 1, height: int = 1, value: int = 128) -> bytes:
    """A valid 8-bit greyscale PNG filled with ``value``."""

    def chunk(kind: bytes, data: bytes) -> bytes:
        return (
            struct.pack(">I", len(data))
            + kind
            + data
            + struct.pack(">I", zlib.crc32(kind + data) & 0xFFFFFFFF)
        )

    raw = b"".join(b"\x00" + bytes([value]) * width for _ in range(height))
    return (
        b"\x89PNG\r\n\x1a\n"
        + chunk(b"IHDR", struct.pack(">IIBBBBB", width, height, 8, 0, 0, 0, 0))
        + chunk(b"IDAT", zlib.compress(raw, 9))
        + chunk(b"IEND", b"")
    )


def _ego_manoeuvres(pose: np.ndarray, times_s: np.ndarray) -> dict[str, float | bool]:
    """What the ego does, measured from its keyframe poses (turn > 45 deg; stop < 0.3 m/s)."""
    turn = float(np.degrees(np.unwrap(pose[:, 2])[-1] - pose[0, 2]))
    speed = np.hypot(*np.diff(pose[:, :2], axis=0).T) / np.diff(times_s)
    dv = speed[4:] - speed[:-4]  # over 2 s
    return {
        "turn_deg": turn,
        "left": turn > 45,
        "right": turn < -45,
        "stop": bool(speed.min() < 0.3),
        "speed_up": bool(dv.max() > 2.0),
        "slow_down": bool(dv.min() < -2.0),
        "max_speed": float(speed.max()),
        "mean_speed": float(speed.mean()),
    }


def _count(n: int, noun: str) -> str:
    return f"{n} {noun}{'' if n == 1 else 's'}"


def _nan_velocity(rows: dict[str, list[dict]]) -> int:
    """Annotations for which ``NuScenes.box_velocity`` returns NaN (max_time_diff 1.5 s)."""
    ts = {s["token"]: s["timestamp"] for s in rows["sample"]}
    ann = {a["token"]: a for a in rows["sample_annotation"]}
    n = 0
    for a in rows["sample_annotation"]:
        if not a["prev"] and not a["next"]:
            n += 1
            continue
        first = ann[a["prev"]] if a["prev"] else a
        last = ann[a["next"]] if a["next"] else a
        span = 1e-6 * (ts[last["sample_token"]] - ts[first["sample_token"]])
        n += span > (3.0 if a["prev"] and a["next"] else 1.5)
    return n


def generate(
    config: SynthConfig, progress: bool = False, out: Path | None = None
) -> tuple[Tables, dict, dict]:
    """Simulate and annotate every scene in memory: (tables, town map object, summary). With
    ``config.cameras`` the images are rendered scene by scene and written under ``out``."""
    t0 = time.perf_counter()
    if config.cameras and out is None:
        raise ValueError("generate: config.cameras needs the dataroot folder `out` for the images")
    town = build_town(config)
    town_obj = town_map(town, config.location)
    texture = ground_texture(town_obj) if config.cameras else None
    render_s = 0.0
    names = split_scene_names(config)
    plans_of = scene_plans([split for _, split in names], config.seed)
    tables = Tables()
    rng = np.random.default_rng([config.seed, 104729])
    logs: list[tuple[str, int, str]] = []
    stats = Counter()
    ego_facts, plans, within50, categories = [], Counter(), [], Counter()
    for i, (name, split) in enumerate(names):
        if i % SCENES_PER_LOG == 0:
            logs.append(tables.add_log(config, len(logs)))
        log = logs[-1]
        start = log[1] + (i % SCENES_PER_LOG) * SCENE_GAP_S * 1_000_000
        timestamps = keyframe_timestamps(start, rng)
        calibration = lidar_calibration(rng)
        tracks = simulate_scene(town, config, i, plans_of[i])
        times_s = (np.array(timestamps) - timestamps[0]) * 1e-6
        ann = annotate_scene(
            tracks,
            times_s,
            np.array(calibration[0][:2]),
            config.annotation_range_m,
            np.random.default_rng([config.seed, i, 15485863]),
        )
        facts = _ego_manoeuvres(ann.ego_pose, times_s)
        n_cross = len({int(a) for a in ann.actor[ann.crossing]})
        turn = (
            "turns left" if facts["left"] else "turns right" if facts["right"] else "goes straight"
        )
        description = (
            f"Synthetic town ({tracks.plan.name.replace('_', ' ')}): ego {turn}"
            f"{', stops' if facts['stop'] else ''}; {_count(len(tracks.cut_ins), 'cut-in')}, "
            f"{_count(n_cross, 'pedestrian')} crossing"
        )
        tables.add_scene(config, i, name, description, log, timestamps, calibration, ann, tracks)
        if texture is not None:
            t_render = time.perf_counter()
            cams = scene_cameras(np.random.default_rng([config.seed, i, 7919]), config.camera_size)
            shots = render_scene(out, log[2], texture, cams, tracks, ann, timestamps)
            tables.add_cameras(config, i, cams, shots, *config.camera_size)
            render_s += time.perf_counter() - t_render
        stats.update(
            cut_ins=len(tracks.cut_ins),
            crossing_pedestrians=n_cross,
            lane_changes=tracks.lane_changes,
            dropped=tracks.dropped,
            forced_single=int(ann.forced_single),
            forced_gap=int(ann.forced_gap),
            zero_lidar=int((ann.lidar_pts == 0).sum()),
            **{split: 1},
        )
        within50.append(np.bincount(ann.keyframe[ann.distance <= 50.0], minlength=len(timestamps)))
        categories.update(tracks.categories[a] for a in np.unique(ann.actor))
        ego_facts.append(facts)
        plans[tracks.plan.name] += 1
        if progress:
            print(f"scene {i + 1}/{len(names)} {name} ({split}): {description}", file=sys.stderr)
    rows = tables.rows
    counts = {k: len(v) for k, v in rows.items()}
    counts.update(
        attribute=8,
        category=23,
        visibility=4,
        sensor=1 + len(CAMERA_SENSOR_TOKEN) * config.cameras,
        map=len(LOCATIONS),
    )
    summary = {
        "version": config.version,
        "location": config.location,
        "seed": config.seed,
        "density": config.density,
        "blocks": list(config.blocks),
        "scenes": config.scenes,
        "splits": {"train": stats["train"], "val": stats["val"]},
        "counts": dict(sorted(counts.items())),
        "cut_ins": stats["cut_ins"],
        "cut_ins_per_scene": round(stats["cut_ins"] / config.scenes, 2),
        "crossing_pedestrians": stats["crossing_pedestrians"],
        "mean_actors_within_50m": round(float(np.mean(np.concatenate(within50))), 2),
        "single_annotation_instances": sum(
            1 for r in rows["instance"] if r["nbr_annotations"] == 1
        ),
        "nan_velocity_annotations": _nan_velocity(rows),
        "zero_lidar_annotations": stats["zero_lidar"],
        "lane_changes": stats["lane_changes"],
        "dropped_overlapping_actors": stats["dropped"],
        "ego": {
            "left_turns": sum(f["left"] for f in ego_facts),
            "right_turns": sum(f["right"] for f in ego_facts),
            "straight": sum(not (f["left"] or f["right"]) for f in ego_facts),
            "stops": sum(f["stop"] for f in ego_facts),
            "speed_ups": sum(f["speed_up"] for f in ego_facts),
            "slow_downs": sum(f["slow_down"] for f in ego_facts),
            "max_speed_mps": round(max(f["max_speed"] for f in ego_facts), 2),
            "mean_speed_mps": round(float(np.mean([f["mean_speed"] for f in ego_facts])), 2),
        },
        "plans": {p.name: plans[p.name] for p in PLANS if plans[p.name]},
        "instances_per_category": dict(sorted(categories.items())),
        "map": {
            k: len(v)
            for k, v in sorted(town_obj.items())
            if isinstance(v, (list, dict)) and k != "canvas_edge"
        },
        "seconds": round(time.perf_counter() - t0, 3),
    }
    if texture is not None:
        images = sum(1 for r in rows["sample_data"] if r["fileformat"] == "jpg")
        summary["cameras"] = {
            "images": images,
            "size": list(config.camera_size),
            "render_seconds": round(render_s, 3),
            "images_per_s": round(images / max(render_s, 1e-9), 1),
        }
    return tables, town_obj, summary


def write_dataroot(
    out: str | Path, config: SynthConfig = DEFAULT_CONFIG, progress: bool = False
) -> dict:
    """Write the dataroot into ``out`` (created; files of an earlier run are overwritten).

    Returns the summary: table counts, scenes per split, cut-ins, crossing pedestrians, the mean
    number of annotated actors within 50 m of the ego per keyframe, ego manoeuvres, timings."""
    t0 = time.perf_counter()
    out = Path(out)
    tables, town_obj, summary = generate(config, progress, out)
    version_dir = out / config.version
    expansion = out / "maps" / "expansion"
    version_dir.mkdir(parents=True, exist_ok=True)
    expansion.mkdir(parents=True, exist_ok=True)
    rows = tables.rows
    map_rows = []
    for loc in LOCATIONS:
        tok = token("riskworld-synth", "map", loc)
        map_rows.append(
            {
                "category": "semantic_prior",
                "filename": f"maps/{tok}.png",
                "log_tokens": [r["token"] for r in rows["log"] if r["location"] == loc],
                "token": tok,
            }
        )
        (out / "maps" / f"{tok}.png").write_bytes(_png())
        _write_map(expansion / f"{loc}.json", town_obj if loc == config.location else stub_map(loc))
    fixed = {
        "attribute": attribute_records(),
        "category": category_records(),
        "visibility": visibility_records(),
        "sensor": [{"channel": "LIDAR_TOP", "modality": "lidar", "token": LIDAR_SENSOR_TOKEN}]
        + [
            {"channel": c, "modality": "camera", "token": t}
            for c, t in CAMERA_SENSOR_TOKEN.items()
            if config.cameras
        ],
        "map": map_rows,
    }
    for name, records in {**rows, **fixed}.items():
        _write_table(version_dir / f"{name}.json", records)
    summary["dataroot"] = str(out)
    images = list(out.glob("samples/CAM_*/*.jpg")) if config.cameras else []
    summary["bytes"] = sum(
        p.stat().st_size for p in [*out.rglob("*.json"), *(out / "maps").glob("*.png"), *images]
    )
    summary["seconds"] = round(time.perf_counter() - t0, 3)
    return summary
