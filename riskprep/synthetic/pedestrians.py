"""Pedestrians on the walk graph: walkways, corners and signalized crosswalks.

Walkers do not react to vehicles (vehicles yield to them), so their whole trajectories are
planned up front as legs along walk edges: a walker walks to the end of its edge, picks a next
edge at random (never straight back unless it is a dead end), and before a crosswalk waits at the
curb for the pedestrian phase of that intersection's signal. Each walker keeps a constant offset
to the right of its walking direction.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from . import signals
from .config import SIM_DT
from .town import CURB, HEADINGS, Town

_EDGE_WEIGHT = {"sidewalk": 1.2, "corner": 1.0, "crosswalk": 1.0}


@dataclass(frozen=True)
class Walker:
    """A pedestrian's start state.

    Attributes:
        edge: walk edge index.
        forward: walking from the edge's first node to its second.
        s: distance already walked along the edge, m.
        speed: walking speed, m/s; 0 = stands still the whole scene.
        offset: lateral offset from the edge's centre line, m, positive to the walker's left.
        then: the edge taken at the end of this one (-1: chosen at random).
    """

    edge: int
    forward: bool
    s: float
    speed: float
    offset: float
    then: int = -1


@dataclass(frozen=True)
class WalkerTracks:
    """Walker states on the simulation clock; all arrays (T, P).

    Attributes:
        x, y: position, m. yaw: heading, rad. speed: m/s.
        road: the road a walker is on (crossing; inside the curbs), -1 elsewhere.
        road_s, road_u: position along / left of that road's canonical direction, m.
        road_du: lateral velocity across the road, m/s.
    """

    x: np.ndarray
    y: np.ndarray
    yaw: np.ndarray
    speed: np.ndarray
    road: np.ndarray
    road_s: np.ndarray
    road_u: np.ndarray
    road_du: np.ndarray

    def subset(self, keep: np.ndarray) -> WalkerTracks:
        """The walkers selected by ``keep`` (P,) bool."""
        return WalkerTracks(**{f: getattr(self, f)[:, keep] for f in self.__dataclass_fields__})


def _polyline(points: np.ndarray, forward: bool) -> tuple[np.ndarray, np.ndarray]:
    pts = points if forward else points[::-1]
    cum = np.concatenate([[0.0], np.cumsum(np.hypot(*np.diff(pts, axis=0).T))])
    return pts, cum


def _next_walk_start(offset: float, t: float) -> float:
    """Earliest time >= t at which pedestrians may start crossing."""
    if signals.pedestrians_walk(offset, t):
        return t
    tau = float(signals.cycle_time(offset, t))
    return t + (4 * signals.APPROACH + signals.PED_DELAY - tau) % signals.CYCLE


def simulate_walkers(
    town: Town,
    walkers: list[Walker],
    offsets: np.ndarray,
    rng: np.random.Generator,
    times: np.ndarray,
) -> WalkerTracks:
    """Trajectories of ``walkers`` at ``times`` (s); ``offsets`` are the signal offsets (s)."""
    n_t, n_p = len(times), len(walkers)
    out = {
        k: np.full((n_t, n_p), np.nan)
        for k in ("x", "y", "yaw", "speed", "road_s", "road_u", "road_du")
    }
    road = np.full((n_t, n_p), -1, dtype=np.int64)
    incident: dict[int, list[tuple[int, bool]]] = {}
    for e in town.walk_edges:
        incident.setdefault(e.nodes[0], []).append((e.index, True))
        incident.setdefault(e.nodes[1], []).append((e.index, False))
    t_end = float(times[-1]) + 1e-9
    for p, w in enumerate(walkers):
        edge, forward, s, t = w.edge, w.forward, w.s, 0.0
        nxt = _choose(town, incident, edge, forward, rng)
        if w.then >= 0:
            node = town.walk_edges[edge].nodes[1 if forward else 0]
            nxt = (w.then, town.walk_edges[w.then].nodes[0] == node)
        while t <= t_end:
            e = town.walk_edges[edge]
            pts, cum = _polyline(e.points, forward)
            leg = w
            if e.kind == "crosswalk":
                leg = Walker(edge, forward, s, max(w.speed, signals.CROSSING_SPEED), w.offset)
            # before a crosswalk walkers queue at the curb, a little apart
            short = (
                float(rng.uniform(0.3, 2.5)) if town.walk_edges[nxt[0]].kind == "crosswalk" else 0.0
            )
            end = max(cum[-1] - short, s)
            t1 = t + (end - s) / leg.speed if leg.speed > 0 else math.inf
            _fill(out, road, town, p, times, t, t1, s, leg, pts, cum, e)
            if not math.isfinite(t1):
                break
            t = t1
            if short:  # wait for the walk signal, then step up to the crosswalk
                t_go = _next_walk_start(float(offsets[town.walk_edges[nxt[0]].intersection]), t)
                _fill(
                    out,
                    road,
                    town,
                    p,
                    times,
                    t,
                    t_go,
                    end,
                    Walker(edge, forward, end, 0.0, w.offset),
                    pts,
                    cum,
                    e,
                )
                t1 = t_go + (cum[-1] - end) / leg.speed
                _fill(out, road, town, p, times, t_go, t1, end, leg, pts, cum, e)
                t = t1
            edge, forward = nxt
            s = 0.0
            nxt = _choose(town, incident, edge, forward, rng)
    return WalkerTracks(road=road, **out)


def separated(tracks: WalkerTracks, radius: np.ndarray) -> np.ndarray:
    """(P,) walkers to keep so that no two kept ones ever overlap (centres closer than the sum of
    their circumscribed ``radius``, m): walkers do not avoid each other, so the ones that would
    walk through another are left out, those who cross a road last."""
    n = tracks.x.shape[1]
    # candidate pairs from every 10th step; within one such interval nobody walks further
    stride = 10
    v_max = float(np.max(np.nan_to_num(tracks.speed), initial=0.0))
    reach = radius[:, None] + radius[None, :] + 2 * v_max * stride * SIM_DT
    near = np.zeros((n, n), dtype=bool)
    for x, y in zip(tracks.x[::stride], tracks.y[::stride], strict=True):
        with np.errstate(invalid="ignore"):
            near |= np.hypot(x[:, None] - x[None, :], y[:, None] - y[None, :]) < reach
    a, b = np.nonzero(np.triu(near, 1))
    with np.errstate(invalid="ignore"):
        d = np.hypot(tracks.x[:, a] - tracks.x[:, b], tracks.y[:, a] - tracks.y[:, b])
        hit = (d < radius[a] + radius[b]).any(axis=0)
    conflict = np.zeros((n, n), dtype=bool)
    conflict[a[hit], b[hit]] = conflict[b[hit], a[hit]] = True
    keep = np.zeros(n, dtype=bool)
    for p in np.argsort(~(tracks.road >= 0).any(axis=0), kind="stable"):
        keep[p] = not (conflict[p] & keep).any()
    return keep


def _choose(
    town: Town,
    incident: dict[int, list[tuple[int, bool]]],
    edge: int,
    forward: bool,
    rng: np.random.Generator,
) -> tuple[int, bool]:
    """The walk edge (and direction) taken at the end of ``edge``: not straight back unless it
    is a dead end."""
    e = town.walk_edges[edge]
    node = e.nodes[1] if forward else e.nodes[0]
    options = [o for o in incident[node] if o[0] != edge] or incident[node]
    weights = np.array([_EDGE_WEIGHT[town.walk_edges[o[0]].kind] for o in options])
    return options[int(rng.choice(len(options), p=weights / weights.sum()))]


def _fill(
    out: dict,
    road: np.ndarray,
    town: Town,
    p: int,
    times: np.ndarray,
    t0: float,
    t1: float,
    s0: float,
    w: Walker,
    pts: np.ndarray,
    cum: np.ndarray,
    edge,
) -> None:
    """Write walker ``p``'s states for ``t0 <= times < t1`` on one edge."""
    idx = np.nonzero((times >= t0) & (times < t1))[0]
    if not len(idx):
        return
    s = np.clip(s0 + w.speed * (times[idx] - t0), 0.0, cum[-1])
    seg = np.clip(np.searchsorted(cum, s, side="right") - 1, 0, len(pts) - 2)
    d = pts[seg + 1] - pts[seg]
    yaw = np.arctan2(d[:, 1], d[:, 0])
    x = np.interp(s, cum, pts[:, 0]) - w.offset * np.sin(yaw)
    y = np.interp(s, cum, pts[:, 1]) + w.offset * np.cos(yaw)
    out["x"][idx, p], out["y"][idx, p], out["yaw"][idx, p] = x, y, yaw
    out["speed"][idx, p] = w.speed
    if edge.kind == "crosswalk":
        r = town.roads[edge.road]
        u_dir, n_dir = np.array(HEADINGS[r.heading]), np.array(HEADINGS[(r.heading + 1) % 4])
        rel = np.stack([x - r.start[0], y - r.start[1]], -1)
        u = rel @ n_dir
        on = np.abs(u) < CURB
        road[idx[on], p] = r.index
        out["road_s"][idx, p] = rel @ u_dir
        out["road_u"][idx, p] = u
        out["road_du"][idx, p] = w.speed * (np.cos(yaw) * n_dir[0] + np.sin(yaw) * n_dir[1])
