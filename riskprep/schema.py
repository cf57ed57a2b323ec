"""The per-sample array contract of a risk cache (docs/cache.md).

`sample_arrays(spec)` lists every array a cache stores for one sample: its shape (without the
sample axis), its stored dtype and how to dequantize it. The rasterizer and the labeller produce
exactly these names; the store writes them; the torch dataset reads them. Frames: the planning
frame (current LIDAR_TOP: x right, y forward, metres); rasters ``[..., H, W]`` with row 0 at the
far-forward edge.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from riskprep.spec import CacheSpec

ACTOR_FEATURES = (
    "x",
    "y",
    "cos",
    "sin",
    "vx",
    "vy",
    "length",
    "width",
    "is_vehicle",
    "is_pedestrian",
    "is_cyclist",
)
"""Feature order of ``actors`` (planning frame; velocities in m/s, 0 where unknown)."""

EGO_FEATURES = ("x", "y", "cos", "sin", "vx", "vy")
"""Feature order of ``ego_hist``: lidar-origin position, heading and velocity from pose
differences."""

BOX_FEATURES = ("x", "y", "yaw", "length", "width", "num_lidar_pts")
"""Feature order of ``fut_boxes`` (planning frame; yaw CCW from +x)."""

COMMANDS = ("right", "left", "straight")
"""Command indices (VAD): x of the last valid GT waypoint >= +2 m right, <= -2 m left,
else straight."""


PRIVILEGED_INPUTS: tuple[dict[str, str], ...] = (
    {
        "array": "command",
        "kind": "gt_future",
        "why": "computed from the GT future (the VAD rule: x of the last valid GT waypoint)",
    },
    {
        "array": "candidates",
        "kind": "gt_future",
        "why": "the codebook group is chosen by the command, hence by the GT future; the speed bin "
        "and the constant-speed reference use the current speed from past poses only (no CAN bus)",
    },
    {
        "array": "ego_hist",
        "kind": "ego_status",
        "why": "ego positions, headings and velocities (pose differences) of past keyframes "
        "from the localization poses: no CAN bus, no future",
    },
    {
        "array": "risk_hist",
        "kind": "gt_perception",
        "why": "DRF of the annotated (GT) boxes of past and current keyframes and the HD map; the "
        "ttc channel uses the ego velocity from pose differences",
    },
    {
        "array": "actors",
        "kind": "gt_perception",
        "why": "annotated (GT) boxes and velocities of past and current keyframes",
    },
)
"""What a planner reading these arrays knows beyond the sensors of the current and past frames
(the cache manifest's ``privileged_inputs``; ``riskprep eval-plan --markdown`` names them): the
GT future (``gt_future``), ego status (``ego_status``) or GT perception (``gt_perception``). The
other stored arrays are training targets or metric GT, not inputs."""


QUANTIZED = {"risk_hist": 1.0 / 255.0, "risk_fut": 1.0 / 255.0}
"""Arrays stored as uint8 and their dequantization factor (float value = stored value * factor)."""


@dataclass(frozen=True)
class ArraySpec:
    """One stored per-sample array.

    Attributes:
        shape: shape without the sample axis.
        dtype: stored numpy dtype name.
        scale: dequantization factor (stored value * scale = float value), or None if stored as is.
        doc: content, units and frame.
    """

    shape: tuple[int, ...]
    dtype: str
    scale: float | None
    doc: str


def dequantize(stored: Any, scale: float | None) -> Any:
    """Float value of a stored array, ``stored * scale`` in float32, for a numpy array and for a
    torch tensor alike (riskprep never imports torch; `riskworld_model.data.Batch.to` passes its
    tensors on the device); an array with ``scale`` None is returned as it is."""
    if scale is None:
        return stored
    if isinstance(stored, np.ndarray):
        return stored.astype(np.float32) * np.float32(scale)
    return stored.float().mul_(scale)


def sample_arrays(spec: CacheSpec) -> dict[str, ArraySpec]:
    """The arrays of one sample, in storage order, for a resolved spec."""
    h, w = spec.grid.height, spec.grid.width
    th, t = spec.time.history, spec.time.future
    c, m, cf = len(spec.channels.risk), len(spec.channels.map), len(spec.channels.risk_future)
    k, a, nb = spec.candidates.count, spec.actors.max_actors, spec.actors.max_boxes
    q = QUANTIZED["risk_hist"]
    return {
        "risk_hist": ArraySpec(
            (th, c, h, w),
            "uint8",
            q,
            "DRF channels per history frame, oldest first, N-normalized to [0, 1]",
        ),
        "map_layers": ArraySpec((m, h, w), "uint8", None, "binary map layers, current frame"),
        "ego_hist": ArraySpec(
            (th, 6), "float32", None, "ego lidar-origin history: x, y, cos, sin, vx, vy (m, m/s)"
        ),
        "ego_fut": ArraySpec(
            (t, 3),
            "float64",
            None,
            "GT lidar-origin future x, y (m), yaw (rad); "
            "repeats the last valid step past the scene end",
        ),
        "ego_fut_mask": ArraySpec((t,), "uint8", None, "1 where the future keyframe exists"),
        "command": ArraySpec(
            (), "uint8", None, "0 right, 1 left, 2 straight (VAD rule on the GT future)"
        ),
        "candidates": ArraySpec(
            (k, t, 3),
            "float32",
            None,
            "codebook prototypes of the (speed bin, command) group, then the slow-factor "
            "candidates: x, y (m), heading (rad); order in riskprep.labels",
        ),
        "cand_coll": ArraySpec(
            (k, t),
            "uint8",
            None,
            "1 if the candidate ego footprint overlaps a GT object box (any annotated object, "
            "static ones included) at step t",
        ),
        "cand_coll_mask": ArraySpec(
            (k, t), "uint8", None, "1 where the collision label is defined (future keyframe exists)"
        ),
        "cand_err": ArraySpec(
            (k, 3), "float32", None, "mean L2 to the GT future over steps up to 1/2/3 s (m)"
        ),
        "actors": ArraySpec(
            (a, th, len(ACTOR_FEATURES)),
            "float32",
            None,
            "nearest actors' histories, features ACTOR_FEATURES",
        ),
        "actors_mask": ArraySpec(
            (a, th), "uint8", None, "1 where the actor is annotated at that history frame"
        ),
        "fut_boxes": ArraySpec(
            (nb, t + 1, len(BOX_FEATURES)),
            "float32",
            None,
            "boxes of every annotated object within actors.box_radius at t = 0..T, "
            "features BOX_FEATURES",
        ),
        "fut_boxes_mask": ArraySpec(
            (nb, t + 1), "uint8", None, "1 where the object is annotated at that keyframe"
        ),
        "fut_boxes_class": ArraySpec(
            (nb,),
            "int16",
            None,
            "category code (riskprep.sources.base.CATEGORIES), -1 for empty slots",
        ),
        "occ": ArraySpec((t + 1, h, w), "uint8", None, "any-actor occupancy at t = 0..T"),
        "flow": ArraySpec(
            (t, 2, h, w),
            "float16",
            None,
            "backward rigid-instance displacement (dx, dy) in metres of cells occupied at t "
            "by an instance present at t-1",
        ),
        "flow_mask": ArraySpec((t, h, w), "uint8", None, "1 where flow is defined"),
        "source": ArraySpec(
            (t, h, w), "uint8", None, "cells occupied at t not explained by transport from t-1"
        ),
        "sink": ArraySpec(
            (t, h, w), "uint8", None, "cells occupied at t-1 whose occupant disappears or leaves"
        ),
        "risk_fut": ArraySpec(
            (t, cf, h, w),
            "uint8",
            QUANTIZED["risk_fut"],
            "future DRF channels (channels.risk_future) at t = 1..T, "
            "RiskExpert's pretraining target",
        ),
    }
