"""Road-network layout of the synthetic town: a grid of signalized 4-way intersections.

Global frame as in nuScenes: metres, x east, y north, origin at the map's south-west corner.
Right-hand traffic. Every road is straight and axis-aligned and has, per direction, two lanes
(lane 0 next to the road divider, lane 1 next to the curb), a parking strip and a walkway::

    offset from the road centre line (m, positive = left of the travel direction)
      0.0 .. -3.5   lane 0            -7.0 .. -9.5  parking strip (drivable, not a lane)
     -3.5 .. -7.0   lane 1            -9.5 .. -12.5 walkway (pedestrian path at -11)

Intersections are ``2 * BOX`` wide squares with curb fillets of radius ``BOX - CURB``; a road's
lanes end at the box edge. Each approach has a crosswalk ``CROSSWALK`` metres from the centre
and a stop line before it. Roads leaving the grid at its border ("arms") end at the map edge.

Simulation paths (`Path`) are the lanes of each directed road (`Link`, whole length) and the
lane connectors through the intersections (straight, left turn from lane 0, right turn from
lane 1), each a straight line or a circular arc. The map writer (`mapexp`) cuts the lanes into
pieces of about `LANE_PIECE_M` for the map-expansion records.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from .config import SynthConfig

LANE_WIDTH = 3.5
"""Lane width, m."""
LANE_EDGE = 2 * LANE_WIDTH
"""Offset of the outer lane edge from the road centre line, m."""
CURB = 9.5
"""Offset of the curb (outer edge of the parking strip), m."""
WALK_OUTER = 12.5
"""Offset of the walkway's outer edge, m."""
WALK_LINE = 11.0
"""Offset of the pedestrian path along a walkway, m."""
PARKING_LINE = -(LANE_EDGE + CURB) / 2
"""Offset of parked-car centres in the parking strip (left-normal coordinates), m."""
BOX = 16.0
"""Half size of an intersection box: lanes end this far from the intersection centre, m."""
CORNER_RADIUS = BOX - CURB
"""Radius of the curb fillets at intersection corners, m."""
CROSSWALK = (16.0, 20.0)
"""Distance band of a crosswalk from the intersection centre, m."""
STOP_LINE = (20.5, 21.5)
"""Distance band of an approach's stop line from the intersection centre, m."""
LANE_PIECE_M = 40.0
"""Target length of a lane record (piece) in the map expansion, m."""
MAP_MARGIN = 50.0
"""Empty border between the arm ends and the map edge, m."""
TURN_LATERAL_ACC = 2.5
"""Lateral acceleration that sets the speed through turns, m/s^2."""
CARPARK_DEPTH = 21.0
"""Carpark depth behind the walkway (two 5.5 m slot rows and a 10 m aisle), m."""
SLOT_WIDTH = 2.6
"""Width of a parking slot (carpark), m."""
CURB_SLOT_M = 6.5
"""Length of a curbside parking slot, m."""

HEADINGS = ((1.0, 0.0), (0.0, 1.0), (-1.0, 0.0), (0.0, -1.0))
"""Unit vectors of the four headings: 0 east, 1 north, 2 west, 3 south."""


def lane_offset(lane: int) -> float:
    """Left-normal offset of a lane's centre line from the road centre line, m (negative: right)."""
    return -(lane + 0.5) * LANE_WIDTH


@dataclass(frozen=True)
class Road:
    """An undirected road between two intersections (or an intersection and the map edge).

    Attributes:
        index: position in `Town.roads`.
        heading: canonical direction, 0 (east) for horizontal roads, 1 (north) for vertical ones.
        start: (x, y) of the centre line where the road begins (box edge or map edge), m.
        length: m, from box edge to box edge (or map edge).
        nodes: (from, to) intersection indices along the canonical direction; -1 = map edge.
    """

    index: int
    heading: int
    start: tuple[float, float]
    length: float
    nodes: tuple[int, int]


