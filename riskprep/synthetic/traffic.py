"""Vehicle traffic on the lane graph: ACC/IDM car following, signals, lane changes and cut-ins.

Every vehicle (the ego included) drives along `Path` centre lines with a longitudinal state
(path, s, speed) and follows a route of links chosen at each intersection. One step (`SIM_DT`):

1. Everything a driver must not hit is an *entry* on a path at an arc length: vehicles; a lane
   changer also on its source lane until it has left it; a vehicle that has just entered a
   connector also on the sibling connectors sharing its start; pedestrians on the road on every
   lane whose corridor they are in or walking into.
2. The leader of each vehicle is the nearest entry ahead on its path or, looking ahead
   `LOOKAHEAD` metres, on the next two paths of its route. Red lights (and amber ones the driver
   can still stop for), an exit lane queued too close to leave the exit crosswalk clear, and
   (for a driver who can still stop) another connector into the same exit lane holding a vehicle
   are a standing leader at the stop line (or at the end of the connector).
3. ACC-model acceleration (IDM with the constant-acceleration heuristic) toward the desired
   speed, capped by the turning speed of the coming connector; the advance is clamped so that no
   vehicle's front ever comes within `MIN_GAP` of its leader's rear: followers cannot collide,
   whatever happens ahead. The rules around it keep the clamp from ever having to bite: no
   vehicle brakes harder than `MAX_DECEL` (tested).
4. Lane changes (checked every half second): mandatory when the next movement needs the other
   lane (left turns from lane 0, right turns from lane 1), discretionary behind a slow leader,
   both only into a gap that the new follower accepts and that leaves room to match the new
   leader's speed at `LC_SAFE_DECEL`, and never within `LC_START_CLEAR` of the link's start
   (followers still on the connector behind are not seen); the lateral offset decays smoothly over
   a time that keeps the heading within `MAX_SLIP_DEG`. Vehicles flagged ``cut_in`` ride next to
   the ego a few metres ahead of it and change into its lane when the gap allows, forcing it to
   brake; behind it in its lane they first pull out to overtake.
5. Jaywalkers wait at the curb until the ego approaches (or until a given time) and the crossing
   line is free of vehicles, then cross, pausing when a vehicle body is in their way or a vehicle
   in a lane they are about to block could not stop at `JAY_YIELD_DECEL`.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from . import signals
from .actors import ActorClass
from .pedestrians import WalkerTracks
from .town import (
    BOX,
    CROSSWALK,
    CURB,
    HEADINGS,
    LANE_WIDTH,
    STOP_LINE,
    Town,
    allowed_moves,
    lane_offset,
    move_heading,
    path_pose,
)

LOOKAHEAD = 80.0
"""How far ahead drivers look for leaders, m."""
MIN_GAP = 0.4
"""Bumper gap no follower ever closes, m."""
MAX_DECEL = 8.0
"""Emergency deceleration limit, m/s^2."""
AMBER_DECEL = 3.5
"""Drivers stop at amber if they can with this deceleration, m/s^2."""
TURN_APPROACH_DECEL = 2.0
"""Deceleration drivers plan with toward the turning speed of a coming connector, m/s^2."""
LC_START_CLEAR = 20.0
"""No lane change while the vehicle's rear is this close to its link's start, m: followers on
the connector behind are not yet on the target lane."""
LC_SAFE_DECEL = 3.0
"""A lane changer needs room to match its new leader's speed at this deceleration, m/s^2."""
LANE_CHANGE_S = 3.0
"""Shortest duration of a lane change, s (cut-ins are faster)."""
CUT_IN_S = 2.2
"""Shortest duration of a cut-in, s."""
MAX_SLIP_DEG = (10.0, 14.0)
"""Largest heading change of a lane change / cut-in, deg: slow vehicles change lanes slower."""
CUT_IN_GAP = (4.0, 20.0)
"""Gap between the ego's front and a cutter's rear at which it cuts in, m."""
CUT_IN_TTC = 2.5
"""A cutter slower than the ego leaves it at least this time to collision, s."""
CUT_IN_SPACING = 3.0
"""Minimum time between two cut-ins in front of the ego, s."""
TRACK_GAP = 8.0
"""Where a cutter next to the ego settles before cutting in: gap ahead of the ego's front, m."""
PED_CORRIDOR = 2.8
"""Lateral distance from a lane's centre within which a pedestrian blocks that lane, m."""
JAY_YIELD_DECEL = 4.0
"""A jaywalker steps out only if every vehicle it would block can stop at this deceleration
(m/s^2)."""
PED_MARGIN = 1.5
"""Extra distance drivers keep to a pedestrian, m."""
MOVE_WEIGHTS = {"straight": 0.55, "right": 0.25, "left": 0.20}
"""Route choice at intersections."""
STRAIGHT_ONLY_M = 8.0
"""Vehicles longer than this (buses) only go straight and keep their lane: their rigid box would
sweep the next lane in a turn or a lane change, m."""


@dataclass(frozen=True)
class Vehicle:
    """A vehicle to insert into the simulation.

    Attributes:
        cls: actor class. size: (width, length, height), m.
        path: start path. s: arc length of the box centre on it, m. v: speed, m/s.
        route: links to enter at the next intersections (extended at random when short).
        v_des: desired speed, m/s (0 = never moves). accel, decel: m/s^2. headway: s.
        jam_gap: standstill gap to the leader, m.
        bias: lateral offset from the lane centre line, m, positive left (cyclists ride right).
        lane_changes: may change lanes.
        cut_in: cuts into the ego's lane just ahead of it when it can.
    """

    cls: ActorClass
    size: tuple[float, float, float]
    path: int
    s: float
    v: float
    route: tuple[int, ...]
    v_des: float
    accel: float
    decel: float
    headway: float
    jam_gap: float = 2.0
    bias: float = 0.0
    lane_changes: bool = True
    cut_in: bool = False


