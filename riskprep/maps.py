"""Map geometry per location, with a spatial index, rasterized into a sample's planning frame.

`MapIndex` packs every layer of one location (canonical logs, global metres) into flat vertex arrays
with ring/polygon offsets and an STRtree over the geometries' bounding boxes, so that a query costs
O(log n + hits) however large the map is. `rasterize_map` transforms the hits into the planning
frame and draws the nine binary layers of the DRF channels section of docs/cache.md (polygon layers
by the exact cell-centre rule, line layers as cells whose centre lies within ``map.line_half_width``
of a line) plus the truncated distance fields the static-map risk needs.
"""

from __future__ import annotations

import contextlib
from collections.abc import Iterator
from dataclasses import dataclass

import numpy as np
import pyarrow as pa
import shapely

from riskprep.geometry import Frame
from riskprep.raster.grid import RasterGrid
from riskprep.raster.lines import polyline_distance
from riskprep.raster.polygons import fill_polygons
from riskprep.spec import LINE_LAYERS, MAP_LAYERS, POLYGON_LAYERS, CacheSpec

DISTANCE_LAYERS = ("road_edge", "road_divider", "lane_divider", "ped_crossing")
"""Layers whose distance field feeds the static-map potentials (ped_crossing: its outline)."""


@dataclass(frozen=True)
class PackedGeometry:
    """Polygons or polylines packed for the kernels.

    Attributes:
        xy: (P, 2) float64 vertices, metres.
        ring_start: (R + 1,) int64 vertex offsets of the rings.
        poly_start: (G + 1,) int64 ring offsets of the geometries (a line is one ring).
    """

    xy: np.ndarray
    ring_start: np.ndarray
    poly_start: np.ndarray

    def take(self, ids: np.ndarray) -> PackedGeometry:
        """The geometries ``ids`` (int array), repacked."""
        ids = np.sort(np.asarray(ids, dtype=np.int64))
        r0, r1 = self.poly_start[ids], self.poly_start[ids + 1]
        rings = _ranges(r0, r1)
        v0, v1 = self.ring_start[rings], self.ring_start[rings + 1]
        verts = _ranges(v0, v1)
        ring_start = np.concatenate([[0], np.cumsum(v1 - v0)]).astype(np.int64)
        poly_start = np.concatenate([[0], np.cumsum(r1 - r0)]).astype(np.int64)
        return PackedGeometry(self.xy[verts], ring_start, poly_start)

    def transformed(self, frame: Frame) -> PackedGeometry:
        """Ground geometry (z = 0) in ``frame``'s (x, y)."""
        return PackedGeometry(
            np.ascontiguousarray(frame.points_xy(self.xy)), self.ring_start, self.poly_start
        )


def _ranges(start: np.ndarray, stop: np.ndarray) -> np.ndarray:
    """Concatenation of ``arange(start[k], stop[k])`` for every k (vectorized)."""
    lengths = stop - start
    total = int(lengths.sum())
    if total == 0:
        return np.zeros(0, dtype=np.int64)
    offsets = np.repeat(start - np.concatenate([[0], np.cumsum(lengths)[:-1]]), lengths)
    return (offsets + np.arange(total)).astype(np.int64)


def _pack(rings_per_geometry: list[list[list[float]]]) -> PackedGeometry:
    flat, ring_len, poly_len = [], [], []
    for rings in rings_per_geometry:
        poly_len.append(len(rings))
        for ring in rings:
            pts = np.asarray(ring, dtype=np.float64).reshape(-1, 2)
            flat.append(pts)
            ring_len.append(len(pts))
    xy = np.concatenate(flat) if flat else np.zeros((0, 2))
    ring_start = np.concatenate([[0], np.cumsum(ring_len)]).astype(np.int64)
    poly_start = np.concatenate([[0], np.cumsum(poly_len)]).astype(np.int64)
    return PackedGeometry(np.ascontiguousarray(xy), ring_start, poly_start)


TILE = 32.0
"""Metres; polygons larger than this are cut into tiles of this size at indexing time."""

LINE_CHUNK = 16
"""Polylines are split into pieces of at most this many segments at indexing time."""


def _tiles(rings: list[list[float]]) -> list[list[np.ndarray]]:
    """A polygon (exterior + holes) as pieces no larger than `TILE`: their union is the polygon.

    The pieces are the polygon's intersections with the `TILE` grid's squares (multiples of
    `TILE` in global metres), found by halving: the polygon is clipped (GEOS rectangle clipping) to
    each half of its tile range, recursively, so each clip works on the part left near its squares
    (a city-wide drivable-area polygon of 10,000 vertices takes ~0.05 s instead of ~2.5 s for one
    overlay per square). Invalid polygons are kept whole (clipping needs valid input; the even-odd
    fill does not).
    """
    pts = [np.asarray(r, dtype=np.float64).reshape(-1, 2) for r in rings]
    lo, hi = pts[0].min(0), pts[0].max(0)
    polygon = shapely.Polygon(pts[0], pts[1:])
    if np.all(hi - lo <= TILE) or not polygon.is_valid:
        return [pts]
    k0 = np.floor(lo / TILE).astype(np.int64)
    k1 = np.maximum(np.ceil(hi / TILE).astype(np.int64), k0 + 1)
    pieces: dict[tuple[int, int], list[list[np.ndarray]]] = {}
    _clip_tiles(polygon, (int(k0[0]), int(k1[0]), int(k0[1]), int(k1[1])), pieces)
    return [piece for key in sorted(pieces) for piece in pieces[key]]


