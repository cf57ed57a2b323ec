"""Configuration of the synthetic town dataset and the fixed timing constants of its scenes."""

from __future__ import annotations

from dataclasses import dataclass

from riskprep.errors import InputError

LOCATIONS = (
    "singapore-onenorth",
    "singapore-hollandvillage",
    "singapore-queenstown",
    "boston-seaport",
)
"""The four nuScenes map names; nuscenes-devkit accepts no other."""

VERSIONS = ("v1.0-trainval", "v1.0-mini")

KEYFRAMES = 40
"""Keyframes (samples) per scene."""
KEYFRAME_DT = 0.5
"""Nominal keyframe spacing, seconds (2 Hz)."""
SIM_DT = 0.1
"""Internal simulation step, seconds (10 Hz)."""
STEPS_PER_KEYFRAME = 5
SIM_STEPS = (KEYFRAMES - 1) * STEPS_PER_KEYFRAME + 2
"""Simulated states per scene: t = 0 .. 19.6 s, one step beyond the last keyframe for its jitter."""
KEYFRAME_JITTER_US = 4000
"""Keyframe timestamps deviate from the 0.5 s grid by at most this many microseconds."""


@dataclass(frozen=True)
class SynthConfig:
    """What to generate.

    Attributes:
        scenes: number of 20 s scenes (40 keyframes each).
        seed: seed of every random choice; the same config gives byte-identical files.
        density: actor density scale. 1.0 is nuScenes-like: about 40 annotated actors (all
            categories) within 50 m of the ego on average. 0 gives an empty town except the ego.
        version: ``"v1.0-trainval"`` (scene names from the devkit's ``train`` / ``val`` lists) or
            ``"v1.0-mini"`` (at most 10 scenes, names from ``mini_train`` / ``mini_val``).
        blocks: intersection grid ``(columns, rows)``, each at least 2. ``(6, 4)`` or more is the
            "large map" of the benchmarks.
        location: the nuScenes map name the town is written as (one of `LOCATIONS`).
        val_fraction: fraction of the scenes named from the val split (rounded; at least one
            train and one val scene when ``scenes >= 2``).
        block_m: distance between neighbouring intersection centres, metres (default 140).
        arm_m: length of the roads leaving the grid at its border, metres (default 150).
        annotation_range_m: objects are annotated within this distance of the ego, metres (70,
            like nuScenes).
        cameras: render the six nuScenes cameras at every keyframe (`riskprep.synthetic.cameras`)
            and write them as CAM_* sample_data with JPEGs under ``samples/``; off by default (it
            is the slow part of a build: see docs/cameras.md for images per second).
        camera_size: rendered image size (width, height), pixels; the intrinsics are nuScenes'
            1600 x 900 ones scaled to it (default 800 x 450, half size).
    """

    scenes: int = 8
    seed: int = 0
    density: float = 0.5
    version: str = "v1.0-trainval"
    blocks: tuple[int, int] = (2, 2)
    location: str = "boston-seaport"
    val_fraction: float = 0.25
    block_m: float = 140.0
    arm_m: float = 150.0
    annotation_range_m: float = 70.0
    cameras: bool = False
    camera_size: tuple[int, int] = (800, 450)

    def __post_init__(self) -> None:
        if self.version not in VERSIONS:
            raise InputError(f"version must be one of {VERSIONS}, got {self.version!r}")
        if self.location not in LOCATIONS:
            raise InputError(f"location must be one of {LOCATIONS}, got {self.location!r}")
        limit = 10 if self.version == "v1.0-mini" else 850
        if not 1 <= self.scenes <= limit:
            raise InputError(f"scenes must be in 1..{limit} for {self.version}, got {self.scenes}")
        if len(self.blocks) != 2 or min(self.blocks) < 2:
            raise InputError(f"blocks must be (columns, rows) with both >= 2, got {self.blocks}")
        if not 0.0 <= self.density <= 3.0:
            raise InputError(f"density must be in [0, 3], got {self.density}")
        if not 0.0 <= self.val_fraction <= 1.0:
            raise InputError(f"val_fraction must be in [0, 1], got {self.val_fraction}")
        if not 100.0 <= self.block_m <= 400.0:
            raise InputError(f"block_m must be in [100, 400] m, got {self.block_m}")
        if not 120.0 <= self.arm_m <= 400.0:
            raise InputError(f"arm_m must be in [120, 400] m, got {self.arm_m}")
        if len(self.camera_size) != 2 or not all(32 <= int(v) <= 3200 for v in self.camera_size):
            raise InputError(
                f"camera_size must be (width, height) in 32..3200 pixels, got {self.camera_size}"
            )
        if not 20.0 <= self.annotation_range_m <= 150.0:
            raise InputError(
                f"annotation_range_m must be in [20, 150] m, got {self.annotation_range_m}"
            )
