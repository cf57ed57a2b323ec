"""The town as a nuScenes map-expansion v1.3 JSON object (all 19 top-level keys).

Geometry is shared the way the devkit expects: every vertex is one ``node`` record (vertices are
snapped to 1 mm and deduplicated), so touching lanes, road blocks and road segments share node
tokens and ``NuScenesMap.get_next_roads`` works; identical edge lines are one ``line`` record.
Lanes are cut into pieces of about `LANE_PIECE_M`; road segments are whole roads between
intersection boxes (``is_intersection`` false) and the intersection boxes themselves (true); road
blocks are the pieces of one direction. The drivable area is the union of roads, intersections,
carparks and driveways (one record, one polygon per connected part, city blocks as holes).
"""

from __future__ import annotations

import math

import numpy as np
import shapely
from shapely.geometry import Polygon
from shapely.geometry.polygon import orient

from .config import LOCATIONS
from .tokens import token
from .town import (
    BOX,
    CORNER_RADIUS,
    CROSSWALK,
    CURB,
    HEADINGS,
    LANE_EDGE,
    LANE_PIECE_M,
    LANE_WIDTH,
    STOP_LINE,
    WALK_OUTER,
    Link,
    Town,
    lane_offset,
    path_pose,
)

MAP_VERSION = "1.3"
_EMPTY_LAYERS = (
    "polygon",
    "line",
    "node",
    "drivable_area",
    "road_segment",
    "road_block",
    "lane",
    "ped_crossing",
    "walkway",
    "stop_line",
    "carpark_area",
    "road_divider",
    "lane_divider",
    "traffic_light",
    "lane_connector",
)
_STRAIGHT_RADIUS = 999.999
_BLOCK_OFFSETS = (0.0, -LANE_WIDTH, -LANE_EDGE, -CURB)
"""Left-normal offsets of the nodes across one direction of a road (divider to curb)."""


class _Geometry:
    """Node, line and polygon registries with shared, mm-snapped nodes."""

    def __init__(self, namespace: str) -> None:
        self.ns = namespace
        self.nodes: list[dict] = []
        self.lines: list[dict] = []
        self.polygons: list[dict] = []
        self._node: dict[tuple[int, int], str] = {}
        self._line: dict[tuple[str, ...], str] = {}

    def node(self, xy) -> str:
        key = (int(round(float(xy[0]) * 1000)), int(round(float(xy[1]) * 1000)))
        if key not in self._node:
            tok = token(self.ns, "node", *key)
            self._node[key] = tok
            self.nodes.append({"token": tok, "x": key[0] / 1000, "y": key[1] / 1000})
        return self._node[key]

    def ring(self, points) -> list[str]:
        """Node tokens of a polyline or ring, consecutive duplicates (after snapping) removed."""
        out: list[str] = []
        for p in points:
            t = self.node(p)
            if not out or out[-1] != t:
                out.append(t)
        return out

    def line(self, points) -> str:
        nodes = tuple(self.ring(points))
        if nodes not in self._line:
            tok = token(self.ns, "line", len(self.lines))
            self._line[nodes] = tok
            self.lines.append({"node_tokens": list(nodes), "token": tok})
        return self._line[nodes]

    def polygon(self, exterior, holes=()) -> str:
        ext = self.ring(exterior)
        if len(ext) > 1 and ext[0] == ext[-1]:
            ext = ext[:-1]
        hole_recs = []
        for h in holes:
            ring = self.ring(h)
            if len(ring) > 1 and ring[0] == ring[-1]:
                ring = ring[:-1]
            hole_recs.append({"node_tokens": ring})
        tok = token(self.ns, "polygon", len(self.polygons))
        self.polygons.append({"exterior_node_tokens": ext, "holes": hole_recs, "token": tok})
        return tok


def _pieces(length: float) -> np.ndarray:
    """Piece boundaries along a link: equal pieces of about `LANE_PIECE_M`."""
    return np.linspace(0.0, length, max(1, round(length / LANE_PIECE_M)) + 1)


def _rect(lk: Link, s0: float, s1: float, u0: float, u1: float) -> list[tuple[float, float]]:
    """Counter-clockwise rectangle in link coordinates (s along, u left; requires u0 > u1)."""
    return [lk.point(s0, u0), lk.point(s0, u1), lk.point(s1, u1), lk.point(s1, u0)]