def _clip_tiles(
    part: shapely.Geometry,
    tiles: tuple[int, int, int, int],
    pieces: dict[tuple[int, int], list[list[np.ndarray]]],
) -> None:
    """The polygons of ``part`` in each square of the tile range ``tiles`` = (x0, x1, y0, y1),
    half-open tile indices, into ``pieces`` by square."""
    if part.is_empty:
        return
    x0, x1, y0, y1 = tiles
    if x1 - x0 == 1 and y1 - y0 == 1:
        polys = [p for p in getattr(part, "geoms", [part]) if p.geom_type == "Polygon"]
        pieces[(x0, y0)] = [
            [np.asarray(r.coords) for r in (p.exterior, *p.interiors)]
            for p in polys
            if not p.is_empty
        ]
        return
    if x1 - x0 >= y1 - y0:
        mid = (x0 + x1) // 2
        halves = ((x0, mid, y0, y1), (mid, x1, y0, y1))
    else:
        mid = (y0 + y1) // 2
        halves = ((x0, x1, y0, mid), (x0, x1, mid, y1))
    for a0, a1, b0, b1 in halves:
        clipped = shapely.clip_by_rect(part, a0 * TILE, b0 * TILE, a1 * TILE, b1 * TILE)
        _clip_tiles(clipped, (a0, a1, b0, b1), pieces)


def _chunks(ring: list[float]) -> list[list[np.ndarray]]:
    """A polyline as consecutive pieces of at most `LINE_CHUNK` segments (shared end vertices)."""
    pts = np.asarray(ring, dtype=np.float64).reshape(-1, 2)
    starts = range(0, max(len(pts) - 1, 1), LINE_CHUNK)
    return [[pts[a : a + LINE_CHUNK + 1]] for a in starts]


class MapIndex:
    """All layers of one location's map, packed in one store and spatially indexed (global frame).

    Geometries are stored layer by layer in `MAP_LAYERS` order, so any sorted subset stays grouped
    by layer; one STRtree over their bounding boxes answers a query for all layers at once. Large
    polygons are tiled and long lines chunked first (`TILE`, `LINE_CHUNK`), so that a query
    returns only the vertices near the grid. The pieces rasterize to exactly the same layers:
    polygon layers are unions and line fields minima over segments. ped_crossing polygons are
    kept whole because their outline feeds a distance field.

    Args:
        table: the location's canonical map table (riskprep.sources.base.MAP_SCHEMA).
    """

    def __init__(self, table: pa.Table) -> None:
        layers = table.column("layer").to_pylist()
        rings = table.column("rings").to_pylist()
        geoms, codes = [], []
        for code, layer in enumerate(MAP_LAYERS):
            for lay, r in zip(layers, rings, strict=True):
                if lay != layer:
                    continue
                if layer in LINE_LAYERS:
                    pieces = _chunks(r[0])
                elif layer == "ped_crossing":
                    pieces = [r]
                else:
                    pieces = _tiles(r)
                geoms += pieces
                codes += [code] * len(pieces)
        self.packed = _pack(geoms)
        self.layer_code = np.asarray(codes, dtype=np.int64)
        p = self.packed
        v0, v1 = p.ring_start[p.poly_start[:-1]], p.ring_start[p.poly_start[1:]]
        lo = np.array([p.xy[a:b].min(0) for a, b in zip(v0, v1, strict=True)]).reshape(-1, 2)
        hi = np.array([p.xy[a:b].max(0) for a, b in zip(v0, v1, strict=True)]).reshape(-1, 2)
        self._tree = shapely.STRtree(shapely.box(lo[:, 0], lo[:, 1], hi[:, 0], hi[:, 1]))

    def query(self, bounds: tuple[float, float, float, float]) -> tuple[PackedGeometry, np.ndarray]:
        """Geometries whose bounding box meets ``bounds`` = (xmin, ymin, xmax, ymax), and the
        (len(MAP_LAYERS) + 1,) offsets of each layer's geometries in the result."""
        ids = np.sort(self._tree.query(shapely.box(*bounds)))
        offsets = np.searchsorted(self.layer_code[ids], np.arange(len(MAP_LAYERS) + 1))
        return self.packed.take(ids), offsets


@dataclass(frozen=True)
class MapRaster:
    """The map around one sample, in its planning frame.

    Attributes:
        layers: (9, H, W) uint8 binary layers in `riskprep.spec.MAP_LAYERS` order.
        distance: layer -> (H, W) float64 distance in metres to the nearest line of that layer
            (ped_crossing: to a crossing outline), +inf beyond the layer's truncation radius.
    """

    layers: np.ndarray
    distance: dict[str, np.ndarray]

    def layer(self, name: str) -> np.ndarray:
        return self.layers[MAP_LAYERS.index(name)]


