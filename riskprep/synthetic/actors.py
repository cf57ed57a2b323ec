"""Actor classes: nuScenes category, mean box size and driving behaviour, and the category mixes.

Sizes are ``(width, length, height)`` in metres (the nuScenes ``size`` order), close to the
nuScenes per-class means; each instance scales its class size by a few percent.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class ActorClass:
    """One kind of actor.

    Attributes:
        category: nuScenes category name.
        size: mean (width, length, height), m.
        speed: desired-speed range (low, high), m/s (0 for objects that never move).
        accel: maximum acceleration, m/s^2.
        decel: comfortable deceleration, m/s^2.
        headway: desired time headway, s.
    """

    category: str
    size: tuple[float, float, float]
    speed: tuple[float, float] = (0.0, 0.0)
    accel: float = 1.5
    decel: float = 2.5
    headway: float = 1.3


CAR = ActorClass("vehicle.car", (1.95, 4.62, 1.73), (10.5, 14.0), 1.6, 2.6, 1.3)
TRUCK = ActorClass("vehicle.truck", (2.50, 6.90, 2.85), (9.0, 12.0), 1.0, 2.0, 1.7)
BUS = ActorClass("vehicle.bus.rigid", (2.95, 11.20, 3.50), (8.5, 11.0), 0.9, 1.8, 1.8)
MOTORCYCLE = ActorClass("vehicle.motorcycle", (0.77, 2.11, 1.47), (11.5, 14.5), 2.2, 3.0, 1.1)
POLICE = ActorClass("vehicle.emergency.police", (2.00, 5.00, 1.90), (11.0, 14.0), 1.8, 2.8, 1.2)
AMBULANCE = ActorClass(
    "vehicle.emergency.ambulance", (2.30, 6.30, 2.60), (11.0, 14.0), 1.4, 2.5, 1.4
)
BICYCLE = ActorClass("vehicle.bicycle", (0.60, 1.70, 1.28), (3.5, 6.0), 0.8, 1.5, 1.5)
CONSTRUCTION = ActorClass("vehicle.construction", (2.45, 6.40, 3.20))
ADULT = ActorClass("human.pedestrian.adult", (0.67, 0.73, 1.76), (1.0, 1.6))
CHILD = ActorClass("human.pedestrian.child", (0.52, 0.52, 1.38), (0.9, 1.4))
WORKER = ActorClass("human.pedestrian.construction_worker", (0.70, 0.74, 1.78), (0.6, 1.0))
POLICE_OFFICER = ActorClass("human.pedestrian.police_officer", (0.70, 0.72, 1.80), (1.0, 1.4))
STROLLER = ActorClass("human.pedestrian.stroller", (0.60, 0.95, 1.15), (0.8, 1.2))
WHEELCHAIR = ActorClass("human.pedestrian.wheelchair", (0.75, 1.05, 1.30), (0.7, 1.1))
SCOOTER = ActorClass("human.pedestrian.personal_mobility", (0.60, 1.20, 1.70), (2.0, 3.5))
BARRIER = ActorClass("movable_object.barrier", (2.50, 0.50, 1.00))
CONE = ActorClass("movable_object.trafficcone", (0.41, 0.41, 1.07))
PUSHABLE = ActorClass("movable_object.pushable_pullable", (0.62, 0.70, 1.10))

TRAFFIC_MIX: tuple[tuple[ActorClass, float], ...] = (
    (CAR, 0.83),
    (TRUCK, 0.07),
    (BUS, 0.03),
    (MOTORCYCLE, 0.05),
    (POLICE, 0.015),
    (AMBULANCE, 0.005),
)
"""Moving traffic (the ego's cut-in vehicles are cars or motorcycles)."""
PARKED_MIX: tuple[tuple[ActorClass, float], ...] = ((CAR, 0.93), (TRUCK, 0.05), (POLICE, 0.02))
WALKER_MIX: tuple[tuple[ActorClass, float], ...] = (
    (ADULT, 0.89),
    (CHILD, 0.05),
    (STROLLER, 0.015),
    (WHEELCHAIR, 0.01),
    (SCOOTER, 0.02),
    (POLICE_OFFICER, 0.015),
)

CYCLE_CATEGORIES = ("vehicle.bicycle", "vehicle.motorcycle")
"""Categories whose attributes are ``cycle.with_rider`` / ``cycle.without_rider``."""


def pick(mix: tuple[tuple[ActorClass, float], ...], rng: np.random.Generator) -> ActorClass:
    """A class drawn from a weighted mix."""
    w = np.array([p for _, p in mix])
    return mix[int(rng.choice(len(mix), p=w / w.sum()))][0]


def instance_size(cls: ActorClass, rng: np.random.Generator) -> tuple[float, float, float]:
    """The class size scaled by a factor in [0.92, 1.08] (height independently), m."""
    f, fh = rng.uniform(0.92, 1.08, size=2)
    w, length, h = cls.size
    return round(w * f, 3), round(length * f, 3), round(h * fh, 3)