def _arc(centre: np.ndarray, radius: float, a0: float, a1: float, n: int) -> np.ndarray:
    ang = np.linspace(a0, a1, n)
    return centre + radius * np.stack([np.cos(ang), np.sin(ang)], -1)


def _corner_arc(centre_xy: np.ndarray, heading: int, radius: float, n: int = 7) -> np.ndarray:
    """Fillet arc of the corner between roads leaving in ``heading`` and ``heading + 1``."""
    u, nrm = np.array(HEADINGS[heading]), np.array(HEADINGS[(heading + 1) % 4])
    corner = centre_xy + BOX * (u + nrm)
    a0 = math.atan2(-nrm[1], -nrm[0])
    return _arc(corner, radius, a0, a0 - math.pi / 2, n)


def _pose(x: float, y: float, yaw: float) -> list[float]:
    return [round(float(x), 6), round(float(y), 6), round(float(yaw), 9)]


def town_map(town: Town, location: str) -> dict:
    """The map-expansion JSON object of ``town`` written as ``location``."""
    cols, rows = town.grid
    g = _Geometry(
        f"riskworld-synth/map/{location}/{cols}x{rows}/{town.extent[0]:.1f}x{town.extent[1]:.1f}"
    )
    paths = town.paths
    layers: dict[str, list] = {k: [] for k in _EMPTY_LAYERS if k not in ("polygon", "line", "node")}
    arcline: dict[str, list] = {}
    connectivity: dict[str, dict] = {}
    drivable_tok = token(g.ns, "drivable_area", 0)

    road_seg = {r.index: token(g.ns, "road_segment", r.index) for r in town.roads}
    inter_seg = {i: token(g.ns, "intersection", i) for i in range(len(town.intersections))}
    lane_tok = {}  # (path, piece) -> token
    block_tok = {}  # (link, piece) -> token
    pieces = {lk.index: _pieces(lk.length) for lk in town.links}
    for lk in town.links:
        for k in (0, 1):
            for p in range(len(pieces[lk.index]) - 1):
                lane_tok[(lk.lanes[k], p)] = token(g.ns, "lane", lk.index, k, p)
        for p in range(len(pieces[lk.index]) - 1):
            block_tok[(lk.index, p)] = token(g.ns, "road_block", lk.index, p)
    conn_tok = {p.index: token(g.ns, "lane_connector", p.index) for p in paths if p.link < 0}

    def first_piece(path: int) -> str:
        return lane_tok[(path, 0)]

    def last_piece(path: int) -> str:
        lk = town.links[paths[path].link]
        return lane_tok[(path, len(pieces[lk.index]) - 2)]

    # Roads: segments (whole road), blocks and lanes (pieces per direction), dividers.
    for r in town.roads:
        fwd = town.links[2 * r.index]
        b = pieces[fwd.index]
        ends = [-CURB, -LANE_EDGE, -LANE_WIDTH, 0.0, LANE_WIDTH, LANE_EDGE, CURB]
        ring = [fwd.point(s, -CURB) for s in b] + [fwd.point(r.length, u) for u in ends[1:]]
        ring += [fwd.point(s, CURB) for s in b[::-1][1:]] + [
            fwd.point(0.0, u) for u in ends[::-1][1:-1]
        ]
        layers["road_segment"].append(
            {
                "drivable_area_token": drivable_tok,
                "is_intersection": False,
                "polygon_token": g.polygon(ring),
                "token": road_seg[r.index],
            }
        )
        div = g.line([fwd.point(s, 0.0) for s in b])
        layers["road_divider"].append(
            {
                "line_token": div,
                "road_segment_token": road_seg[r.index],
                "token": token(g.ns, "road_divider", r.index),
            }
        )
    for lk in town.links:
        b = pieces[lk.index]
        n_p = len(b) - 1
        for p in range(n_p):
            s0, s1 = b[p], b[p + 1]
            ring = [lk.point(s0, u) for u in _BLOCK_OFFSETS] + [
                lk.point(s1, u) for u in _BLOCK_OFFSETS[::-1]
            ]
            layers["road_block"].append(
                {
                    "from_edge_line_token": g.line([lk.point(s0, u) for u in _BLOCK_OFFSETS]),
                    "polygon_token": g.polygon(ring),
                    "road_segment_token": road_seg[lk.road],
                    "to_edge_line_token": g.line([lk.point(s1, u) for u in _BLOCK_OFFSETS]),
                    "token": block_tok[(lk.index, p)],
                }
            )
            for k in (0, 1):
                u_in, u_out = -k * LANE_WIDTH, -(k + 1) * LANE_WIDTH
                left_type = "DOUBLE_SOLID_YELLOW" if k == 0 else "DOUBLE_DASHED_WHITE"
                right_type = "DOUBLE_DASHED_WHITE" if k == 0 else "SINGLE_SOLID_WHITE"
                path = lk.lanes[k]
                tok = lane_tok[(path, p)]
                layers["lane"].append(
                    {
                        "from_edge_line_token": g.line([lk.point(s0, u_in), lk.point(s0, u_out)]),
                        "lane_type": "CAR",
                        "left_lane_divider_segments": [
                            {"node_token": g.node(lk.point(s, u_in)), "segment_type": left_type}
                            for s in (s0, s1)
                        ],
                        "polygon_token": g.polygon(_rect(lk, s0, s1, u_in, u_out)),
                        "right_lane_divider_segments": [
                            {"node_token": g.node(lk.point(s, u_out)), "segment_type": right_type}
                            for s in (s0, s1)
                        ],
                        "to_edge_line_token": g.line([lk.point(s1, u_in), lk.point(s1, u_out)]),
                        "token": tok,
                    }
                )
                c0, c1 = lk.point(s0, lane_offset(k)), lk.point(s1, lane_offset(k))
                arcline[tok] = [
                    {
                        "end_pose": _pose(*c1, lk.yaw),
                        "radius": _STRAIGHT_RADIUS,
                        "segment_length": [0.0, round(s1 - s0, 6), 0.0],
                        "shape": "LSR",
                        "start_pose": _pose(*c0, lk.yaw),
                    }
                ]
                incoming = (
                    [lane_tok[(path, p - 1)]]
                    if p
                    else [conn_tok[c] for c in paths[path].predecessors]
                )
                outgoing = (
                    [lane_tok[(path, p + 1)]]
                    if p < n_p - 1
                    else [conn_tok[c] for c in paths[path].successors]
                )
                connectivity[tok] = {"incoming": incoming, "outgoing": outgoing}
        nodes = [lk.point(s, -LANE_WIDTH) for s in b]
        layers["lane_divider"].append(
            {
                "lane_divider_segments": [
                    {"node_token": g.node(p), "segment_type": "DOUBLE_DASHED_WHITE"} for p in nodes
                ],
                "line_token": g.line(nodes),
                "token": token(g.ns, "lane_divider", lk.index),
            }
        )
        layers["walkway"].append(
            {
                "polygon_token": g.polygon(_rect(lk, 0.0, lk.length, -CURB, -WALK_OUTER)),
                "token": token(g.ns, "walkway", "side", lk.index),
            }
        )

    # Lane connectors through the intersections.
    arr = town.path_arrays()
    for p in paths:
        if p.link >= 0:
            continue
        s = np.linspace(0.0, p.length, max(2, math.ceil(p.length / 2.0)) + 1)
        start = arr["start"][p.index]
        left = np.stack(path_pose(start, p.yaw0, p.curvature, s, LANE_WIDTH / 2)[:2], -1)
        right = np.stack(path_pose(start, p.yaw0, p.curvature, s, -LANE_WIDTH / 2)[:2], -1)
        tok = conn_tok[p.index]
        layers["lane_connector"].append(
            {"polygon_token": g.polygon(np.vstack([right, left[::-1]])), "token": tok}
        )
        ex, ey, eyaw = path_pose(start, p.yaw0, p.curvature, p.length)
        if p.turn == "straight":
            shape, radius, seg = "LSR", _STRAIGHT_RADIUS, [0.0, round(p.length, 6), 0.0]
        else:
            shape = "LSL" if p.turn == "left" else "RSR"
            radius, seg = 1 / abs(p.curvature), [round(p.length, 6), 0.0, 0.0]
        yaw_end = (float(eyaw) + math.pi) % (2 * math.pi) - math.pi
        arcline[tok] = [
            {
                "end_pose": _pose(ex, ey, yaw_end),
                "radius": round(radius, 6),
                "segment_length": seg,
                "shape": shape,
                "start_pose": _pose(*start, p.yaw0),
            }
        ]
        connectivity[tok] = {
            "incoming": [last_piece(q) for q in p.predecessors],
            "outgoing": [first_piece(q) for q in p.successors],
        }

    # Intersections: segment polygons, corner walkways, crosswalks, lights and stop lines.
    road_at: dict[tuple[int, int], int] = {}
    for lk in town.links:
        if lk.nodes[0] >= 0:
            road_at[(lk.nodes[0], lk.heading)] = lk.road
    cross_tok: dict[tuple[int, int], str] = {}
    for i, c in enumerate(town.intersections):
        ring: list = []
        for h in range(4):
            u, nrm = np.array(HEADINGS[h]), np.array(HEADINGS[(h + 1) % 4])
            ring += [
                c + BOX * u + t * nrm
                for t in (-CURB, -LANE_EDGE, -LANE_WIDTH, 0.0, LANE_WIDTH, LANE_EDGE, CURB)
            ]
            ring += list(_corner_arc(c, h, CORNER_RADIUS)[1:-1])
            outer = _corner_arc(c, h, CORNER_RADIUS)
            inner = _corner_arc(c, h, CORNER_RADIUS - (WALK_OUTER - CURB))
            layers["walkway"].append(
                {
                    "polygon_token": g.polygon(np.vstack([outer, inner[::-1]])),
                    "token": token(g.ns, "walkway", "corner", i, h),
                }
            )
            band = [
                c + d * u + t * nrm
                for d, t in (
                    (CROSSWALK[0], -CURB),
                    (CROSSWALK[1], -CURB),
                    (CROSSWALK[1], CURB),
                    (CROSSWALK[0], CURB),
                )
            ]
            tok = token(g.ns, "ped_crossing", i, h)
            cross_tok[(i, h)] = tok
            layers["ped_crossing"].append(
                {
                    "polygon_token": g.polygon(band),
                    "road_segment_token": road_seg[road_at[(i, h)]],
                    "token": tok,
                }
            )
        layers["road_segment"].append(
            {
                "drivable_area_token": drivable_tok,
                "is_intersection": True,
                "polygon_token": g.polygon(ring),
                "token": inter_seg[i],
            }
        )

    for lk in town.links:
        n_p = len(pieces[lk.index]) - 1
        if lk.nodes[0] >= 0:
            # leaving an intersection: turning traffic yields at the exit crosswalk
            d0, d1 = BOX - CROSSWALK[0] + 0.5, BOX - CROSSWALK[0] + 1.5
            layers["stop_line"].append(
                {
                    "ped_crossing_tokens": [cross_tok[(lk.nodes[0], lk.heading)]],
                    "polygon_token": g.polygon(_rect(lk, -d1, -d0, 0.0, -LANE_EDGE)),
                    "road_block_token": block_tok[(lk.index, 0)],
                    "stop_line_type": "PED_CROSSING",
                    "token": token(g.ns, "stop_line", "ped", lk.index),
                    "traffic_light_tokens": [],
                }
            )
        node = lk.nodes[1]
        if node < 0:
            continue
        s_stop = lk.length - (STOP_LINE[0] - BOX)
        light = token(g.ns, "traffic_light", lk.index)
        exits = [town.exits[(node, (lk.heading + m) % 4)] for m in (0, 1, 3)]
        to_blocks = [block_tok[(e, 0)] for e in exits]
        lx, ly = lk.point(s_stop, -(CURB + 0.75))
        layers["traffic_light"].append(
            {
                "from_road_block_token": block_tok[(lk.index, n_p - 1)],
                "items": [
                    {
                        "color": color,
                        "rel_pos": {
                            "rx": 0.0,
                            "ry": 0.0,
                            "rz": 0.0,
                            "tx": 0.0,
                            "ty": 0.0,
                            "tz": tz,
                        },
                        "shape": "CIRCLE",
                        "to_road_block_tokens": to_blocks,
                    }
                    for color, tz in (("RED", 0.6), ("YELLOW", 0.3), ("GREEN", 0.0))
                ],
                "line_token": g.line(
                    [lk.point(s_stop, -(CURB + 0.5)), lk.point(s_stop, -(CURB + 1.0))]
                ),
                "pose": {
                    "rx": 0.0,
                    "ry": 0.0,
                    "rz": round((lk.yaw + math.pi) % (2 * math.pi), 9),
                    "tx": round(lx, 3),
                    "ty": round(ly, 3),
                    "tz": 4.0,
                },
                "token": light,
                "traffic_light_type": "VERTICAL",
            }
        )
        layers["stop_line"].append(
            {
                "ped_crossing_tokens": [],
                "polygon_token": g.polygon(
                    _rect(lk, lk.length - (STOP_LINE[1] - BOX), s_stop, 0.0, -LANE_EDGE)
                ),
                "road_block_token": block_tok[(lk.index, n_p - 1)],
                "stop_line_type": "TRAFFIC_LIGHT",
                "token": token(g.ns, "stop_line", "light", lk.index),
                "traffic_light_tokens": [light],
            }
        )

    for k, park in enumerate(town.carparks):
        lk = town.links[park.link]
        centre = park.driveway.mean(axis=0)
        s_drive = float(np.dot(centre - np.array(lk.origin), HEADINGS[lk.heading]))
        b = pieces[lk.index]
        piece = int(np.clip(np.searchsorted(b, s_drive) - 1, 0, len(b) - 2))
        layers["carpark_area"].append(
            {
                "orientation": round(park.orientation, 9),
                "polygon_token": g.polygon(park.outline),
                "road_block_token": block_tok[(lk.index, piece)],
                "token": token(g.ns, "carpark_area", k),
            }
        )

    layers["drivable_area"] = [
        {
            "polygon_tokens": [g.polygon(*ring) for ring in _drivable_rings(town)],
            "token": drivable_tok,
        }
    ]
    return {
        "arcline_path_3": arcline,
        "canvas_edge": [round(town.extent[0], 3), round(town.extent[1], 3)],
        "connectivity": connectivity,
        **layers,
        "line": g.lines,
        "node": g.nodes,
        "polygon": g.polygons,
        "version": MAP_VERSION,
    }


