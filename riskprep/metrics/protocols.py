"""The protocols as named choices: one `ProtocolChoice` axis per way the published code bases differ
(aggregation, obstacles, collision test, GT-collision mask, samples), the registry
`PROTOCOL_CHOICES` with the ``vad`` / ``sparsedrive`` / ``uniad`` aliases, and the constants every
protocol shares (horizons, the ego rectangle, VAD's and UniAD's classes)."""

from __future__ import annotations

import dataclasses
import typing
from dataclasses import dataclass
from typing import Literal

from riskprep.choices import check_choices
from riskprep.errors import InputError

HORIZONS = {"1s": 2, "2s": 4, "3s": 6}


EGO_LENGTH, EGO_WIDTH, EGO_OFFSET = 4.084, 1.85, 0.5


VAD_CLASSES = frozenset(
    {
        "human.pedestrian.adult",
        "human.pedestrian.child",
        "human.pedestrian.construction_worker",
        "human.pedestrian.police_officer",
        "vehicle.bicycle",
        "vehicle.bus.bendy",
        "vehicle.bus.rigid",
        "vehicle.car",
        "vehicle.construction",
        "vehicle.motorcycle",
        "vehicle.trailer",
        "vehicle.truck",
    }
)
"""VAD's human {2..8} and vehicle {14..23} indices of the lidarseg table, minus what mmdet3d's
NameMapping drops before (ambulance, police car, personal mobility, stroller, wheelchair)."""


UNIAD_CLASSES = frozenset(
    {
        "vehicle.car",
        "vehicle.truck",
        "vehicle.construction",
        "vehicle.bus.bendy",
        "vehicle.bus.rigid",
        "vehicle.trailer",
        "vehicle.motorcycle",
        "vehicle.bicycle",
    }
)
"""UniAD's occupancy vehicle classes (car, truck, construction_vehicle, bus, trailer,
motorcycle, bicycle)."""


Aggregation = Literal["mean_up_to_t", "value_at_t"]
"""How the per-step values of a sample become its 1 / 2 / 3 s values: the mean over the steps up to
each horizon (VAD, SparseDrive), or the value at the horizon's step 2 / 4 / 6 (UniAD)."""


Obstacles = Literal[
    "current_boxes_propagated_vad", "future_boxes_with_points", "future_vehicle_boxes"
]
"""Which boxes are obstacles at a future step: the current keyframe's boxes of VAD's classes with
lidar points > 0 and centre inside x in (-15, 15), y in (-30, 30), moved along their GT future
with the current size (VAD); every box annotated at that keyframe with lidar points > 0
(SparseDrive); the vehicle boxes (`UNIAD_CLASSES`) annotated at that keyframe, no lidar-point
filter (UniAD)."""


Collision = Literal["raster_vad", "polygon", "raster_uniad"]
"""How the ego meets an obstacle: the 32-cell footprint on VAD's 200 x 200 raster (``cv2.fillPoly``
boxes, row = round((50 - y) / 0.5)); exact polygon intersection of the 4.084 x 1.85 m rectangle
at the SparseDrive heading (shapely); the 32-cell footprint on UniAD's raster
(row = round((y + 50) / 0.5), missing future frames filled occupied)."""


Samples = Literal["complete_future", "all_gt_masked"]
"""Which samples count: those with a complete 6-keyframe future (VAD, SparseDrive), or all, with
the GT mask: a missing future step has L2 0 and never collides nor leaves the road (UniAD)."""


@dataclass(frozen=True)
class ProtocolChoice:
    """A planning-metric protocol as the combination of its named choices (one per axis).

    Attributes:
        aggregation: `Aggregation`.
        obstacles: `Obstacles`.
        collision: `Collision`.
        gt_collision_mask: a step counts only if the GT does not collide (``obj_box_col``, every
            published protocol); False counts every step where the prediction collides.
        samples: `Samples`.
    """

    aggregation: Aggregation
    obstacles: Obstacles
    collision: Collision
    gt_collision_mask: bool
    samples: Samples

    def __post_init__(self) -> None:
        check_choices(self)
        if not isinstance(self.gt_collision_mask, bool):
            raise InputError(
                f"ProtocolChoice.gt_collision_mask must be a bool, got {self.gt_collision_mask!r}"
            )

    @property
    def name(self) -> str:
        """The descriptive name: ``<collision>_<obstacles>_<aggregation>_<mask>_<samples>`` from
        `NAME_PARTS` (e.g. ``vadraster_current_mean_masked_complete`` for VAD's choices)."""
        return "_".join(
            NAME_PARTS[v]
            for v in (
                self.collision,
                self.obstacles,
                self.aggregation,
                "masked" if self.gt_collision_mask else "unmasked",
                self.samples,
            )
        )

    def describe(self) -> str:
        """One line naming every choice."""
        return (
            f"{self.collision} collision, {self.obstacles} obstacles, {self.aggregation}, "
            f"{'GT-collision mask' if self.gt_collision_mask else 'no GT-collision mask'}, "
            f"{self.samples} samples"
        )


