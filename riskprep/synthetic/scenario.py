"""One 20 s scene: the ego's plan and route, the actors around it, and their simulated tracks.

Each split draws its plans on its own (`plan_index`): the ``j``-th of its ``n`` scenes follows
``PLANS[(seed + j) % len(PLANS)]`` once ``n >= len(PLANS)`` (any ``len(PLANS)`` consecutive scenes
of the split cover every plan), and ``PLANS[(seed + j * len(PLANS) // n) % len(PLANS)]`` below
that, so that a small val split spreads over the list (4 val scenes: a left turn, a stop behind a
queue, a jaywalker and the cut-ins) instead of repeating whatever plans its scene positions hit.
Over the plans the ego turns left and right, goes straight, starts from standstill, stops behind
a queue at a red light and brakes for a jaywalker. The plan fixes the ego's
manoeuvre at its first intersection, its lane, start distance and speed, and when that
approach turns green; the rest emerges from the simulation.

Actors live in the *active region* (links within `ACTIVE_RADIUS` of the ego's route):
moving traffic (queues at red lights, free flow, vehicles entering from outside), cut-in
vehicles in the lane next to the ego, cyclists near the curb, a double-parked truck, curbside and
carpark parked cars, a work zone (cones, barriers, a construction vehicle and worker), parked
bicycles, pedestrians on walkways and crosswalks, and jaywalkers. ``density`` scales all counts.
"""

from __future__ import annotations

import math
from collections import Counter
from dataclasses import dataclass, replace

import numpy as np

from riskprep.geometry import box_corners_xy

from . import actors as A
from . import signals
from .config import SIM_DT, SIM_STEPS, SynthConfig
from .pedestrians import Walker, WalkerTracks, separated, simulate_walkers
from .town import (
    BOX,
    CURB,
    CURB_SLOT_M,
    LANE_EDGE,
    PARKING_LINE,
    STOP_LINE,
    WALK_LINE,
    Town,
    allowed_moves,
    move_heading,
    path_pose,
)
from .traffic import MOVE_WEIGHTS, Jaywalker, TrafficSim, TrafficTracks, Vehicle

EGO_SIZE = (1.85, 4.084, 1.56)
"""Ego box (width, length, height), m (Renault Zoe, the nuScenes car)."""
EGO_CENTRE_AHEAD = 1.44
"""Distance of the ego box centre ahead of the ego pose (rear axle), m: 0.5 m ahead of the lidar."""
ACTIVE_RADIUS = 110.0
"""Links closer than this to the ego's route carry actors, m."""
ROUTE_M = 340.0
"""Minimum length of the ego route from its start, m (20 s at 14 m/s plus look-ahead)."""
GAP_MEAN_M = 19.0
"""Mean free-flow gap between moving vehicles in one lane at density 1, beyond the minimum, m."""
WALKERS_PER_M = 1 / 6.0
"""Walkers placed per metre of sidewalk (each side) at density 1; about a third are left out
again because they would walk through another one (`pedestrians.separated`)."""
ENTRY_RATE = 0.09
"""Vehicles entering per second per entry lane at density 1."""


@dataclass(frozen=True)
class Plan:
    """The ego's part of a scene.

    Attributes:
        name: short identifier.
        turn: movement at the first intersection ("left", "right", "straight").
        lane: ego lane (0 inner, 1 outer).
        start: distance from the ego's front to the stop line at t = 0, m (ignored when the ego
            starts at standstill behind the queue).
        v0: initial speed, m/s.
        t_green: time the ego's approach turns green, s.
        queue: standing vehicles between the ego and the stop line at t = 0.
        jaywalker: a pedestrian crosses mid-block in front of the ego.
        extra_cut_ins: cut-in vehicles beyond the density-driven number.
    """

    name: str
    turn: str
    lane: int
    start: float
    v0: float
    t_green: float
    queue: int = 0
    jaywalker: bool = False
    extra_cut_ins: int = 0


PLANS: tuple[Plan, ...] = (
    Plan("left_on_green", "left", 0, 72.0, 9.0, 5.0),
    Plan("right_on_green", "right", 1, 68.0, 9.0, 4.5),
    Plan("stop_behind_queue", "straight", 1, 85.0, 10.0, 30.0, queue=2),
    Plan("left_from_standstill", "left", 0, 0.5, 0.0, 4.0),
    Plan("jaywalker_ahead", "straight", 1, 95.0, 10.0, 13.0, jaywalker=True),
    Plan("right_from_queue", "right", 1, 0.0, 0.0, 1.0, queue=2),
    Plan("cut_ins_straight", "straight", 0, 80.0, 10.0, 6.5, extra_cut_ins=2),
    Plan("left_after_red", "left", 0, 70.0, 10.0, 8.5),
)


