"""Map geometry per location, with a spatial index, rasterized into a sample's planning frame.

`MapIndex` packs every layer of one location (canonical logs, global metres) into flat vertex
arrays with ring/polygon offsets and an STRtree over the geometries' bounding boxes, so that a
query costs O(log n + hits) however large the map is. `rasterize_map` transforms the hits into the
planning frame and draws the nine binary layers of DESIGN section 5 (polygon layers by the exact
cell-centre rule, line layers as cells whose centre lies within ``map.line_half_width`` of a line)
plus the truncated distance fields the static-map risk needs.
"""

from __future__ import annotations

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

    @property
    def count(self) -> int:
        return len(self.poly_start) - 1

    def take(self, ids: np.ndarray) -> "PackedGeometry":
        """The geometries ``ids`` (int array), repacked."""
        ids = np.sort(np.asarray(ids, dtype=np.int64))
        r0, r1 = self.poly_start[ids], self.poly_start[ids + 1]
        rings = _ranges(r0, r1)
        v0, v1 = self.ring_start[rings], self.ring_start[rings + 1]
        verts = _ranges(v0, v1)
        ring_start = np.concatenate([[0], np.cumsum(v1 - v0)]).astype(np.int64)
        poly_start = np.concatenate([[0], np.cumsum(r1 - r0)]).astype(np.int64)
        return PackedGeometry(self.xy[verts], ring_start, poly_start)

    def transformed(self, frame: Frame) -> "PackedGeometry":
        """Ground geometry (z = 0) in ``frame``'s (x, y)."""
        return PackedGeometry(np.ascontiguousarray(frame.points_xy(self.xy)), self.ring_start, self.poly_start)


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


class MapIndex:
    """All layers of one location's map, packed and spatially indexed (global frame).

    Args:
        table: the location's canonical map table (riskprep.sources.base.MAP_SCHEMA).
    """

    def __init__(self, table: pa.Table) -> None:
        layers = table.column("layer").to_pylist()
        rings = table.column("rings").to_pylist()
        self.layers: dict[str, PackedGeometry] = {}
        self._trees: dict[str, shapely.STRtree] = {}
        for layer in MAP_LAYERS:
            geoms = [r for l, r in zip(layers, rings) if l == layer]
            packed = _pack(geoms)
            self.layers[layer] = packed
            boxes = []
            for g in range(packed.count):
                pts = packed.xy[packed.ring_start[packed.poly_start[g]]:packed.ring_start[packed.poly_start[g + 1]]]
                boxes.append(shapely.box(*pts.min(0), *pts.max(0)))
            self._trees[layer] = shapely.STRtree(boxes)

    def query(self, layer: str, bounds: tuple[float, float, float, float]) -> PackedGeometry:
        """Geometries of ``layer`` whose bounding box meets ``bounds`` = (xmin, ymin, xmax, ymax)."""
        ids = self._trees[layer].query(shapely.box(*bounds))
        return self.layers[layer].take(ids)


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
        [[grid.x_min - margin, grid.y_min - margin], [grid.x_max + margin, grid.y_min - margin],
         [grid.x_max + margin, grid.y_max + margin], [grid.x_min - margin, grid.y_max + margin]]
    )
    inv = frame.inverse()
    pts = np.column_stack([corners, np.zeros(4)]) @ inv.rotation.T + inv.translation
    lo, hi = pts[:, :2].min(0), pts[:, :2].max(0)
    return (float(lo[0]), float(lo[1]), float(hi[0]), float(hi[1]))


def rasterize_map(index: MapIndex, frame: Frame, grid: RasterGrid, spec: CacheSpec) -> MapRaster:
    """The nine layers and the static-map distance fields around ``frame``'s origin."""
    bounds = grid_bounds(grid, frame, spec.map.query_margin)
    x_min, y_max, res, h, w = grid.params
    layers = np.zeros((len(MAP_LAYERS), h, w), dtype=np.uint8)
    distance: dict[str, np.ndarray] = {}
    for k, layer in enumerate(MAP_LAYERS):
        geom = index.query(layer, bounds).transformed(frame)
        if layer in POLYGON_LAYERS:
            fill_polygons(layers[k], geom.xy, geom.ring_start, geom.poly_start, 1, x_min, y_max, res)
        if layer in LINE_LAYERS or layer in DISTANCE_LAYERS:
            dist = np.full((h, w), np.inf)
            polyline_distance(dist, geom.xy, geom.ring_start, layer == "ped_crossing",
                              distance_radius(spec, layer), x_min, y_max, res)
            if layer in LINE_LAYERS:
                layers[k] = dist < spec.map.line_half_width
            if layer in DISTANCE_LAYERS:
                distance[layer] = dist
    return MapRaster(layers, distance)