@dataclass(frozen=True)
class Jaywalker:
    """A pedestrian crossing a road away from the crosswalks.

    Attributes:
        cls: actor class. size: (width, length, height), m.
        road: road index. road_s: crossing point along the road's canonical direction, m.
        u_from, u_to: start and end offsets across the road (left of canonical), m.
        speed: walking speed, m/s.
        ego_path: the ego lane whose approach triggers the crossing (-1: time trigger).
        ego_s: arc length of the crossing point on ``ego_path``, m.
        t_start: start time for a time trigger, s.
    """

    cls: ActorClass
    size: tuple[float, float, float]
    road: int
    road_s: float
    u_from: float
    u_to: float
    speed: float
    ego_path: int = -1
    ego_s: float = 0.0
    t_start: float = math.inf


@dataclass(frozen=True)
class TrafficTracks:
    """Simulated states; arrays (T, N) with NaN where a vehicle does not exist.

    Attributes:
        x, y: box centre, m. yaw: path heading, rad. speed: m/s.
        vehicles: the inserted vehicles, index = column (the ego is column 0).
        jay_x, jay_y, jay_yaw, jay_speed: jaywalker states (T, J).
        jay_on_road: (T, J) bool, inside the curbs.
        jaywalkers: the inserted jaywalkers, index = column of the ``jay_*`` arrays.
        cut_ins: (time s, vehicle, gap m) of lane changes into the ego's lane just ahead of it.
        lane_changes: number of lane changes started.
    """

    x: np.ndarray
    y: np.ndarray
    yaw: np.ndarray
    speed: np.ndarray
    vehicles: tuple[Vehicle, ...]
    jay_x: np.ndarray
    jay_y: np.ndarray
    jay_yaw: np.ndarray
    jay_speed: np.ndarray
    jay_on_road: np.ndarray
    jaywalkers: tuple[Jaywalker, ...]
    cut_ins: tuple[tuple[float, int, float], ...]
    lane_changes: int


def _lane_change_time(v: float, shortest: float, max_slip_deg: float) -> float:
    """Duration (s) of a lane change at speed ``v`` (m/s) whose heading stays within
    ``max_slip_deg`` of the lane (the smoothstep's peak lateral speed is 1.5 lane widths per
    duration)."""
    return max(shortest, 1.5 * LANE_WIDTH / (max(v, 1.0) * math.tan(math.radians(max_slip_deg))))


def _acc_model(
    v: np.ndarray,
    v0: np.ndarray,
    gap: np.ndarray,
    vl: np.ndarray,
    a: np.ndarray,
    b: np.ndarray,
    headway: np.ndarray,
    jam: np.ndarray,
) -> np.ndarray:
    """Acceleration (m/s^2) of the ACC model of Kesting & Treiber (IDM blended with the
    constant-acceleration heuristic, leader acceleration taken as 0, coolness 0.99): like IDM,
    but a vehicle cutting in close ahead yet pulling away causes moderate braking, not panic."""
    g = np.maximum(gap, 0.01)
    s_star = jam + np.maximum(0.0, v * headway + v * (v - vl) / (2 * np.sqrt(a * b)))
    idm = a * (1 - (v / np.maximum(v0, 0.01)) ** 4 - (s_star / g) ** 2)
    cah = np.where(vl >= v, 0.0, -((v - vl) ** 2) / (2 * g))
    blend = 0.01 * idm + 0.99 * (cah + b * np.tanh((idm - cah) / b))
    return np.where(idm >= cah, idm, blend)