@dataclass(frozen=True)
class SceneTracks:
    """Simulated states of one scene on the `SIM_DT` clock.

    Attributes:
        plan: the ego plan.
        times: (T,) seconds from the scene start.
        ego: (T, 4) ego box centre x, y (m), yaw (rad), speed (m/s).
        categories: (N,) nuScenes category per actor.
        kinds: (N,) "vehicle", "pedestrian", "parked" or "static".
        sizes: (N, 3) width, length, height, m.
        x, y, yaw, speed: (T, N), NaN where an actor does not exist.
        on_road: (T, N) bool, a pedestrian inside the curbs (crossing).
        cut_ins: (time s, gap m) of vehicles changing into the ego's lane just ahead of it.
        lane_changes: lane changes of all vehicles.
        dropped: actors removed because their box touched the ego's.
    """

    plan: Plan
    times: np.ndarray
    ego: np.ndarray
    categories: tuple[str, ...]
    kinds: tuple[str, ...]
    sizes: np.ndarray
    x: np.ndarray
    y: np.ndarray
    yaw: np.ndarray
    speed: np.ndarray
    on_road: np.ndarray
    cut_ins: tuple[tuple[float, float], ...]
    lane_changes: int
    dropped: int


@dataclass(frozen=True)
class _Static:
    """An object that does not move: position (m) and yaw (rad), and its `SceneTracks` kind."""

    cls: A.ActorClass
    size: tuple[float, float, float]
    x: float
    y: float
    yaw: float
    kind: str