@dataclass(frozen=True)
class Link:
    """One direction of a road.

    Attributes:
        index: position in `Town.links`.
        road: the `Road`.
        forward: True when the link runs along the road's canonical direction.
        heading: 0..3 (see `HEADINGS`).
        origin: (x, y) of the centre line at the link's start, m.
        length: m.
        nodes: (from, to) intersections; -1 = map edge.
        lanes: `Path` indices of lane 0 and lane 1.
    """

    index: int
    road: int
    forward: bool
    heading: int
    origin: tuple[float, float]
    length: float
    nodes: tuple[int, int]
    lanes: tuple[int, int]

    def point(self, s: float, offset: float) -> tuple[float, float]:
        """Global (x, y) at distance ``s`` along the link and left-normal ``offset``, m."""
        ux, uy = HEADINGS[self.heading]
        return self.origin[0] + s * ux - offset * uy, self.origin[1] + s * uy + offset * ux

    @property
    def yaw(self) -> float:
        """Direction of travel, radians CCW from +x."""
        return self.heading * math.pi / 2


@dataclass(frozen=True)
class Path:
    """A simulation path: a whole lane of a link, or a lane connector through an intersection.

    Its centre line starts at ``start`` with direction ``yaw0`` and has constant ``curvature``.

    Attributes:
        index: position in `Town.paths`.
        link: the `Link` for lanes; -1 for connectors.
        lane: 0 or 1; for connectors the lane they leave from.
        node: intersection at the path's end (lanes; -1 = map edge) or crossed (connectors).
        turn: "" for lanes, else "straight", "left" or "right".
        start: (x, y), m.
        yaw0: radians CCW from +x.
        curvature: 1/m, positive to the left.
        length: m.
        successors: indices of the paths that may follow.
        predecessors: indices of the paths that may precede.
        speed_limit: m/s; the comfortable turning speed on connectors, inf elsewhere.
    """

    index: int
    link: int
    lane: int
    node: int
    turn: str
    start: tuple[float, float]
    yaw0: float
    curvature: float
    length: float
    successors: tuple[int, ...]
    predecessors: tuple[int, ...]
    speed_limit: float


@dataclass(frozen=True)
class WalkEdge:
    """A pedestrian path between two walk nodes.

    Attributes:
        index: position in `Town.walk_edges`.
        nodes: (a, b) walk node indices; ``points`` run from a to b.
        points: (K, 2) polyline, m.
        kind: "sidewalk", "corner" or "crosswalk".
        road: the road a crosswalk crosses (-1 otherwise).
        road_s: crosswalk centre along the road's canonical direction, m.
        intersection: the intersection of a crosswalk or corner (-1 for sidewalks).
    """

    index: int
    nodes: tuple[int, int]
    points: np.ndarray
    kind: str
    road: int
    road_s: float
    intersection: int


@dataclass(frozen=True)
class Carpark:
    """A carpark behind the walkway of a road, reached by a driveway.

    Attributes:
        outline: (4, 2) rectangle corners, counter-clockwise, m.
        driveway: (4, 2) rectangle joining the carpark to the road's curb, m.
        link: the link along whose right side the carpark lies.
        slots: (K, 3) slot centres and car headings (x, y, yaw).
        orientation: parking direction, radians.
    """

    outline: np.ndarray
    driveway: np.ndarray
    link: int
    slots: np.ndarray
    orientation: float


@dataclass(frozen=True)
class Town:
    """The whole layout (deterministic in `SynthConfig.blocks`, ``block_m``, ``arm_m``).

    Attributes:
        intersections: (I, 2) centres, m.
        grid: (columns, rows).
        roads, links, paths: see the classes.
        connectors: (lane path, exit link) -> connector path.
        exits: (intersection, heading) -> the link leaving the intersection in that heading.
        walk_nodes: (W, 2) positions, m.
        walk_edges: see `WalkEdge`.
        carparks: see `Carpark`.
        extent: (width, height) of the map canvas, m.
    """

    intersections: np.ndarray
    grid: tuple[int, int]
    roads: tuple[Road, ...]
    links: tuple[Link, ...]
    paths: tuple[Path, ...]
    connectors: dict[tuple[int, int], int]
    exits: dict[tuple[int, int], int]
    walk_nodes: np.ndarray
    walk_edges: tuple[WalkEdge, ...]
    carparks: tuple[Carpark, ...]
    extent: tuple[float, float]

    def path_arrays(self) -> dict[str, np.ndarray]:
        """Vectorised path geometry: ``start`` (P, 2), ``yaw0``, ``curvature``, ``length``,
        ``speed_limit`` (P,)."""
        return {
            "start": np.array([p.start for p in self.paths], dtype=np.float64),
            "yaw0": np.array([p.yaw0 for p in self.paths]),
            "curvature": np.array([p.curvature for p in self.paths]),
            "length": np.array([p.length for p in self.paths]),
            "speed_limit": np.array([p.speed_limit for p in self.paths]),
        }


