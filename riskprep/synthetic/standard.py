"""The fixed nuScenes v1.0 tables: the 23 categories, the 8 attributes, the 4 visibility levels.

Category tokens and descriptions are those of the real v1.0 ``category.json``; attribute tokens are
md5 digests of the attribute names (the synthetic data need not match the real attribute tokens,
only resolve).
"""

from __future__ import annotations

from .tokens import token

CATEGORIES: tuple[tuple[str, str, str], ...] = (
    ("human.pedestrian.adult", "1fa93b757fc74fb197cdd60001ad8abf", "Adult subcategory."),
    ("human.pedestrian.child", "b1c6de4c57f14a5383d9f963fbdcb5cb", "Child subcategory."),
    (
        "human.pedestrian.wheelchair",
        "b2d7c6c701254928a9e4d6aac9446d79",
        "Wheelchairs. If a person is in the wheelchair, include in the annotation.",
    ),
    (
        "human.pedestrian.stroller",
        "6a5888777ca14867a8aee3fe539b56c4",
        "Strollers. If a person is in the stroller, include in the annotation.",
    ),
    (
        "human.pedestrian.personal_mobility",
        "403fede16c88426885dd73366f16c34a",
        "A small electric or self-propelled vehicle, e.g. skateboard, segway, or scooters, on "
        "which the person typically travels in a upright position. Driver and (if applicable) "
        "rider should be included in the bounding box along with the vehicle.",
    ),
    ("human.pedestrian.police_officer", "bb867e2064014279863c71a29b1eb381", "Police officer."),
    (
        "human.pedestrian.construction_worker",
        "909f1237d34a49d6bdd27c2fe4581d79",
        "Construction worker",
    ),
    (
        "animal",
        "63a94dfa99bb47529567cd90d3b58384",
        "All animals, e.g. cats, rats, dogs, deer, birds.",
    ),
    (
        "vehicle.car",
        "fd69059b62a3469fbaef25340c0eab7f",
        "Vehicle designed primarily for personal use, e.g. sedans, hatch-backs, wagons, vans, "
        "mini-vans, SUVs and jeeps. If the vehicle is designed to carry more than 10 people use "
        "vehicle.bus. If it is primarily designed to haul cargo use vehicle.truck.",
    ),
    (
        "vehicle.motorcycle",
        "dfd26f200ade4d24b540184e16050022",
        "Gasoline or electric powered 2-wheeled vehicle designed to move rapidly (at the speed of"
        " standard cars) on the road surface. This category includes all motorcycles, vespas and "
        "scooters.",
    ),
    (
        "vehicle.bicycle",
        "fc95c87b806f48f8a1faea2dcc2222a4",
        "Human or electric powered 2-wheeled vehicle designed to travel at lower speeds either on"
        " road surface, sidewalks or bike paths.",
    ),
    (
        "vehicle.bus.bendy",
        "003edbfb9ca849ee8a7496e9af3025d4",
        "Bendy bus subcategory. Annotate each section of the bendy bus individually.",
    ),
    ("vehicle.bus.rigid", "fedb11688db84088883945752e480c2c", "Rigid bus subcategory."),
    (
        "vehicle.truck",
        "6021b5187b924d64be64a702e5570edf",
        "Vehicles primarily designed to haul cargo including pick-ups, lorrys, trucks and semi-"
        "tractors. Trailers hauled after a semi-tractor should be labeled as vehicle.trailer",
    ),
    (
        "vehicle.construction",
        "5b3cd6f2bca64b83aa3d0008df87d0e4",
        "Vehicles primarily designed for construction. Typically very slow moving or stationary. "
        "Cranes and extremities of construction vehicles are only included in annotations if they"
        " interfere with traffic. Trucks used to haul rocks or building materials are considered "
        "vehicle.truck rather than construction vehicles.",
    ),
    ("vehicle.emergency.ambulance", "732cce86872640628788ff1bb81006d4", "All types of ambulances."),
    (
        "vehicle.emergency.police",
        "7b2ff083a64e4d53809ae5d9be563504",
        "All types of police vehicles including police bicycles and motorcycles.",
    ),
    (
        "vehicle.trailer",
        "90d0f6f8e7c749149b1b6c3a029841a8",
        "Any vehicle trailer, both for trucks, cars and bikes.",
    ),
    (
        "movable_object.barrier",
        "653f7efbb9514ce7b81d44070d6208c1",
        "Temporary road barrier placed in the scene in order to redirect traffic. Commonly used "
        "at construction sites. This includes concrete barrier, metal barrier and water barrier. "
        "No fences.",
    ),
    (
        "movable_object.trafficcone",
        "85abebdccd4d46c7be428af5a6173947",
        "All types of traffic cone.",
    ),
    (
        "movable_object.pushable_pullable",
        "d772e4bae20f493f98e15a76518b31d7",
        "Objects that a pedestrian may push or pull. For example dolleys, wheel barrows, garbage-"
        "bins, or shopping carts.",
    ),
    (
        "movable_object.debris",
        "063c5e7f638343d3a7230bc3641caf97",
        "Movable object that is left on the driveable surface that is too large to be driven over"
        " safely, e.g tree branch, full trash bag etc.",
    ),
    (
        "static_object.bicycle_rack",
        "0a30519ee16a4619b4f4acfe2d78fb55",
        "Area or device intended to park or secure the bicycles in a row. It includes all the "
        "bikes parked in it and any empty slots that are intended for parking bikes.",
    ),
)
"""(name, token, description) of the standard 23 v1.0 categories, in the order of the real table."""

ATTRIBUTES: tuple[tuple[str, str], ...] = (
    ("vehicle.moving", "Vehicle is moving."),
    (
        "vehicle.stopped",
        "Vehicle, with a driver/rider in/on it, is currently stationary but has an intent to move.",
    ),
    (
        "vehicle.parked",
        "Vehicle is stationary (usually for longer duration) with no immediate intent to move.",
    ),
    ("cycle.with_rider", "There is a rider on the bicycle or motorcycle."),
    ("cycle.without_rider", "There is NO rider on the bicycle or motorcycle."),
    ("pedestrian.sitting_lying_down", "The human is sitting or lying down."),
    ("pedestrian.standing", "The human is standing."),
    ("pedestrian.moving", "The human is moving."),
)
"""(name, description) of the standard nuScenes attributes."""

VISIBILITY: tuple[tuple[str, str, str], ...] = (
    ("1", "v0-40", "visibility of whole object is between 0 and 40%"),
    ("2", "v40-60", "visibility of whole object is between 40 and 60%"),
    ("3", "v60-80", "visibility of whole object is between 60 and 80%"),
    ("4", "v80-100", "visibility of whole object is between 80 and 100%"),
)
"""(token, level, description) of the four visibility bins."""

CATEGORY_TOKEN: dict[str, str] = {name: tok for name, tok, _ in CATEGORIES}
ATTRIBUTE_TOKEN: dict[str, str] = {name: token("attribute", name) for name, _ in ATTRIBUTES}


def category_records() -> list[dict]:
    """Rows of ``category.json``."""
    return [{"description": d, "name": n, "token": t} for n, t, d in CATEGORIES]


def attribute_records() -> list[dict]:
    """Rows of ``attribute.json``."""
    return [{"description": d, "name": n, "token": ATTRIBUTE_TOKEN[n]} for n, d in ATTRIBUTES]


def visibility_records() -> list[dict]:
    """Rows of ``visibility.json``."""
    return [{"description": d, "level": lv, "token": t} for t, lv, d in VISIBILITY]