class _Builder:
    """Places the actors of one scene and runs the simulations."""

    def __init__(
        self, town: Town, config: SynthConfig, plan: Plan, rng: np.random.Generator
    ) -> None:
        self.town, self.rng = town, rng
        self.density = config.density
        self.plan = plan
        self.times = np.arange(SIM_STEPS) * SIM_DT
        self.statics: list[_Static] = []

    # --------------------------------------------------------------------------- ego
    def ego_route(self) -> tuple[int, int, list[int]]:
        """(start link, lane, links to enter) for the plan: first the plan's turn, then straight
        on where the road goes on long enough, else the lane's turn."""
        t, plan = self.town, self.plan
        need = plan.start + (STOP_LINE[0] - BOX) + EGO_SIZE[1] + 2.0
        cands = []
        for lk in t.links:
            if lk.nodes[1] < 0 or lk.length < need:
                continue
            first = t.exits[(lk.nodes[1], move_heading(lk.heading, plan.turn))]
            route, length = [first], (STOP_LINE[0] - BOX) + plan.start + 2 * BOX
            while length < ROUTE_M:
                cur = t.links[route[-1]]
                length += cur.length + 2 * BOX
                if cur.nodes[1] < 0:
                    break
                nxt = [
                    t.exits[(cur.nodes[1], move_heading(cur.heading, m))]
                    for m in allowed_moves(plan.lane)
                ]
                route.append(max(nxt, key=lambda li: (t.links[li].nodes[1] >= 0, -nxt.index(li))))
            if length >= ROUTE_M:
                inner = lk.nodes[0] >= 0
                cands.append((lk.index, route, 3.0 if inner else 1.0))
        w = np.array([c[2] for c in cands])
        link, route, _ = cands[int(self.rng.choice(len(cands), p=w / w.sum()))]
        return link, plan.lane, route

    def route_points(self, link: int, lane: int, route: list[int]) -> np.ndarray:
        """(M, 2) points every 5 m along the ego's route."""
        t = self.town
        pts = []
        path = t.links[link].lanes[lane]
        for nxt_link in route + [None]:
            p = t.paths[path]
            s = np.arange(0.0, p.length, 5.0)
            x, y, _ = path_pose(np.array(p.start), p.yaw0, p.curvature, s)
            pts.append(np.stack([x, y], -1))
            if nxt_link is None:
                break
            conn = t.connectors[(path, nxt_link)]
            c = t.paths[conn]
            s = np.arange(0.0, c.length, 5.0)
            x, y, _ = path_pose(np.array(c.start), c.yaw0, c.curvature, s)
            pts.append(np.stack([x, y], -1))
            path = t.links[nxt_link].lanes[lane]
        return np.concatenate(pts)

    def active_links(self, pts: np.ndarray) -> list[int]:
        out = []
        for lk in self.town.links:
            a = np.array(lk.origin)
            b = np.array(lk.point(lk.length, 0.0))
            d = b - a
            tpar = np.clip(((pts - a) @ d) / (d @ d), 0.0, 1.0)
            dist = np.hypot(*(pts - (a + tpar[:, None] * d)).T)
            if dist.min() < ACTIVE_RADIUS:
                out.append(lk.index)
        return out

    # --------------------------------------------------------------------------- vehicles
    def vehicle(
        self, cls: A.ActorClass, path: int, s: float, v: float, route: tuple[int, ...], **kw
    ) -> Vehicle:
        size = A.instance_size(cls, self.rng)
        lo, hi = cls.speed
        return Vehicle(
            cls=cls,
            size=size,
            path=path,
            s=s,
            v=v,
            route=route,
            v_des=float(self.rng.uniform(lo, hi)),
            accel=cls.accel * float(self.rng.uniform(0.85, 1.15)),
            decel=cls.decel,
            headway=cls.headway * float(self.rng.uniform(0.85, 1.2)),
            **kw,
        )

    def first_move(
        self, link: int, lane: int, near_end: bool, merge: bool = False
    ) -> tuple[int, ...]:
        """The link to take at the end of ``link``: a movement allowed from ``lane`` when close to
        the intersection, the turn that needs the *other* lane when ``merge`` (forcing a lane
        change), else any."""
        lk = self.town.links[link]
        if lk.nodes[1] < 0:
            return ()
        if merge:
            moves: tuple[str, ...] = ("left",) if lane == 1 else ("right",)
        else:
            moves = allowed_moves(lane) if near_end else ("straight", "left", "right")
        w = np.array([MOVE_WEIGHTS[m] for m in moves])
        move = moves[int(self.rng.choice(len(moves), p=w / w.sum()))]
        return (self.town.exits[(lk.nodes[1], move_heading(lk.heading, move))],)

    def fill_lane(
        self,
        sim: TrafficSim,
        link: int,
        lane: int,
        blocked: list[tuple[float, float]],
        t0_state: int,
        cut_in_p: float,
    ) -> None:
        """A queue (at a red light) and free-flow vehicles on one lane, clear of ``blocked``
        (s ranges)."""
        lk = self.town.links[link]
        path = lk.lanes[lane]
        s = lk.length - (STOP_LINE[0] - BOX) if lk.nodes[1] >= 0 else lk.length
        queue = (
            int(self.rng.poisson(2.5 * self.density))
            if t0_state != signals.GO and lk.nodes[1] >= 0
            else 0
        )
        k = 0
        while s > 3.0:
            cls = A.pick(A.TRAFFIC_MIX, self.rng)
            half = cls.size[1] / 2 * 1.08
            if k < queue:
                centre, v = s - (1.0 if k == 0 else 2.2) - half, 0.0
            else:
                gap = 6.0 + float(self.rng.exponential(GAP_MEAN_M / max(self.density, 1e-3)))
                centre = s - gap - half
                v = float(min(cls.speed[0], max(0.0, (gap - 2.0) / cls.headway)))
            if centre - half < 0.5:
                break
            s = centre - half
            k += 1
            if any(lo < centre + half and centre - half < hi for lo, hi in blocked):
                continue
            near_end = lk.length - centre < 45.0
            cut = bool(self.rng.random() < cut_in_p)
            route = self.first_move(link, lane, near_end, merge=cut and not near_end)
            sim.add(self.vehicle(cls, path, centre, v, route, cut_in=cut))

    def spawner(self, path: int) -> Vehicle:
        """A vehicle entering the active region at the start of ``path``."""
        p = self.town.paths[path]
        cls = A.pick(A.TRAFFIC_MIX, self.rng)
        half = cls.size[1] / 2 * 1.08
        return self.vehicle(
            cls, path, half + 0.5, min(cls.speed[0], 8.0), self.first_move(p.link, p.lane, False)
        )

    # --------------------------------------------------------------------------- scene
    def build(self) -> SceneTracks:
        t, plan, rng, dens = self.town, self.plan, self.rng, self.density
        link, lane, route = self.ego_route()
        lk = t.links[link]
        node = lk.nodes[1]
        offsets = rng.uniform(0, signals.CYCLE, size=len(t.intersections))
        offsets[node] = signals.offset_for_green(lk.heading, plan.t_green)
        pts = self.route_points(link, lane, route)
        active = self.active_links(pts)
        stop_s = lk.length - (STOP_LINE[0] - BOX)

        walkers = self.walkers(pts, node)
        walker_tracks = simulate_walkers(t, [w for w, _ in walkers], offsets, rng, self.times)
        keep = separated(
            walker_tracks, np.array([math.hypot(*cls.size[:2]) / 2 * 1.08 for _, cls in walkers])
        )
        walkers = [w for w, k in zip(walkers, keep, strict=True) if k]
        walker_tracks = walker_tracks.subset(keep)
        sim = TrafficSim(t, offsets, walker_tracks, self.times, rng)

        # the ego, its queue and its cut-in vehicles
        car_len = A.CAR.size[1] * 1.08
        if plan.v0 > 0:
            ego_s = stop_s - plan.start - EGO_SIZE[1] / 2
        else:
            ego_s = stop_s - plan.queue * (car_len + 2.5) - 1.0 - EGO_SIZE[1] / 2
        ego_path = lk.lanes[lane]
        ego = Vehicle(
            cls=A.CAR,
            size=EGO_SIZE,
            path=ego_path,
            s=ego_s,
            v=plan.v0,
            route=tuple(route),
            v_des=float(rng.uniform(9.5, 11.0)),
            accel=1.6,
            decel=2.6,
            headway=1.4,
            jam_gap=2.5,
            lane_changes=False,
        )
        sim.add(ego)
        front = stop_s - 1.0
        for _ in range(plan.queue):
            cls = A.CAR
            sim.add(
                self.vehicle(
                    cls, ego_path, front - car_len / 2, 0.0, self.first_move(link, lane, True)
                )
            )
            front -= car_len + 2.5
        side_lo, own_lo = self.cutters(sim, link, lane, ego_s, stop_s, route)

        # cyclists and a double-parked truck reserve their stretch of lane before the traffic
        # fills in
        specials, blocked = self.lane_specials(active, link)
        blocked.setdefault((link, lane), []).append((own_lo, math.inf))
        blocked.setdefault((link, 1 - lane), []).append((side_lo, math.inf))
        route_links = set(route)
        for li in active:
            to = t.links[li].nodes[1]
            state = (
                int(signals.vehicle_state(offsets[to], t.links[li].heading, 0.0))
                if to >= 0
                else signals.GO
            )
            for ln in (0, 1):
                cut_p = (
                    min(0.9, 0.3 + 0.5 * dens)
                    if (li in route_links and ln != lane and dens > 0)
                    else 0.0
                )
                self.fill_lane(sim, li, ln, blocked.get((li, ln), []), state, cut_p)
        for veh in specials:
            sim.add(veh)
        active_set = set(active)
        feeders = {lk2.nodes[1] for lk2 in t.links if lk2.index not in active_set}
        entry = [
            (t.links[li].lanes[ln], ENTRY_RATE * dens)
            for li in active
            for ln in (0, 1)
            if t.links[li].nodes[0] < 0 or t.links[li].nodes[0] in feeders
        ]
        sim.set_spawns(entry, self.spawner)
        crossings: list[tuple[int, float]] = []
        if plan.jaywalker:
            crossings.append(self.jaywalker_for_ego(sim, link, lane, ego_s))
        for _ in range(int(rng.poisson(0.8 * dens))):
            crossings.append(self.random_jaywalker(sim, active))
        self.parked(active, pts, crossings)
        traffic = sim.run()
        return self.assemble(traffic, walkers, walker_tracks)

    def cutters(
        self, sim: TrafficSim, link: int, lane: int, ego_s: float, stop_s: float, route: list[int]
    ) -> tuple[float, float]:
        """Vehicles that cut in front of the ego (`TrafficSim._cut_ins`). The first ones start in
        the next lane level with the ego, a little faster, settle a few metres ahead of it, cut in
        one after the other and pull away. The last ones follow the ego in its own lane along its
        route, pull out to overtake on a later road and cut back in; behind a standing queue (no
        room before the stop line) all of them do that. ``density`` sets how many. Returns where
        the stretches they reserve begin in the next lane and in the ego's lane (both run to the
        end of the link)."""
        plan, rng, dens = self.plan, self.rng, self.density
        n = int(1 + 4 * dens + 0.5) + plan.extra_cut_ins if dens > 0 else 0
        lk = self.town.links[link]
        rear = ego_s - EGO_SIZE[1] / 2
        side_lo, own_lo = ego_s - 12.0, rear - 15.0
        moving = plan.v0 > 0
        # (offset of the cutter's centre from the ego's, speed relative to the ego's, m and m/s)
        slots = (
            ((6.0, 1.0), (-5.0, 1.5), (-15.0, 2.0), (-25.0, 2.5), (-35.0, 3.0))
            if moving
            else ((2.0, 0.0), (-6.0, 0.0), (-14.0, 0.0), (-22.0, 0.0))
        )
        # a standing queue leaves no room before the line
        n_follow = (1 if n < 5 else 2) if moving else min(n, 3)
        straight = (self.town.exits[(lk.nodes[1], lk.heading)],)
        for off, dv in slots[: n - n_follow]:
            cls = A.CAR if rng.random() < 0.85 else A.MOTORCYCLE
            half = cls.size[1] / 2 * 1.08
            s_c = ego_s + off
            if not half + 1.0 < s_c < stop_s - half - 1.0:
                continue
            veh = self.vehicle(cls, lk.lanes[1 - lane], s_c, plan.v0 + dv, straight, cut_in=True)
            sim.add(replace(veh, v_des=float(rng.uniform(13.5, 15.0)), accel=2.2))
            side_lo = min(side_lo, s_c - half - 12.0)
        back = rear - (9.0 if moving else 2.5)
        for _ in range(n_follow):
            cls = A.CAR if rng.random() < 0.85 else A.MOTORCYCLE
            half = cls.size[1] / 2 * 1.08
            if back - 2 * half < 1.0:
                break
            veh = self.vehicle(cls, lk.lanes[lane], back - half, plan.v0, tuple(route), cut_in=True)
            sim.add(replace(veh, v_des=float(rng.uniform(13.5, 15.0)), accel=2.2))
            back -= 2 * half + (12.0 if moving else 2.5)
        own_lo = min(own_lo, back - 12.0)
        return side_lo, own_lo

    def lane_specials(
        self, active: list[int], ego_link: int
    ) -> tuple[list[Vehicle], dict[tuple[int, int], list[tuple[float, float]]]]:
        """Cyclists near the curb of lane 1 and perhaps a double-parked truck (a standing vehicle
        in lane 1 that traffic must pass), with the lane stretches they reserve."""
        t, rng = self.town, self.rng
        out: list[Vehicle] = []
        blocked: dict[tuple[int, int], list[tuple[float, float]]] = {}
        for li in active:
            lk = t.links[li]
            if rng.random() < min(0.9, 0.35 * self.density):
                s = float(rng.uniform(5.0, lk.length - 30.0))
                if li == ego_link:  # that link is the cut-in vehicles' stage
                    continue
                out.append(
                    self.vehicle(
                        A.BICYCLE,
                        lk.lanes[1],
                        s,
                        float(rng.uniform(3.5, 5.5)),
                        self.first_move(li, 1, True),
                        bias=-0.8,
                        lane_changes=False,
                    )
                )
                blocked.setdefault((li, 1), []).append((s - 8.0, s + 8.0))
        quiet = [
            li
            for li in active
            if li != ego_link and t.links[li].length > 80 and t.links[li].nodes[1] >= 0
        ]
        if quiet and rng.random() < 0.3 * self.density:
            li = quiet[int(rng.integers(len(quiet)))]
            lk = t.links[li]
            s = 0.5 * lk.length
            if not any(lo < s + 12 and s - 12 < hi for lo, hi in blocked.get((li, 1), [])):
                truck = self.vehicle(A.TRUCK, lk.lanes[1], s, 0.0, (), lane_changes=False)
                out.append(replace(truck, v_des=0.0))
                blocked.setdefault((li, 1), []).append((s - 12.0, s + 12.0))
        return out, blocked

    def jaywalker_for_ego(
        self, sim: TrafficSim, link: int, lane: int, ego_s: float
    ) -> tuple[int, float]:
        """A pedestrian who steps out from the ego's right 48 m ahead when the ego approaches;
        returns (road, road_s) of the crossing."""
        lk = self.town.links[link]
        s_cross = ego_s + EGO_SIZE[1] / 2 + 48.0
        sign = 1.0 if lk.forward else -1.0
        road_s = s_cross if lk.forward else lk.length - s_cross
        u_from = sign * -(WALK_LINE - 0.5)  # from the ego's right-hand walkway
        cls = A.pick(A.WALKER_MIX[:2], self.rng)
        sim.add_jaywalker(
            Jaywalker(
                cls,
                A.instance_size(cls, self.rng),
                lk.road,
                road_s,
                u_from,
                -u_from,
                float(self.rng.uniform(1.3, 1.6)),
                ego_path=lk.lanes[lane],
                ego_s=s_cross,
            )
        )
        return lk.road, road_s

    def random_jaywalker(self, sim: TrafficSim, active: list[int]) -> tuple[int, float]:
        """A pedestrian crossing an active road mid-block at a random time; returns
        (road, road_s)."""
        lk = self.town.links[active[int(self.rng.integers(len(active)))]]
        road = self.town.roads[lk.road]
        road_s = float(self.rng.uniform(25.0, road.length - 25.0))
        u_from = (WALK_LINE - 0.5) * (1 if self.rng.random() < 0.5 else -1)
        cls = A.pick(A.WALKER_MIX[:2], self.rng)
        sim.add_jaywalker(
            Jaywalker(
                cls,
                A.instance_size(cls, self.rng),
                road.index,
                road_s,
                u_from,
                -u_from,
                float(self.rng.uniform(1.2, 1.7)),
                t_start=float(self.rng.uniform(0.0, 15.0)),
            )
        )
        return road.index, road_s

    # --------------------------------------------------------------------------- pedestrians
    def walkers(self, pts: np.ndarray, node: int) -> list[tuple[Walker, A.ActorClass]]:
        """Walkers on the sidewalks near the route (some standing), and some about to use the
        crosswalks of the ego's first intersection ``node``."""
        out = []
        rng = self.rng
        edges = self.town.walk_edges
        for cross in (e for e in edges if e.kind == "crosswalk" and e.intersection == node):
            for end in cross.nodes:
                feeder = next(e for e in edges if e.kind == "sidewalk" and end in e.nodes)
                length = float(np.hypot(*(feeder.points[-1] - feeder.points[0])))
                forward = feeder.nodes[1] == end
                for _ in range(int(rng.poisson(0.8 * self.density))):
                    cls = A.pick(A.WALKER_MIX, rng)
                    s = length - float(rng.uniform(1.0, 12.0))
                    out.append(
                        (
                            Walker(
                                feeder.index,
                                forward,
                                s,
                                float(rng.uniform(*cls.speed)),
                                -float(rng.uniform(0.25, 0.9)),
                                then=cross.index,
                            ),
                            cls,
                        )
                    )
        for e in edges:
            if e.kind != "sidewalk":
                continue
            mid = e.points.mean(axis=0)
            if np.hypot(*(pts - mid).T).min() > ACTIVE_RADIUS:
                continue
            length = float(np.hypot(*(e.points[-1] - e.points[0])))
            for _ in range(int(rng.poisson(length * WALKERS_PER_M * self.density))):
                cls = A.pick(A.WALKER_MIX, rng)
                standing = rng.random() < 0.12
                speed = 0.0 if standing else float(rng.uniform(*cls.speed))
                # walkers keep right; people standing keep to the walkway's edges
                offset = float(
                    rng.choice([-1.0, 1.0]) * rng.uniform(0.8, 1.0)
                    if standing
                    else -rng.uniform(0.25, 0.9)
                )
                start = Walker(
                    e.index, bool(rng.random() < 0.5), float(rng.uniform(0, length)), speed, offset
                )
                out.append((start, cls))
        return out

    # --------------------------------------------------------------------------- parked and static
    def parked(
        self, active: list[int], pts: np.ndarray, crossings: list[tuple[int, float]]
    ) -> None:
        """Curbside cars and bicycle corrals (not at driveways, work zones or jaywalker
        crossings), work zones near the ego's start, and cars in the carparks near the route."""
        t, rng, dens = self.town, self.rng, self.density
        occupancy = min(0.85, 0.6 * dens)
        near = [
            li
            for li in active
            if np.hypot(
                *(pts[:30] - np.array(t.links[li].point(t.links[li].length / 2, 0.0))).T
            ).min()
            < 60.0
        ]
        n_zones = min(len(near), int(rng.poisson(1.2 * dens)))
        zone_links = {near[int(j)] for j in rng.choice(len(near), size=n_zones, replace=False)}
        drive = {}
        for park in t.carparks:
            drive.setdefault(park.link, []).append(park.driveway.mean(axis=0))
        for li in active:
            lk = t.links[li]
            lo = 8.0 if lk.nodes[0] >= 0 else 3.0
            hi = lk.length - 12.0 if lk.nodes[1] >= 0 else lk.length - 3.0
            blocked = [
                float(np.dot(c - np.array(lk.origin), lk.point(1.0, 0.0) - np.array(lk.origin)))
                for c in drive.get(li, [])
            ]
            blocked += [
                rs if lk.forward else lk.length - rs for road, rs in crossings if road == lk.road
            ]
            zone = (-1.0, -1.0)
            if li in zone_links and hi - lo > 30.0:
                z0 = float(rng.uniform(lo, hi - 26.0))
                zone = (z0, z0 + 24.0)
                self.work_zone(lk, z0)

            # the strip between s = a and b may be used (blocked and zone bound per link)
            def free(
                a: float, b: float, blocked: list[float] = blocked, zone: tuple[float, float] = zone
            ) -> bool:
                clear = all(abs(x - (a + b) / 2) > 3.0 + (b - a) / 2 for x in blocked)
                return clear and (b < zone[0] - 1 or a > zone[1] + 1)

            s = lo
            while s + CURB_SLOT_M <= hi:
                centre = s + CURB_SLOT_M / 2
                s += CURB_SLOT_M
                if (
                    not free(centre - CURB_SLOT_M / 2, centre + CURB_SLOT_M / 2)
                    or rng.random() >= occupancy
                ):
                    continue
                if rng.random() < 0.06:  # a bicycle corral: bikes across the strip
                    n_bikes = int(rng.integers(2, 5))
                    for j in range(n_bikes):
                        x, y = lk.point(centre + 0.9 * (j - (n_bikes - 1) / 2), PARKING_LINE)
                        self.statics.append(
                            _Static(
                                A.BICYCLE,
                                A.instance_size(A.BICYCLE, rng),
                                x,
                                y,
                                lk.yaw + math.pi / 2 + float(rng.normal(0, 0.04)),
                                "parked",
                            )
                        )
                    continue
                cls = A.pick(A.PARKED_MIX, rng)
                w, length, h = A.instance_size(cls, rng)
                size = (min(w, CURB - LANE_EDGE - 0.1), length, h)  # fits the strip
                if length > CURB_SLOT_M - 0.4:  # takes two slots
                    if s + CURB_SLOT_M > hi or not free(s, s + CURB_SLOT_M):
                        continue
                    centre += CURB_SLOT_M / 2
                    s += CURB_SLOT_M
                x, y = lk.point(centre, PARKING_LINE + float(rng.uniform(-0.1, 0.1)))
                self.statics.append(
                    _Static(cls, size, x, y, lk.yaw + float(rng.normal(0, 0.02)), "parked")
                )
        for park in t.carparks:
            if np.hypot(*(pts - park.outline.mean(axis=0)).T).min() > ACTIVE_RADIUS + 30.0:
                continue
            fill = min(0.95, 0.8 * dens)
            for x, y, yaw in park.slots:
                if rng.random() < fill:
                    cls = A.pick(A.PARKED_MIX[:1] + A.PARKED_MIX[2:], rng)
                    self.statics.append(
                        _Static(
                            cls,
                            A.instance_size(cls, rng),
                            float(x + rng.normal(0, 0.1)),
                            float(y + rng.normal(0, 0.15)),
                            float(yaw + rng.normal(0, 0.03)),
                            "parked",
                        )
                    )

    def work_zone(self, lk, s0: float) -> None:
        """24 m of parking strip closed: a cone taper, barriers with a worker and a wheelbarrow
        between them, a construction vehicle, more cones."""
        rng = self.rng

        def add(cls: A.ActorClass, s: float, u: float, yaw: float, kind: str, size=None) -> None:
            x, y = lk.point(s0 + s, u)
            self.statics.append(_Static(cls, size or A.instance_size(cls, rng), x, y, yaw, kind))

        for s in (0.0, 2.0, 4.0, 20.0, 22.0):
            add(A.CONE, s, -7.35, float(rng.uniform(-3, 3)), "static")
        for s in (6.5, 9.5):
            add(A.BARRIER, s, -7.6, lk.yaw + math.pi / 2, "static")
        w, length, h = A.instance_size(A.CONSTRUCTION, rng)
        add(A.CONSTRUCTION, 15.0, PARKING_LINE - 0.1, lk.yaw, "parked", (min(w, 2.3), length, h))
        add(A.WORKER, 8.0, -8.8, lk.yaw + math.pi / 2, "static_ped")
        add(A.PUSHABLE, 11.0, -8.6, lk.yaw, "static")

    # --------------------------------------------------------------------------- output
    def assemble(
        self, traffic: TrafficTracks, walkers: list[tuple[Walker, A.ActorClass]], wt: WalkerTracks
    ) -> SceneTracks:
        """All actors as `SceneTracks` columns (vehicles, walkers, jaywalkers, static objects),
        headings along the motion, actors touching the ego removed."""
        n_t = len(self.times)
        ego = np.stack(
            [traffic.x[:, 0], traffic.y[:, 0], traffic.yaw[:, 0], traffic.speed[:, 0]], -1
        )
        cats, kinds, sizes, cols = [], [], [], []
        for i, veh in enumerate(traffic.vehicles[1:], start=1):
            cats.append(veh.cls.category), kinds.append("vehicle"), sizes.append(veh.size)
            cols.append(
                (
                    traffic.x[:, i],
                    traffic.y[:, i],
                    traffic.yaw[:, i],
                    traffic.speed[:, i],
                    np.zeros(n_t, bool),
                )
            )
        for p, (_, cls) in enumerate(walkers):
            cats.append(cls.category), kinds.append("pedestrian")
            sizes.append(A.instance_size(cls, self.rng))
            cols.append((wt.x[:, p], wt.y[:, p], wt.yaw[:, p], wt.speed[:, p], wt.road[:, p] >= 0))
        for j, jw in enumerate(traffic.jaywalkers):
            cats.append(jw.cls.category), kinds.append("pedestrian"), sizes.append(jw.size)
            cols.append(
                (
                    traffic.jay_x[:, j],
                    traffic.jay_y[:, j],
                    traffic.jay_yaw[:, j],
                    traffic.jay_speed[:, j],
                    traffic.jay_on_road[:, j],
                )
            )
        for st in self.statics:
            cats.append(st.cls.category), sizes.append(st.size)
            kinds.append("pedestrian" if st.kind == "static_ped" else st.kind)
            cols.append(
                (
                    np.full(n_t, st.x),
                    np.full(n_t, st.y),
                    np.full(n_t, st.yaw),
                    np.zeros(n_t),
                    np.zeros(n_t, bool),
                )
            )
        if cols:
            x, y, yaw, speed, on_road = (np.stack([c[j] for c in cols], -1) for j in range(5))
        else:
            x, y, yaw, speed, on_road = (np.zeros((n_t, 0)),) * 5
        yaw = _motion_yaw(x, y, yaw, speed, np.array([k == "vehicle" for k in kinds], dtype=bool))
        ego[:, 2] = _motion_yaw(
            ego[:, :1], ego[:, 1:2], ego[:, 2:3], ego[:, 3:4], np.ones(1, bool)
        )[:, 0]
        sizes = np.array(sizes, dtype=np.float64).reshape(-1, 3)
        bad = _touching_ego(ego, x, y, yaw, sizes)
        keep = ~bad
        return SceneTracks(
            plan=self.plan,
            times=self.times,
            ego=ego,
            categories=tuple(c for c, k in zip(cats, keep, strict=True) if k),
            kinds=tuple(c for c, k in zip(kinds, keep, strict=True) if k),
            sizes=sizes[keep],
            x=x[:, keep],
            y=y[:, keep],
            yaw=yaw[:, keep],
            speed=speed[:, keep],
            on_road=on_road[:, keep].astype(bool),
            cut_ins=tuple((tm, gap) for tm, _, gap in traffic.cut_ins),
            lane_changes=traffic.lane_changes,
            dropped=int(bad.sum()),
        )