def path_pose(
    start: np.ndarray,
    yaw0: np.ndarray,
    curvature: np.ndarray,
    s: np.ndarray,
    offset: np.ndarray | float = 0.0,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Points on constant-curvature paths: x, y (m) and yaw (rad) at arc length ``s`` (m) and
    left-normal ``offset`` (m). All arguments broadcast; ``start`` is (..., 2)."""
    yaw = yaw0 + curvature * s
    straight = np.abs(curvature) < 1e-9
    k = np.where(straight, 1.0, curvature)
    dx = np.where(straight, s * np.cos(yaw0), (np.sin(yaw) - np.sin(yaw0)) / k)
    dy = np.where(straight, s * np.sin(yaw0), (np.cos(yaw0) - np.cos(yaw)) / k)
    x = start[..., 0] + dx - offset * np.sin(yaw)
    y = start[..., 1] + dy + offset * np.cos(yaw)
    return x, y, yaw


def build_town(config: SynthConfig) -> Town:
    """Lay out the grid of ``config.blocks`` intersections, ``config.block_m`` apart."""
    cols, rows = config.blocks
    spacing, arm = config.block_m, config.arm_m
    x0 = MAP_MARGIN + arm + BOX
    centres = np.array(
        [(x0 + i * spacing, x0 + j * spacing) for j in range(rows) for i in range(cols)]
    )
    node_of = {(i, j): j * cols + i for j in range(rows) for i in range(cols)}
    extent = (2 * x0 + (cols - 1) * spacing, 2 * x0 + (rows - 1) * spacing)

    roads = _roads(centres, node_of, cols, rows, spacing, arm)
    links = []
    for road in roads:
        ux, uy = HEADINGS[road.heading]
        end = (road.start[0] + road.length * ux, road.start[1] + road.length * uy)
        for forward in (True, False):
            links.append(
                Link(
                    index=len(links),
                    road=road.index,
                    forward=forward,
                    heading=road.heading if forward else road.heading + 2,
                    origin=road.start if forward else end,
                    length=road.length,
                    nodes=road.nodes if forward else road.nodes[::-1],
                    lanes=(2 * len(links), 2 * len(links) + 1),
                )
            )
    paths, connectors = _paths(links, centres)
    walk_nodes, walk_edges = _walk_graph(centres, roads, links, node_of, cols, rows)
    carparks = _carparks(centres, node_of, links, cols, rows, spacing)
    return Town(
        intersections=centres,
        grid=(cols, rows),
        roads=tuple(roads),
        links=tuple(links),
        paths=paths,
        connectors=connectors,
        exits={(lk.nodes[0], lk.heading): lk.index for lk in links if lk.nodes[0] >= 0},
        walk_nodes=walk_nodes,
        walk_edges=walk_edges,
        carparks=carparks,
        extent=extent,
    )


def _roads(
    centres: np.ndarray, node_of: dict, cols: int, rows: int, spacing: float, arm: float
) -> list[Road]:
    roads: list[Road] = []

    def add(heading: int, start: tuple[float, float], length: float, a: int, b: int) -> None:
        roads.append(
            Road(len(roads), heading, (float(start[0]), float(start[1])), float(length), (a, b))
        )

    inner = spacing - 2 * BOX
    for j in range(rows):
        cx, cy = centres[node_of[(0, j)]]
        add(0, (cx - BOX - arm, cy), arm, -1, node_of[(0, j)])
        for i in range(cols - 1):
            cx, cy = centres[node_of[(i, j)]]
            add(0, (cx + BOX, cy), inner, node_of[(i, j)], node_of[(i + 1, j)])
        cx, cy = centres[node_of[(cols - 1, j)]]
        add(0, (cx + BOX, cy), arm, node_of[(cols - 1, j)], -1)
    for i in range(cols):
        cx, cy = centres[node_of[(i, 0)]]
        add(1, (cx, cy - BOX - arm), arm, -1, node_of[(i, 0)])
        for j in range(rows - 1):
            cx, cy = centres[node_of[(i, j)]]
            add(1, (cx, cy + BOX), inner, node_of[(i, j)], node_of[(i, j + 1)])
        cx, cy = centres[node_of[(i, rows - 1)]]
        add(1, (cx, cy + BOX), arm, node_of[(i, rows - 1)], -1)
    return roads


_MOVES = {"straight": 0, "left": 1, "right": 3}
"""Heading change (quarter turns, CCW) of each movement."""
_LANE_MOVES = {0: ("straight", "left"), 1: ("straight", "right")}
"""Movements allowed from each lane (right-hand traffic: left turns from the inner lane)."""


def allowed_moves(lane: int) -> tuple[str, ...]:
    """Movements a vehicle in ``lane`` may make at the next intersection."""
    return _LANE_MOVES[lane]


def move_heading(heading: int, move: str) -> int:
    """Heading after ``move`` from ``heading``."""
    return (heading + _MOVES[move]) % 4


def _paths(
    links: list[Link], centres: np.ndarray
) -> tuple[tuple[Path, ...], dict[tuple[int, int], int]]:
    specs: list[dict] = []
    for lk in links:
        for lane in (0, 1):
            specs.append(
                dict(
                    link=lk.index,
                    lane=lane,
                    node=lk.nodes[1],
                    turn="",
                    start=lk.point(0.0, lane_offset(lane)),
                    yaw0=lk.yaw,
                    curvature=0.0,
                    length=lk.length,
                    speed_limit=math.inf,
                )
            )
    exits = {(lk.nodes[0], lk.heading): lk for lk in links if lk.nodes[0] >= 0}
    connectors: dict[tuple[int, int], int] = {}
    edges: list[tuple[int, int]] = []
    for lk in links:
        node = lk.nodes[1]
        if node < 0:
            continue
        for lane in (0, 1):
            src = lk.lanes[lane]
            for move in _LANE_MOVES[lane]:
                out = exits[(node, move_heading(lk.heading, move))]
                off = lane_offset(lane)
                if move == "straight":
                    curvature, length = 0.0, 2 * BOX
                else:
                    radius = BOX - off if move == "left" else BOX + off
                    curvature = (1.0 if move == "left" else -1.0) / radius
                    length = math.pi / 2 * radius
                limit = math.sqrt(TURN_LATERAL_ACC / abs(curvature)) if curvature else math.inf
                index = len(specs)
                specs.append(
                    dict(
                        link=-1,
                        lane=lane,
                        node=node,
                        turn=move,
                        start=lk.point(lk.length, off),
                        yaw0=lk.yaw,
                        curvature=curvature,
                        length=length,
                        speed_limit=limit,
                    )
                )
                connectors[(src, out.index)] = index
                edges += [(src, index), (index, out.lanes[lane])]
    succ: dict[int, list[int]] = {i: [] for i in range(len(specs))}
    pred: dict[int, list[int]] = {i: [] for i in range(len(specs))}
    for a, b in edges:
        succ[a].append(b)
        pred[b].append(a)
    paths = tuple(
        Path(
            index=i,
            successors=tuple(succ[i]),
            predecessors=tuple(pred[i]),
            start=(float(sp["start"][0]), float(sp["start"][1])),
            **{k: v for k, v in sp.items() if k != "start"},
        )
        for i, sp in enumerate(specs)
    )
    return paths, connectors


def _walk_graph(
    centres: np.ndarray, roads: list[Road], links: list[Link], node_of: dict, cols: int, rows: int
) -> tuple[np.ndarray, tuple[WalkEdge, ...]]:
    """Walk nodes sit at both ends of every crosswalk (and at the map edge for arms)."""
    mid = 0.5 * (CROSSWALK[0] + CROSSWALK[1])
    nodes: list[tuple[float, float]] = []
    key: dict[tuple, int] = {}

    def node(k: tuple, xy: np.ndarray) -> int:
        if k not in key:
            key[k] = len(nodes)
            nodes.append((float(xy[0]), float(xy[1])))
        return key[k]

    def at(inter: int, heading: int, side: int) -> int:
        u = np.array(HEADINGS[heading])
        n = np.array(HEADINGS[(heading + 1) % 4])
        return node(("x", inter, heading, side), centres[inter] + mid * u + side * WALK_LINE * n)

    edges: list[WalkEdge] = []

    def edge(
        a: int,
        b: int,
        pts: np.ndarray,
        kind: str,
        road: int = -1,
        road_s: float = 0.0,
        inter: int = -1,
    ) -> None:
        edges.append(WalkEdge(len(edges), (a, b), np.round(pts, 6), kind, road, road_s, inter))

    road_at = {}
    for r in roads:
        for end, inter in enumerate(r.nodes):
            if inter >= 0:
                road_at[(inter, r.heading if end == 0 else r.heading + 2)] = (r, end)
    for inter in range(len(centres)):
        c = centres[inter]
        for h in range(4):
            u = np.array(HEADINGS[h])
            n = np.array(HEADINGS[(h + 1) % 4])
            a, b = at(inter, h, -1), at(inter, h, 1)
            r, end = road_at[(inter, h)]
            s_along = (mid - BOX) if end == 0 else r.length - (mid - BOX)
            edge(a, b, np.array([nodes[a], nodes[b]]), "crosswalk", r.index, s_along, inter)
            corner = c + BOX * (u + n)
            ang = np.linspace(math.atan2(-n[1], -n[0]), math.atan2(-n[1], -n[0]) - math.pi / 2, 7)
            arc = corner + (BOX - WALK_LINE) * np.stack([np.cos(ang), np.sin(ang)], -1)
            pts = np.vstack([nodes[b], arc, nodes[at(inter, (h + 1) % 4, -1)]])
            edge(b, at(inter, (h + 1) % 4, -1), pts, "corner", inter=inter)
    for r in roads:
        u = np.array(HEADINGS[r.heading])
        n = np.array(HEADINGS[(r.heading + 1) % 4])
        start = np.array(r.start)
        for side in (-1, 1):
            ends = []
            for end, inter in enumerate(r.nodes):
                if inter >= 0:
                    h = r.heading if end == 0 else r.heading + 2
                    ends.append(at(inter, h % 4, side if end == 0 else -side))
                else:
                    s = 0.0 if end == 0 else r.length
                    ends.append(
                        node(("edge", r.index, end, side), start + s * u + side * WALK_LINE * n)
                    )
            edge(ends[0], ends[1], np.array([nodes[ends[0]], nodes[ends[1]]]), "sidewalk")
    return np.array(nodes), tuple(edges)


def _carparks(
    centres: np.ndarray, node_of: dict, links: list[Link], cols: int, rows: int, spacing: float
) -> tuple[Carpark, ...]:
    """A carpark behind the north walkway of the south road of every third city block."""
    westbound = {(lk.nodes[1], lk.nodes[0]): lk for lk in links if lk.heading == 2}
    parks = []
    for j in range(rows - 1):
        for i in range(cols - 1):
            if (i + 2 * j) % 3:
                continue
            a, b = node_of[(i, j)], node_of[(i + 1, j)]
            link = westbound[(a, b)]
            cx = centres[a][0] + spacing / 2
            y_road = centres[a][1]
            half = min(30.0, spacing / 2 - BOX - 10.0)
            y0, y1 = y_road + WALK_OUTER, y_road + WALK_OUTER + CARPARK_DEPTH
            outline = np.array([(cx - half, y0), (cx + half, y0), (cx + half, y1), (cx - half, y1)])
            driveway = np.array(
                [
                    (cx - 3.5, y_road + CURB),
                    (cx + 3.5, y_road + CURB),
                    (cx + 3.5, y0),
                    (cx - 3.5, y0),
                ]
            )
            n_slots = int((2 * half - 1.0) // SLOT_WIDTH)
            xs = cx - (n_slots - 1) * SLOT_WIDTH / 2 + SLOT_WIDTH * np.arange(n_slots)
            front = xs[np.abs(xs - cx) > 4.5]
            slots = np.concatenate(  # nose-in from the central aisle
                [
                    np.stack(
                        [front, np.full_like(front, y0 + 2.75), np.full_like(front, -math.pi / 2)],
                        -1,
                    ),
                    np.stack([xs, np.full_like(xs, y1 - 2.75), np.full_like(xs, math.pi / 2)], -1),
                ]
            )
            parks.append(Carpark(outline, driveway, link.index, slots, math.pi / 2))
    return tuple(parks)