NAME_PARTS = {
    "raster_vad": "vadraster",
    "polygon": "polygon",
    "raster_uniad": "uniadraster",
    "current_boxes_propagated_vad": "current",
    "future_boxes_with_points": "lidar",
    "future_vehicle_boxes": "vehicles",
    "mean_up_to_t": "mean",
    "value_at_t": "at",
    "masked": "masked",
    "unmasked": "unmasked",
    "complete_future": "complete",
    "all_gt_masked": "all",
}
"""The word of each choice in a descriptive protocol name (`ProtocolChoice.name`)."""


_VAD = ProtocolChoice(
    "mean_up_to_t", "current_boxes_propagated_vad", "raster_vad", True, "complete_future"
)


_SPARSEDRIVE = ProtocolChoice(
    "mean_up_to_t", "future_boxes_with_points", "polygon", True, "complete_future"
)


_UNIAD = ProtocolChoice("value_at_t", "future_vehicle_boxes", "raster_uniad", True, "all_gt_masked")


_EXTRAS = (
    # aggregation: VAD at the horizon; UniAD averaged up to it
    dataclasses.replace(_VAD, aggregation="value_at_t"),
    dataclasses.replace(_UNIAD, aggregation="mean_up_to_t"),
    # obstacles: VAD's raster on SparseDrive's boxes (= collision: SparseDrive on VAD's raster)
    dataclasses.replace(_VAD, obstacles="future_boxes_with_points"),
    # collision: VAD's obstacles as polygons
    dataclasses.replace(_VAD, collision="polygon"),
    # GT-collision mask off
    dataclasses.replace(_VAD, gt_collision_mask=False),
    dataclasses.replace(_SPARSEDRIVE, gt_collision_mask=False),
    # samples: UniAD on the complete futures only; SparseDrive on every sample, GT-masked
    dataclasses.replace(_UNIAD, samples="complete_future"),
    dataclasses.replace(_SPARSEDRIVE, samples="all_gt_masked"),
)


ALIASES = ("vad", "sparsedrive", "uniad")
"""The published protocols, names of their exact combinations in `PROTOCOL_CHOICES`."""


PROTOCOL_CHOICES: dict[str, ProtocolChoice] = {
    "vad": _VAD,
    "sparsedrive": _SPARSEDRIVE,
    "uniad": _UNIAD,
    **{c.name: c for c in _EXTRAS},
}
"""Every registered protocol: the published aliases, then combinations under their descriptive
names (at least one per axis that differs from an alias in that choice only)."""


Protocol = Literal[
    "vad",
    "sparsedrive",
    "uniad",
    "vadraster_current_at_masked_complete",
    "uniadraster_vehicles_mean_masked_all",
    "vadraster_lidar_mean_masked_complete",
    "polygon_current_mean_masked_complete",
    "vadraster_current_mean_unmasked_complete",
    "polygon_lidar_mean_unmasked_complete",
    "uniadraster_vehicles_at_masked_complete",
    "polygon_lidar_mean_masked_all",
]
"""A planning-metric protocol (the keys of `PROTOCOLS` and `PROTOCOL_CHOICES`)."""


PDMS = "pdms"
"""The NAVSIM-style PDM score (`riskprep.metrics.pdms`): a protocol of ``eval-plan`` that is no
`ProtocolChoice` (no L2 / CR), scored on the samples with a complete future."""

PROTOCOLS: dict[str, str] = {
    "vad": "VAD / ST-P3 (raster, current boxes propagated, 32-cell footprint)",
    "sparsedrive": "SparseDrive / DiffusionDrive (polygons, every future box with lidar points)",
    "uniad": "UniAD (vehicle raster per future frame, value at the horizon over all samples)",
    **{name: c.describe() for name, c in PROTOCOL_CHOICES.items() if name not in ALIASES},
}
"""L2 / CR protocol name -> one line (every `PROTOCOL_CHOICES` entry)."""

PLAN_PROTOCOLS: dict[str, str] = {
    **PROTOCOLS,
    PDMS: "NAVSIM-style PDM score: NC x DAC x (5 EP + 5 TTC + 2 C) / 12 at 10 Hz over 3 s",
}
"""What ``riskprep eval-plan --protocol`` takes: `PROTOCOLS`, then `PDMS`."""

if tuple(PROTOCOL_CHOICES) != typing.get_args(Protocol):  # the Literal spells the registry out
    raise AssertionError(f"Protocol {typing.get_args(Protocol)} != {tuple(PROTOCOL_CHOICES)}")


def protocol_choice(protocol: str) -> ProtocolChoice:
    """The choices of a registered L2 / CR protocol, or `InputError` listing the names."""
    if protocol not in PROTOCOL_CHOICES:
        known = ", ".join(PROTOCOL_CHOICES)
        also = f" (and {PDMS}, which has no L2 / CR choices)" if protocol == PDMS else ""
        raise InputError(f"protocol must be one of {known}{also}, got {protocol!r}")
    return PROTOCOL_CHOICES[protocol]


def check_protocol(protocol: str) -> None:
    """`InputError` unless ``protocol`` is a key of `PLAN_PROTOCOLS`."""
    if protocol not in PLAN_PROTOCOLS:
        raise InputError(f"protocol must be one of {', '.join(PLAN_PROTOCOLS)}, got {protocol!r}")


def samples_rule(protocol: str) -> str:
    """Which samples ``protocol`` scores (a `Samples` choice): the complete futures for `PDMS`."""
    return "complete_future" if protocol == PDMS else protocol_choice(protocol).samples