def _motion_yaw(
    x: np.ndarray, y: np.ndarray, yaw: np.ndarray, speed: np.ndarray, moving: np.ndarray
) -> np.ndarray:
    """Headings along the direction of motion for columns flagged ``moving`` where they move
    faster than 1 m/s (central differences); elsewhere the given ``yaw``."""
    out = yaw.copy()
    if not moving.any() or len(x) < 3:
        return out
    dx = np.full_like(x, np.nan)
    dy = np.full_like(y, np.nan)
    dx[1:-1], dy[1:-1] = x[2:] - x[:-2], y[2:] - y[:-2]
    ok = moving[None, :] & (speed > 1.0) & np.isfinite(dx) & (np.hypot(dx, dy) > 0.1)
    out[ok] = np.arctan2(dy[ok], dx[ok])
    return out


def _touching_ego(
    ego: np.ndarray, x: np.ndarray, y: np.ndarray, yaw: np.ndarray, sizes: np.ndarray
) -> np.ndarray:
    """(N,) actors whose box overlaps the ego's at any step (separating-axis test)."""
    bad = np.zeros(x.shape[1], dtype=bool)
    if not x.shape[1]:
        return bad
    for k in range(len(ego)):
        ok = np.isfinite(x[k])
        near = ok & (np.hypot(x[k] - ego[k, 0], y[k] - ego[k, 1]) < 15.0)
        if not near.any():
            continue
        idx = np.nonzero(near)[0]
        e = box_corners_xy(ego[k, None, :2], EGO_SIZE[1], EGO_SIZE[0], ego[k, 2:3])[0]
        b = box_corners_xy(
            np.stack([x[k, idx], y[k, idx]], -1), sizes[idx, 1], sizes[idx, 0], yaw[k, idx]
        )
        bad[idx[boxes_overlap(e, b)]] = True
    return bad