@dataclass
class _Entries:
    """Sorted obstacle entries of one step."""

    path: np.ndarray
    s: np.ndarray
    half: np.ndarray
    v: np.ndarray
    vehicle: np.ndarray

    def first(self, paths: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Index of the first (lowest s) entry on each of ``paths`` and whether there is one."""
        idx = np.searchsorted(self.path, paths, side="left")
        ok = (paths >= 0) & (idx < len(self.path))
        idx = np.minimum(idx, max(len(self.path) - 1, 0))
        ok &= self.path[idx] == paths if len(self.path) else False
        return idx, ok

    def around(self, path: int, s: float) -> tuple[int, int]:
        """Indices of the entries just behind and just ahead of ``s`` on ``path`` (-1 if none)."""
        lo = int(np.searchsorted(self.path, path, side="left"))
        hi = int(np.searchsorted(self.path, path, side="right"))
        k = lo + int(np.searchsorted(self.s[lo:hi], s, side="left"))
        return (k - 1 if k - 1 >= lo else -1), (k if k < hi else -1)


_INT_COLUMNS = frozenset({"path", "lc_src", "nxt", "nxt2"})
_BOOL_COLUMNS = {"alive": bool, "can_lc": bool, "cut_in": bool}


class TrafficSim:
    """Simulates vehicles and jaywalkers on ``town`` at ``times`` (uniform steps, s)."""

    def __init__(
        self,
        town: Town,
        offsets: np.ndarray,
        walkers: WalkerTracks,
        times: np.ndarray,
        rng: np.random.Generator,
    ) -> None:
        self.town, self.offsets, self.walkers, self.times, self.rng = (
            town,
            offsets,
            walkers,
            times,
            rng,
        )
        self.dt = float(times[1] - times[0])
        g = town.path_arrays()
        self.p_start, self.p_yaw0, self.p_curv, self.p_len, self.p_limit = (
            g["start"],
            g["yaw0"],
            g["curvature"],
            g["length"],
            g["speed_limit"],
        )
        paths = town.paths
        self.p_link = np.array([p.link for p in paths])
        self.p_lane = np.array([p.lane for p in paths])
        self.p_offset = np.array([lane_offset(int(p.lane)) for p in paths], dtype=np.float64)
        self.p_node = np.array([p.node for p in paths])
        self.p_heading = np.array(
            [town.links[p.link].heading if p.link >= 0 else -1 for p in paths]
        )
        self.p_conn = self.p_link < 0
        self.p_exit = np.array(
            [p.successors[0] if p.link < 0 and p.successors else -1 for p in paths]
        )
        approach = (self.p_link >= 0) & (self.p_node >= 0)
        self.p_stop = np.where(approach, self.p_len - (STOP_LINE[0] - BOX), np.inf)
        self.siblings = {
            p.index: tuple(q for q in paths[p.predecessors[0]].successors if q != p.index)
            for p in paths
            if p.link < 0
        }
        self.vehicles: list[Vehicle] = []
        self.routes: list[list[int]] = []
        self.jaywalkers: list[Jaywalker] = []
        self.spawns: list[tuple[int, float]] = []
        self.spawner: Callable[[int], Vehicle | None] | None = None
        self.cut_ins: list[tuple[float, int, float]] = []
        self._last_cut_in = -math.inf
        self.lane_changes = 0
        self._cols: dict[str, np.ndarray] = {}
        self._jay_started = np.zeros(0, dtype=bool)
        self._jay_u = np.zeros(0)
        self._jay_now: list[tuple[int, float, float, float]] = []

    # ----------------------------------------------------------------------------- setup
    def add(self, veh: Vehicle) -> int:
        """Insert a vehicle; returns its column. The first vehicle added is the ego."""
        i = len(self.vehicles)
        self.vehicles.append(veh)
        self.routes.append([] if veh.size[1] > STRAIGHT_ONLY_M else list(veh.route))
        length = veh.size[1]
        row = dict(
            alive=True,
            path=veh.path,
            s=veh.s,
            v=veh.v,
            half=length / 2,
            v_des=veh.v_des,
            accel=veh.accel,
            decel=veh.decel,
            headway=veh.headway,
            jam=veh.jam_gap,
            bias=veh.bias,
            can_lc=veh.lane_changes and length <= STRAIGHT_ONLY_M,
            cut_in=veh.cut_in,
            lat=0.0,
            lc_src=-1,
            lc_off0=0.0,
            lc_t=1.0,
            lc_dur=1.0,
            nxt=-1,
            nxt2=-1,
        )
        for k, val in row.items():
            col = self._cols.get(k)
            if col is None:
                col = np.zeros(
                    16, dtype=_BOOL_COLUMNS.get(k, np.int64 if k in _INT_COLUMNS else np.float64)
                )
            elif i >= len(col):
                col = np.concatenate([col, np.zeros(len(col), dtype=col.dtype)])
            col[i] = val
            self._cols[k] = col
        self._cols["nxt"][i], self._cols["nxt2"][i] = self._successors(i)
        return i

    def add_jaywalker(self, jw: Jaywalker) -> None:
        self.jaywalkers.append(jw)

    def set_spawns(
        self, spawns: list[tuple[int, float]], spawner: Callable[[int], Vehicle | None]
    ) -> None:
        """Entry paths with arrival rates (vehicles/s) and a callable ``path -> Vehicle | None``."""
        self.spawns, self.spawner = spawns, spawner

    # ----------------------------------------------------------------------------- routes
    def _tail_link(self, i: int) -> tuple[int, int]:
        """The link whose end the route continues from, and the lane the vehicle will be in."""
        r = self.routes[i]
        p = int(self._cols["path"][i])
        if r:
            return r[-1], int(self.p_lane[p])
        if self.p_link[p] >= 0:
            return int(self.p_link[p]), int(self.p_lane[p])
        return int(self.p_link[self.town.paths[p].successors[0]]), int(self.p_lane[p])

    def _extend(self, i: int) -> None:
        veh = self.vehicles[i]
        while len(self.routes[i]) < 3:
            link, lane = self._tail_link(i)
            lk = self.town.links[link]
            if lk.nodes[1] < 0:
                return
            if veh.size[1] > STRAIGHT_ONLY_M:
                moves: tuple[str, ...] = ("straight",)
            else:
                moves = allowed_moves(lane) if not veh.lane_changes else tuple(MOVE_WEIGHTS)
            w = np.array([MOVE_WEIGHTS[m] for m in moves])
            move = moves[int(self.rng.choice(len(moves), p=w / w.sum()))]
            self.routes[i].append(self.town.exits[(lk.nodes[1], move_heading(lk.heading, move))])

    def _successors(self, i: int) -> tuple[int, int]:
        """(next path, the one after) along the route; -1 at the map edge or in the wrong lane."""
        p = int(self._cols["path"][i])
        path = self.town.paths[p]
        r = self.routes[i]
        if path.link >= 0:
            if path.node < 0:
                return -1, -1
            self._extend(i)
            c = self.town.connectors.get((p, r[0]), -1) if r else -1
            return (c, self.town.paths[c].successors[0]) if c >= 0 else (-1, -1)
        exit_lane = path.successors[0]
        self._extend(i)
        nxt2 = (
            self.town.connectors.get((exit_lane, r[0]), -1)
            if r and self.p_node[exit_lane] >= 0
            else -1
        )
        return exit_lane, nxt2

    def _replan_straight(self, i: int) -> None:
        """Give up a turn that the vehicle's lane does not allow: go straight instead."""
        p = int(self._cols["path"][i])
        lk = self.town.links[self.p_link[p]]
        self.routes[i] = [self.town.exits[(lk.nodes[1], lk.heading)]]
        self._cols["nxt"][i], self._cols["nxt2"][i] = self._successors(i)

    # ----------------------------------------------------------------------------- stepping
    def run(self) -> TrafficTracks:
        n_t = len(self.times)
        rec: list[tuple[np.ndarray, ...]] = []
        jay = np.full((4, n_t, len(self.jaywalkers)), np.nan)
        jay_road = np.zeros((n_t, len(self.jaywalkers)), dtype=bool)
        self._jay_started = np.zeros(len(self.jaywalkers), dtype=bool)
        self._jay_u = np.array([jw.u_from for jw in self.jaywalkers], dtype=np.float64)
        for k, t in enumerate(self.times):
            rec.append(self._positions())
            jay[:, k], jay_road[k] = self._jaywalker_states(float(t))
            if k + 1 < n_t:
                self._step(k, float(t))
        n = len(self.vehicles)
        out = np.full((4, n_t, n), np.nan)
        for k, (ids, *vals) in enumerate(rec):
            for c, val in enumerate(vals):
                out[c, k, ids] = val
        return TrafficTracks(
            x=out[0],
            y=out[1],
            yaw=out[2],
            speed=out[3],
            vehicles=tuple(self.vehicles),
            jay_x=jay[0],
            jay_y=jay[1],
            jay_yaw=jay[2],
            jay_speed=jay[3],
            jay_on_road=jay_road,
            jaywalkers=tuple(self.jaywalkers),
            cut_ins=tuple(self.cut_ins),
            lane_changes=self.lane_changes,
        )

    def _positions(self) -> tuple[np.ndarray, ...]:
        c = self._cols
        n = len(self.vehicles)
        ids = np.nonzero(c["alive"][:n])[0]
        p = c["path"][ids]
        lateral = c["bias"][ids] + c["lat"][ids]
        x, y, yaw = path_pose(self.p_start[p], self.p_yaw0[p], self.p_curv[p], c["s"][ids], lateral)
        return ids, x, y, yaw, c["v"][ids].copy()

    def _jaywalker_states(self, t: float) -> tuple[np.ndarray, np.ndarray]:
        """(x, y, yaw, speed) and on-road flags of the jaywalkers at ``t``, then one step of
        their walk.

        A jaywalker starts when its trigger fires (the ego about to reach the crossing point, or
        the start time) and no vehicle stands on its crossing line; it pauses while a vehicle
        body is right in its way or a vehicle in a lane it is about to block could not stop
        (`_can_yield`). The walkers on the road are collected as (road, road_s, u, du)
        for the obstacle entries."""
        out = np.full((4, len(self.jaywalkers)), np.nan)
        on_road = np.zeros(len(self.jaywalkers), dtype=bool)
        self._jay_now = []
        c = self._cols
        for j, jw in enumerate(self.jaywalkers):
            direction = math.copysign(1.0, jw.u_to - jw.u_from)
            u = self._jay_u[j]
            if not self._jay_started[j]:
                if jw.ego_path >= 0:
                    v = c["v"][0]
                    gap = jw.ego_s - (c["s"][0] + c["half"][0])
                    go = c["path"][0] == jw.ego_path and 0 < gap < v * v / (2 * 3.0) + 2.0 * v + 6.0
                else:
                    go = t >= jw.t_start
                self._jay_started[j] = (
                    go and self._clear(jw, u, direction, 2.0) and self._can_yield(jw, u, direction)
                )
            moving = (
                self._jay_started[j]
                and direction * (jw.u_to - u) > 0
                and self._clear(jw, u, direction, 0.3)
                and self._can_yield(jw, u, direction)
            )
            r = self.town.roads[jw.road]
            ux, uy = HEADINGS[r.heading]
            out[:, j] = (
                r.start[0] + jw.road_s * ux - u * uy,
                r.start[1] + jw.road_s * uy + u * ux,
                r.heading * math.pi / 2 + direction * math.pi / 2,
                jw.speed if moving else 0.0,
            )
            on_road[j] = abs(u) < CURB
            if on_road[j] and self._jay_started[j]:
                self._jay_now.append((jw.road, jw.road_s, u, direction * jw.speed))
            if moving:
                self._jay_u[j] = u + direction * min(jw.speed * self.dt, abs(jw.u_to - u))
        return out, on_road

    def _road_vehicles(self, jw: Jaywalker) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Vehicles on the jaywalker's road off the connectors: ids, their canonical lateral
        positions (m) and the along-lane position of the jaywalker's line on their lane (m)."""
        c = self._cols
        n = len(self.vehicles)
        ids = np.nonzero(
            c["alive"][:n]
            & (self.p_link[c["path"][:n]] // 2 == jw.road)
            & ~self.p_conn[c["path"][:n]]
        )[0]
        # forward link of the road or not
        sign = np.where(self.p_link[c["path"][ids]] % 2 == 0, 1.0, -1.0)
        s_cross = np.where(sign > 0, jw.road_s, self.town.roads[jw.road].length - jw.road_s)
        centre = sign * (self.p_offset[c["path"][ids]] + c["bias"][ids] + c["lat"][ids])
        return ids, centre, s_cross

    def _can_yield(self, jw: Jaywalker, u: float, direction: float) -> bool:
        """Every vehicle approaching the line in the lanes the walker blocks on stepping out (the
        corridor of `_ped_entries`) can stop short of it at `JAY_YIELD_DECEL`: people do not step
        out in front of a car that cannot stop."""
        ids, centre, s_cross = self._road_vehicles(jw)
        if not len(ids):
            return True
        c = self._cols
        d = direction * (centre - u)
        # the corridor ahead of the walker after this step
        reach = 2.5 * jw.speed + jw.speed * self.dt
        blocked = np.abs(d) < PED_CORRIDOR + np.where(d > 0, reach, 0.0)
        to_line = s_cross - (c["s"][ids] + c["half"][ids]) - (0.5 + PED_MARGIN)
        v = c["v"][ids]
        late = (to_line > -2 * c["half"][ids]) & (to_line < v * v / (2 * JAY_YIELD_DECEL) + MIN_GAP)
        return not bool(np.any(blocked & late))

    def _clear(self, jw: Jaywalker, u: float, direction: float, margin: float) -> bool:
        """No vehicle body within ``margin`` (m, along the road) of the jaywalker's line in the
        next metre of its walk (people do not walk into the side of a car)."""
        ids, centre, s_cross = self._road_vehicles(jw)
        if not len(ids):
            return True
        c = self._cols
        half_w = 1.3  # vehicle half width plus the walker's
        lo, hi = sorted((u, u + direction * 1.0))
        across = (centre + half_w > lo) & (centre - half_w < hi)
        along = np.abs(c["s"][ids] - s_cross) < c["half"][ids] + margin
        return not bool(np.any(across & along))

    def _entries(self, k: int, ids: np.ndarray) -> tuple[_Entries, np.ndarray, np.ndarray]:
        """All obstacle entries of step ``k``, sorted by (path, s); also the rank of every
        vehicle's own entry and the (rank, owner) of lane-change ghost entries."""
        c = self._cols
        path, s, half, v = [c["path"][ids]], [c["s"][ids]], [c["half"][ids]], [c["v"][ids]]
        ghosts = ids[(c["lc_src"][ids] >= 0) & (np.abs(c["lat"][ids]) > 0.8)]
        for col, key in ((path, "lc_src"), (s, "s"), (half, "half"), (v, "v")):
            col.append(c[key][ghosts])
        extra: list[tuple[int, float, float, float]] = []
        early = ids[self.p_conn[c["path"][ids]] & (c["s"][ids] < 10.0)]
        for i in early:
            for q in self.siblings[int(c["path"][i])]:
                extra.append((q, c["s"][i], c["half"][i], c["v"][i]))
        w = self.walkers
        peds = [
            (w.road[k, p], w.road_s[k, p], w.road_u[k, p], w.road_du[k, p])
            for p in np.nonzero(w.road[k] >= 0)[0]
        ]
        for road, road_s, u, du in peds + self._jay_now:
            extra += self._ped_entries(int(road), float(road_s), float(u), float(du))
        if extra:
            ex = np.array(extra, dtype=np.float64)
            path.append(ex[:, 0].astype(np.int64)), s.append(ex[:, 1])
            half.append(ex[:, 2]), v.append(ex[:, 3])
        cat = [np.concatenate(a) for a in (path, s, half, v)]
        cat.append(np.arange(len(cat[0])) < len(ids) + len(ghosts))
        order = np.lexsort((cat[1], cat[0]))
        rank = np.empty(len(order), dtype=np.int64)
        rank[order] = np.arange(len(order))
        ent = _Entries(*(a[order] for a in cat))
        n = len(ids)
        return (
            ent,
            rank[:n],
            np.stack([rank[n : n + len(ghosts)], ghosts])
            if len(ghosts)
            else np.zeros((2, 0), np.int64),
        )

    def _ped_entries(
        self, road: int, road_s: float, u: float, du: float
    ) -> list[tuple[int, float, float, float]]:
        """Entries of a pedestrian on ``road`` on the lanes it blocks (canonical coordinates)."""
        r = self.town.roads[road]
        out = []
        for link, sign in ((2 * road, 1.0), (2 * road + 1, -1.0)):
            for lane in (0, 1):
                centre = sign * lane_offset(lane)
                d = centre - u
                if abs(d) < PED_CORRIDOR or (d * du > 0 and abs(d) < PED_CORRIDOR + 2.5 * abs(du)):
                    s_lane = road_s if sign > 0 else r.length - road_s
                    out.append((self.town.links[link].lanes[lane], s_lane, 0.5 + PED_MARGIN, 0.0))
        return out

    def _leaders(
        self, ids: np.ndarray, ent: _Entries, rank: np.ndarray, ghost: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray]:
        """Bumper gap (m) to, and speed (m/s) of, each vehicle's leader (inf / v_des when free)."""
        c = self._cols
        m = len(ent.path)
        p, s, h = c["path"][ids], c["s"][ids], c["half"][ids]
        gap = np.full(len(ids), np.inf)
        vl = c["v_des"][ids].copy()

        def same_path_leader(r: np.ndarray, own_path: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
            nr = np.minimum(r + 1, m - 1)
            return nr, (r + 1 < m) & (ent.path[nr] == own_path)

        nr, ok = same_path_leader(rank, p)
        gap[ok] = ent.s[nr[ok]] - ent.half[nr[ok]] - (s[ok] + h[ok])
        vl[ok] = ent.v[nr[ok]]
        rem = self.p_len[p] - s - h
        base = rem.copy()
        need = ~ok
        for hop in ("nxt", "nxt2"):
            nxt = c[hop][ids]
            need &= (nxt >= 0) & (base < LOOKAHEAD)
            f, found = ent.first(np.where(need, nxt, -1))
            hit = need & found
            gap[hit] = base[hit] + ent.s[f[hit]] - ent.half[f[hit]]
            vl[hit] = ent.v[f[hit]]
            need &= ~found
            base = base + np.where(nxt >= 0, self.p_len[np.maximum(nxt, 0)], 0.0)
        if ghost.shape[1]:
            gr, owner = ghost
            gnr, gok = same_path_leader(gr, ent.path[gr])
            pos = np.searchsorted(ids, owner)
            g_gap = np.where(
                gok, ent.s[gnr] - ent.half[gnr] - (c["s"][owner] + c["half"][owner]), np.inf
            )
            better = g_gap < gap[pos]
            gap[pos[better]] = g_gap[better]
            vl[pos[better]] = ent.v[gnr[better]]
        # wrong lane for the next movement (not yet replanned): stop at the end of the lane
        stuck = (c["nxt"][ids] < 0) & (self.p_node[p] >= 0) & (rem < 40.0)
        gap = np.where(stuck & (rem < gap), np.maximum(rem, 0.05), gap)
        vl = np.where(stuck & (rem <= gap), 0.0, vl)
        return gap, vl

    def _signal_gaps(self, ids: np.ndarray, t: float, ent: _Entries) -> np.ndarray:
        """Distance (m) from each vehicle's front to where it must stop (inf if nowhere): the stop
        line at red (or amber, if it can stop), and the stop line or the end of the connector when
        the exit lane is queued too close to leave the exit crosswalk clear."""
        c = self._cols
        p, s, h, v = c["path"][ids], c["s"][ids], c["half"][ids], c["v"][ids]
        out = np.full(len(ids), np.inf)
        conn = np.nonzero(self.p_conn[p])[0]
        if len(conn):
            f, found = ent.first(c["nxt"][ids][conn])
            room = 2 * h[conn] + 1.0 + (CROSSWALK[1] - BOX)
            full = found & ent.vehicle[f] & (ent.v[f] < 2.0) & (ent.s[f] - ent.half[f] < room)
            d_end = self.p_len[p[conn]] - (s[conn] + h[conn])
            out[conn[full & (d_end > 0)]] = d_end[full & (d_end > 0)]
        d = self.p_stop[p] - (s + h)
        on = np.isfinite(d) & (d > -0.5)
        if not on.any():
            return out
        pi = p[on]
        state = signals.vehicle_state(self.offsets[self.p_node[pi]], self.p_heading[pi], t)
        can_stop = v[on] ** 2 / (2 * AMBER_DECEL) < d[on] + 1.0
        f, found = ent.first(c["nxt2"][ids][on])
        room = 2 * h[on] + 3.0 + (CROSSWALK[1] - BOX)  # clear of the exit crosswalk
        blocked = (
            found
            & ent.vehicle[f]
            & (ent.v[f] < 2.0)
            & (ent.s[f] - ent.half[f] < room)
            & (d[on] < 25.0)
        )
        merging = self._merge_conflicts(c["nxt"][ids][on])
        must = (
            (state == signals.STOP)
            | ((state == signals.CAUTION) & can_stop)
            | blocked
            | (merging & can_stop)
        )
        out[np.nonzero(on)[0][must]] = np.maximum(d[on][must], 0.05)
        return out

    def _merge_conflicts(self, connectors: np.ndarray) -> np.ndarray:
        """Whether another connector into the same exit lane as each of ``connectors`` holds a
        vehicle: a driver who can still stop waits at the line until it has merged."""
        c = self._cols
        n = len(self.vehicles)
        held = np.unique(c["path"][:n][c["alive"][:n] & self.p_conn[c["path"][:n]]])
        # held connectors per exit lane
        per_exit = np.bincount(self.p_exit[held], minlength=len(self.p_exit))
        others = per_exit[self.p_exit[np.maximum(connectors, 0)]] - np.isin(connectors, held)
        return (connectors >= 0) & self.p_conn[np.maximum(connectors, 0)] & (others > 0)

    def _step(self, k: int, t: float) -> None:
        c = self._cols
        n = len(self.vehicles)
        ids = np.nonzero(c["alive"][:n])[0]
        ent, rank, ghost = self._entries(k, ids)
        gap, vl = self._leaders(ids, ent, rank, ghost)
        stop_gap = self._signal_gaps(ids, t, ent)
        v_now = c["v"][ids]
        late = c["cut_in"][ids] & (stop_gap > np.maximum(35.0, v_now**2 / (2 * AMBER_DECEL) + 10.0))
        stop_gap = np.where(late, np.inf, stop_gap)  # cutters drive on and brake late
        red = stop_gap < gap
        gap = np.where(red, stop_gap, gap)
        vl = np.where(red, 0.0, vl)

        p, s, v = c["path"][ids], c["s"][ids], c["v"][ids]
        a, b, T, s0 = c["accel"][ids], c["decel"][ids], c["headway"][ids], c["jam"][ids]
        rem = self.p_len[p] - s - c["half"][ids]
        nxt = c["nxt"][ids]
        lim_next = np.where(nxt >= 0, self.p_limit[np.maximum(nxt, 0)], np.inf)
        v0 = np.minimum(
            np.minimum(c["v_des"][ids], self.p_limit[p]),
            np.sqrt(lim_next**2 + 2 * TURN_APPROACH_DECEL * np.maximum(rem, 0.0)),
        )
        track = self._tracking(ids)
        v0 = np.where(np.isfinite(track), 1e3, v0)  # a tracking cutter's speed is set by the ego's
        acc = np.minimum(np.clip(_acc_model(v, v0, gap, vl, a, b, T, s0), -MAX_DECEL, a), track)
        v_new = np.maximum(v + acc * self.dt, 0.0)
        ds = 0.5 * (v + v_new) * self.dt
        room = np.maximum(gap - MIN_GAP, 0.0)
        clamp = ds > room
        ds = np.where(clamp, room, ds)
        v_new = np.where(clamp, np.minimum(v_new, room / self.dt), v_new)
        static = c["v_des"][ids] <= 0
        ds[static], v_new[static] = 0.0, 0.0
        c["s"][ids] = s + ds
        c["v"][ids] = v_new

        lc = ids[c["lc_t"][ids] < c["lc_dur"][ids]]
        c["lc_t"][lc] += self.dt
        done = lc[c["lc_t"][lc] >= c["lc_dur"][lc]]
        c["lc_src"][done], c["lat"][done] = -1, 0.0
        going = lc[c["lc_t"][lc] < c["lc_dur"][lc]]
        x = c["lc_t"][going] / c["lc_dur"][going]
        c["lat"][going] = c["lc_off0"][going] * (1 - (3 * x * x - 2 * x**3))

        for i in ids[c["s"][ids] > self.p_len[c["path"][ids]]]:
            self._advance(int(i))
        t_next = t + self.dt
        self._cut_ins(ent, t_next)
        if k % 5 == 0:
            self._lane_changes(ent, t_next)
        self._spawn(ent)

    def _advance(self, i: int) -> None:
        c = self._cols
        while c["s"][i] > self.p_len[c["path"][i]]:
            c["s"][i] -= self.p_len[c["path"][i]]
            n = int(c["nxt"][i])
            if n < 0:
                c["alive"][i] = False
                return
            if not self.p_conn[c["path"][i]]:
                self.routes[i].pop(0)
            # a lane change still under way finishes on the next path, without ghost
            c["lc_src"][i] = -1
            c["path"][i] = n
            c["nxt"][i], c["nxt2"][i] = self._successors(i)

    def _start_lane_change(self, i: int, target: int, duration: float, t: float) -> None:
        c = self._cols
        src = int(c["path"][i])
        c["lc_src"][i], c["path"][i] = src, target
        c["lc_off0"][i] = self.p_offset[src] - self.p_offset[target] + c["lat"][i]
        c["lat"][i], c["lc_t"][i], c["lc_dur"][i] = c["lc_off0"][i], 0.0, duration
        c["nxt"][i], c["nxt2"][i] = self._successors(i)
        self.lane_changes += 1
        if c["alive"][0] and i != 0 and c["path"][0] == target:
            gap = (c["s"][i] - c["half"][i]) - (c["s"][0] + c["half"][0])
            if 0.0 <= gap <= 20.0:
                self.cut_ins.append((round(t, 3), i, round(float(gap), 3)))

    def _gap_ok(self, ent: _Entries, i: int, target: int, mandatory: bool) -> tuple[bool, float]:
        """Whether the gap around vehicle ``i`` on ``target`` is acceptable; also the new leader
        gap."""
        c = self._cols
        s, h, v = c["s"][i], c["half"][i], c["v"][i]
        back, ahead = ent.around(target, s)
        lead_gap = ent.s[ahead] - ent.half[ahead] - (s + h) if ahead >= 0 else np.inf
        closing = max(0.0, v - ent.v[ahead]) if ahead >= 0 else 0.0
        if lead_gap < max(3.0, 0.4 * v) + closing**2 / (2 * LC_SAFE_DECEL):
            return False, lead_gap
        if back >= 0:
            vf = ent.v[back]
            need = max(3.0, 0.6 * vf + 1.5 * max(0.0, vf - v)) * (1.0 if mandatory else 1.6)
            if (s - h) - (ent.s[back] + ent.half[back]) < need:
                return False, lead_gap
        return True, lead_gap

    def _lane_changes(self, ent: _Entries, t: float) -> None:
        c = self._cols
        n = len(self.vehicles)
        ids = np.nonzero(c["alive"][:n] & c["can_lc"][:n] & (c["lc_t"][:n] >= c["lc_dur"][:n]))[0]
        ids = ids[~self.p_conn[c["path"][ids]] & (self.p_node[c["path"][ids]] >= 0)]
        for i in ids:
            i = int(i)
            p = int(c["path"][i])
            lk = self.town.links[self.p_link[p]]
            rem = self.p_len[p] - c["s"][i]
            target = lk.lanes[1 - self.p_lane[p]]
            mandatory = c["nxt"][i] < 0
            if mandatory and rem < 30.0:
                self._replan_straight(i)
                continue
            if mandatory and c["cut_in"][i]:
                # a cutter waits for its chance next to the ego (`_cut_ins`) or goes straight
                continue
            duration = _lane_change_time(c["v"][i], LANE_CHANGE_S, MAX_SLIP_DEG[0])
            if (
                rem < max(30.0, c["v"][i] * duration + 10.0)
                or c["s"][i] - c["half"][i] < LC_START_CLEAR
            ):
                continue  # near the link's start, followers still on a connector are not seen
            if not mandatory:
                _, ahead = ent.around(p, c["s"][i] + 1e-6)
                if ahead < 0:
                    continue
                gap = ent.s[ahead] - ent.half[ahead] - (c["s"][i] + c["half"][i])
                slow = ent.v[ahead] < c["v_des"][i] - 2.5
                next_ok = (
                    self.town.connectors.get((target, self.routes[i][0]), -1) >= 0
                    if self.routes[i]
                    else True
                )
                if not (gap < 40.0 and slow and next_ok and rem > 50.0):
                    continue
            ok, lead_gap = self._gap_ok(ent, i, target, bool(mandatory))
            if not mandatory and ok:
                ok = lead_gap > gap + 10.0
            if ok:
                self._start_lane_change(i, target, duration, t)

    def _cutters_near_ego(self) -> tuple[np.ndarray, int]:
        """Cut-in vehicles on the ego's link (not mid lane change), and the ego's path (-1 if the
        ego is on a connector or gone)."""
        c = self._cols
        n = len(self.vehicles)
        if not c["alive"][0] or self.p_conn[c["path"][0]]:
            return np.zeros(0, dtype=np.int64), -1
        ego_p = int(c["path"][0])
        ids = np.nonzero(c["alive"][:n] & c["cut_in"][:n] & (c["lc_t"][:n] >= c["lc_dur"][:n]))[0]
        return ids[self.p_link[c["path"][ids]] == self.p_link[ego_p]], ego_p

    def _tracking(self, ids: np.ndarray) -> np.ndarray:
        """Acceleration cap (m/s^2) of cutters in the lane next to the ego: they settle
        `TRACK_GAP` ahead of the ego's front, waiting for the chance to cut in (inf elsewhere)."""
        out = np.full(len(ids), np.inf)
        cutters, ego_p = self._cutters_near_ego()
        if not len(cutters):
            return out
        c = self._cols
        side = cutters[c["path"][cutters] != ego_p]
        if not len(side):
            return out
        err = c["s"][side] - c["half"][side] - (c["s"][0] + c["half"][0]) - TRACK_GAP
        v_ref = np.clip(c["v"][0] - 0.5 * err, 0.0, 15.0)
        out[np.searchsorted(ids, side)] = np.clip(1.5 * (v_ref - c["v"][side]), -3.0, 2.5)
        return out

    def _cut_ins(self, ent: _Entries, t: float) -> None:
        """Cutters behind the ego in its lane pull out to overtake; cutters next to it cut in
        when `CUT_IN_GAP` ahead of it with a safe time to collision (at most one per
        `CUT_IN_SPACING`)."""
        cutters, ego_p = self._cutters_near_ego()
        if not len(cutters):
            return
        c = self._cols
        ego_front, ve = c["s"][0] + c["half"][0], c["v"][0]
        for i in cutters:
            i = int(i)
            vi, rem = c["v"][i], self.p_len[c["path"][i]] - c["s"][i]
            if c["s"][i] - c["half"][i] < LC_START_CLEAR:
                continue  # as in `_lane_changes`: followers on the connector behind are not seen
            if c["path"][i] == ego_p:
                if c["s"][i] < c["s"][0] and rem > 45.0 and vi > 2.0:
                    side = self.town.links[self.p_link[ego_p]].lanes[1 - self.p_lane[ego_p]]
                    if self._gap_ok(ent, i, side, False)[0]:
                        self._start_lane_change(
                            i, side, _lane_change_time(vi, LANE_CHANGE_S, MAX_SLIP_DEG[0]), t
                        )
                continue
            gap = c["s"][i] - c["half"][i] - ego_front
            if not (
                CUT_IN_GAP[0] <= gap <= CUT_IN_GAP[1] and vi > 2.0 and gap >= CUT_IN_TTC * (ve - vi)
            ):
                continue
            duration = _lane_change_time(vi, CUT_IN_S, MAX_SLIP_DEG[1])
            if rem < max(12.0, 0.5 * vi * duration) or t - self._last_cut_in < CUT_IN_SPACING:
                continue
            if self.routes[i] and self.town.connectors.get((ego_p, self.routes[i][0]), -1) < 0:
                continue
            back, ahead = ent.around(ego_p, c["s"][i])
            if ahead >= 0 and ent.s[ahead] - ent.half[ahead] - (c["s"][i] + c["half"][i]) < 5.0:
                continue
            if (
                back >= 0
                and (c["s"][i] - c["half"][i]) - (ent.s[back] + ent.half[back]) < CUT_IN_GAP[0]
            ):
                continue
            c["cut_in"][i] = False
            c["v_des"][i] = max(c["v_des"][i], 13.5)  # then pulls away
            self._last_cut_in = t
            self._start_lane_change(i, ego_p, duration, t)

    def _spawn(self, ent: _Entries) -> None:
        if not self.spawns:
            return
        c = self._cols
        hits = np.nonzero(
            self.rng.random(len(self.spawns)) < np.array([r for _, r in self.spawns]) * self.dt
        )[0]
        for j in hits:
            path = self.spawns[j][0]
            f, found = ent.first(np.array([path]))
            if found[0] and ent.s[f[0]] - ent.half[f[0]] < 25.0:
                continue
            x, y, _ = path_pose(self.p_start[path], self.p_yaw0[path], self.p_curv[path], 0.0)
            if c["alive"][0]:
                ex, ey, _ = path_pose(
                    self.p_start[c["path"][0]],
                    self.p_yaw0[c["path"][0]],
                    self.p_curv[c["path"][0]],
                    c["s"][0],
                )
                if math.hypot(float(x - ex), float(y - ey)) < 85.0:
                    continue
            veh = self.spawner(path)
            if veh is not None:
                self.add(veh)