def _drivable_rings(town: Town) -> list[tuple[np.ndarray, list[np.ndarray]]]:
    """(exterior, holes) of each connected drivable part: roads incl. parking strips,
    intersection boxes with curb fillets, carparks and their driveways."""
    parts = []
    for r in town.roads:
        fwd = town.links[2 * r.index]
        parts.append(Polygon(_rect(fwd, 0.0, r.length, CURB, -CURB)))
    for c in town.intersections:
        ring = []
        for h in range(4):
            u, nrm = np.array(HEADINGS[h]), np.array(HEADINGS[(h + 1) % 4])
            ring += [c + BOX * u - CURB * nrm]
            ring += list(_corner_arc(c, h, CORNER_RADIUS))
        parts.append(Polygon(ring))
    for park in town.carparks:
        parts += [Polygon(park.outline), Polygon(park.driveway)]
    parts = [shapely.set_precision(p, 0.001) for p in parts]
    union = shapely.union_all(parts, grid_size=0.001)
    polys = list(union.geoms) if hasattr(union, "geoms") else [union]
    out = []
    for poly in sorted(polys, key=lambda p: p.bounds):
        poly = orient(poly, 1.0)
        out.append(
            (
                np.asarray(poly.exterior.coords)[:-1],
                [np.asarray(h.coords)[:-1] for h in poly.interiors],
            )
        )
    return out


def stub_map(location: str) -> dict:
    """A valid, empty map-expansion object (for the locations the town does not use)."""
    assert location in LOCATIONS
    return {
        "arcline_path_3": {},
        "canvas_edge": [3000.0, 3000.0],
        "connectivity": {},
        **{k: [] for k in _EMPTY_LAYERS},
        "version": MAP_VERSION,
    }