def distance_radius(spec: CacheSpec, layer: str) -> float:
    """Truncation radius (m) of a distance field: enough for its potential and its line mask."""
    radius = getattr(spec.static, layer).truncation
    return max(radius, spec.map.line_half_width) if layer in LINE_LAYERS else radius


def grid_bounds(grid: RasterGrid, frame: Frame, margin: float) -> tuple[float, float, float, float]:
    """Global axis-aligned bounds of the grid (plus ``margin`` metres) seen from ``frame``."""
    corners = np.array(
        [
            [grid.x_min - margin, grid.y_min - margin],
            [grid.x_max + margin, grid.y_min - margin],
            [grid.x_max + margin, grid.y_max + margin],
            [grid.x_min - margin, grid.y_max + margin],
        ]
    )
    inv = frame.inverse()
    pts = np.column_stack([corners, np.zeros(4)]) @ inv.rotation.T + inv.translation
    lo, hi = pts[:, :2].min(0), pts[:, :2].max(0)
    return (float(lo[0]), float(lo[1]), float(hi[0]), float(hi[1]))


def rasterize_map(index: MapIndex, frame: Frame, grid: RasterGrid, spec: CacheSpec) -> MapRaster:
    """The nine layers and the static-map distance fields around ``frame``'s origin."""
    geom, offsets = index.query(grid_bounds(grid, frame, spec.map.query_margin))
    geom = geom.transformed(frame)
    x_min, y_max, res, h, w = grid.params
    layers = np.zeros((len(MAP_LAYERS), h, w), dtype=np.uint8)
    distance: dict[str, np.ndarray] = {}
    for k, layer in enumerate(MAP_LAYERS):
        # absolute ring offsets of this layer
        polys = geom.poly_start[offsets[k] : offsets[k + 1] + 1]
        if layer in POLYGON_LAYERS:
            fill_polygons(layers[k], geom.xy, geom.ring_start, polys, 1, x_min, y_max, res)
        if layer in LINE_LAYERS or layer in DISTANCE_LAYERS:
            dist = np.full((h, w), np.inf)
            rings = geom.ring_start[polys[0] : polys[-1] + 1]
            polyline_distance(
                dist,
                geom.xy,
                rings,
                layer == "ped_crossing",
                distance_radius(spec, layer),
                x_min,
                y_max,
                res,
            )
            if layer in LINE_LAYERS:
                layers[k] = dist < spec.map.line_half_width
            if layer in DISTANCE_LAYERS:
                distance[layer] = dist
    return MapRaster(layers, distance)


def devkit_patch(frame: Frame, grid: RasterGrid) -> tuple[tuple[float, float, float, float], float]:
    """``(patch_box, patch_angle_deg)`` for nuscenes-devkit's ``NuScenesMap.get_map_mask`` that
    covers our grid around ``frame`` with ``canvas_size = (H, W)``: its rows then run along +y
    (reverse them for our row order) and its columns along +x.

    cv2 puts a pixel's centre at the integer coordinate, so the devkit's pixel k stands for the
    patch coordinate k * res where our cell k stands for (k + 0.5) * res; the patch centre is
    shifted by half a cell along both axes so that both sample the same points.
    """
    a = frame.rotation[:2, :2]  # ground points: local = a @ global + t
    inv = np.linalg.inv(a)
    half = 0.5 * grid.res
    local = np.array([(grid.x_min + grid.x_max) / 2 + half, (grid.y_min + grid.y_max) / 2 + half])
    centre = inv @ (local - frame.translation[:2])
    ex = inv @ np.array([1.0, 0.0])
    angle = float(np.degrees(np.arctan2(ex[1], ex[0])))
    return (
        float(centre[0]),
        float(centre[1]),
        grid.y_max - grid.y_min,
        grid.x_max - grid.x_min,
    ), angle


@contextlib.contextmanager
def devkit_line_masks() -> Iterator[None]:
    """nuscenes-devkit's ``NuScenesMapExplorer.mask_for_lines`` made to work under Shapely 2, for
    as long as the block runs: the devkit iterates a ``MultiLineString`` itself (a divider clipped
    into several pieces by the patch, as on real maps), which raises ``TypeError``; here each piece
    is drawn as the devkit draws a line (``cv2.polylines``, 2 px; empty pieces skipped). For the
    devkit comparisons of the tests and the benchmarks (riskprep itself never calls the devkit's
    map rasterizer)."""
    import cv2
    from nuscenes.map_expansion.map_api import NuScenesMapExplorer

    def mask_for_lines(lines, mask: np.ndarray) -> np.ndarray:
        for line in getattr(lines, "geoms", (lines,)):
            if line.is_empty or line.geom_type != "LineString":
                continue
            coords = np.asarray(list(line.coords), np.int32).reshape((-1, 2))
            cv2.polylines(mask, [coords], False, 1, 2)
        return mask

    original = NuScenesMapExplorer.__dict__["mask_for_lines"]
    NuScenesMapExplorer.mask_for_lines = staticmethod(mask_for_lines)
    try:
        yield
    finally:
        NuScenesMapExplorer.mask_for_lines = original