def boxes_overlap(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Whether rectangle ``a`` (4, 2) overlaps each one of ``b`` (N, 4, 2) (touching counts)."""
    out = np.ones(len(b), dtype=bool)
    for poly_axes in (a[None], b):
        # 2 axes per box
        edges = np.diff(np.concatenate([poly_axes, poly_axes[:, :1]], axis=1), axis=1)[:, :2]
        axes = np.stack([-edges[..., 1], edges[..., 0]], -1)
        axes = np.broadcast_to(axes, (len(b), 2, 2))
        pa = np.einsum("nkd,md->nkm", axes, a)  # (N, 2, 4)
        pb = np.einsum("nkd,nmd->nkm", axes, b)
        sep = (pa.max(-1) < pb.min(-1)) | (pb.max(-1) < pa.min(-1))
        out &= ~sep.any(-1)
    return out


def plan_index(seed: int, ordinal: int, split_scenes: int) -> int:
    """Index into `PLANS` of the ``ordinal``-th of the ``split_scenes`` scenes of a split."""
    n = len(PLANS)
    step = ordinal if split_scenes >= n else ordinal * n // split_scenes
    return (seed + step) % n


def scene_plans(splits: list[str], seed: int) -> list[Plan]:
    """The plan of every scene from the split of every scene (`plan_index` within each split)."""
    sizes = Counter(splits)
    seen: Counter = Counter()
    plans = []
    for split in splits:
        plans.append(PLANS[plan_index(seed, seen[split], sizes[split])])
        seen[split] += 1
    return plans


def simulate_scene(town: Town, config: SynthConfig, index: int, plan: Plan) -> SceneTracks:
    """Populate and simulate scene ``index`` under ``plan`` (deterministic in ``config.seed``,
    ``index`` and the plan)."""
    rng = np.random.default_rng([config.seed, index, 7919])
    return _Builder(town, config, plan, rng).build()
