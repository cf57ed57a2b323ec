"""Traffic-signal timing: every intersection serves its four approaches one after another, then
gives pedestrians an all-red "scramble" phase on all four crosswalks.

Phase of approach ``h`` (the heading of the arriving traffic) within one cycle, seconds::

    [h * APPROACH, h * APPROACH + GREEN)          green
    [.. + GREEN, .. + GREEN + AMBER)              amber
    [.. + GREEN + AMBER, (h + 1) * APPROACH)      all red (clearance)
    [4 * APPROACH, CYCLE)                         pedestrians: wait PED_DELAY while the last
                                                  vehicles leave, walk PED_WALK, then clear

Protected phases mean no two vehicle movements through one intersection ever conflict.
"""

from __future__ import annotations

import numpy as np

GREEN = 8.0
"""Green time per approach, s."""
AMBER = 2.0
"""Amber time, s."""
ALL_RED = 1.0
"""All-red clearance after each approach, s."""
APPROACH = GREEN + AMBER + ALL_RED
PED_DELAY = 2.5
"""Start of the pedestrian phase during which the last turning vehicles clear the crosswalks, s."""
PED_WALK = 5.0
"""Pedestrian walk time of the scramble phase, s."""
PED_CLEAR = 16.0
"""Pedestrian clearance after the walk time (vehicles still red), s: a walker starting at the
end of the walk time clears a 22 m crosswalk at `CROSSING_SPEED`."""
CROSSING_SPEED = 1.4
"""Minimum walking speed on crosswalks, m/s (people hurry across)."""
CYCLE = 4 * APPROACH + PED_DELAY + PED_WALK + PED_CLEAR
"""Cycle length, s."""

GO, CAUTION, STOP = 0, 1, 2
"""Vehicle signal states: green, amber, red."""


def cycle_time(offset: np.ndarray | float, t: float) -> np.ndarray:
    """Position in the cycle, s, of intersections with the given ``offset`` at time ``t`` (s)."""
    return np.mod(np.asarray(offset) + t, CYCLE)


def vehicle_state(offset: np.ndarray | float, heading: np.ndarray | int, t: float) -> np.ndarray:
    """`GO` / `CAUTION` / `STOP` for traffic arriving with ``heading`` (0..3) at time ``t``."""
    tau = cycle_time(offset, t) - np.asarray(heading) * APPROACH
    return np.where(
        (tau >= 0) & (tau < GREEN),
        GO,
        np.where((tau >= GREEN) & (tau < GREEN + AMBER), CAUTION, STOP),
    )


def pedestrians_walk(offset: np.ndarray | float, t: float) -> np.ndarray:
    """True where pedestrians may start crossing (the walk part of the scramble phase)."""
    tau = cycle_time(offset, t) - 4 * APPROACH - PED_DELAY
    return (tau >= 0) & (tau < PED_WALK)


def offset_for_green(heading: int, t_green: float) -> float:
    """The intersection offset, s, that turns ``heading``'s signal green at time ``t_green``."""
    return float(np.mod(heading * APPROACH - t_green, CYCLE))
