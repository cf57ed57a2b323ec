"""The raster kernels on random and hostile input (hypothesis): no crash, no write out of bounds,
invalid input (a non-finite value, a size <= 0) skipped, and the references of
test_raster_kernels met wherever the input is valid."""

from __future__ import annotations

import math
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import shapely
from hypothesis import HealthCheck, example, given, settings
from hypothesis import strategies as st
from matplotlib.path import Path as MplPath
from test_raster_kernels import (
    GRID,
    _boxes_reference,
    _centers,
    _distance_reference,
    _normalize_reference,
    _pairs_reference,
    _segments,
)

from riskprep.errors import InputError
from riskprep.geometry import box_corners_xy
from riskprep.raster.boxes import fill_boxes
from riskprep.raster.collide import collision_kinds, footprint_collisions
from riskprep.raster.flow import transport_targets
from riskprep.raster.lines import accumulate_tubes, polyline_distance
from riskprep.raster.motion import accumulate_motion
from riskprep.raster.normalize import normalize_field, percentile
from riskprep.raster.pairs import closest_approach
from riskprep.raster.polygons import fill_polygons

FUZZ = settings(
    max_examples=50,
    deadline=None,
    derandomize=True,
    database=None,
    suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large],
)
ARGS = GRID.params[:3]  # (x_min, y_max, res) as the kernels take them
SHAPE = (GRID.height, GRID.width)
PAIRS = (3.0, 30.0, 4.0, 1.5, 1.5, 1.0)  # horizon, max distance, max clearance, the three scales
TUBE = (1.2, 3.0)  # sigma, truncation
MOTION = (3.0, 1e-3)  # truncation, eps
EGO = (4.0, 1.9, 1.2)  # length, width, offset

# ------------------------------------------------------------------------------------ strategies

NONFINITE = st.sampled_from([math.nan, math.inf, -math.inf])
# cell centres and edges: exact boundary cases
LATTICE = st.integers(-160, 200).map(lambda k: k * 0.25)


def coords(far: float) -> st.SearchStrategy[float]:
    """Metres on and around the grid, on the cell lattice, or up to ``far`` outside it."""
    return st.one_of(st.floats(-60, 60), LATTICE, st.floats(-far, far))


# tiny, usual, huge
SIZE = st.one_of(st.floats(1e-9, 1e-3), st.floats(0.1, 20), st.floats(1e3, 1e12))
BAD_SIZE = st.one_of(st.floats(-20, 0), NONFINITE)  # zero, negative, non-finite
YAW = st.one_of(st.floats(-10, 10), st.integers(-8, 8).map(lambda k: k * math.pi / 4))
UNIT = st.floats(0, 1)


@st.composite
def rows(draw, valid: list, spoiled: dict, max_rows: int = 10) -> np.ndarray:
    """(N, len(valid)) float64 rows drawn from ``valid``; about half with one column ``spoiled``."""
    out = []
    for _ in range(draw(st.integers(0, max_rows))):
        row = [draw(s) for s in valid]
        if draw(st.booleans()):
            k = draw(st.sampled_from(sorted(spoiled)))
            row[k] = draw(spoiled[k])
        out.append(row)
    return np.array(out, dtype=np.float64).reshape(-1, len(valid))


def spoilers(n: int, sizes: tuple[int, ...] = ()) -> dict:
    """`rows` spoilers of columns 0..n-1: a bad size in ``sizes``, a non-finite value elsewhere."""
    return {k: BAD_SIZE if k in sizes else NONFINITE for k in range(n)}


def columns(a: np.ndarray) -> list[np.ndarray]:
    """Contiguous columns of a 2-D array (the kernels' 1-D arguments)."""
    return [np.ascontiguousarray(c) for c in a.T]


def finite_rows(a: np.ndarray, *positive: int) -> np.ndarray:
    """Rows that are finite with columns ``positive`` > 0: the input the kernels must not skip."""
    return np.isfinite(a).all(axis=1) & np.all(a[:, list(positive)] > 0, axis=1)


# ----------------------------------------------------------------------------------------- boxes

BOXES = rows(
    [coords(1e12), coords(1e12), SIZE, SIZE, YAW, st.floats(-1, 1)],  # cx cy length width yaw value
    spoilers(6, sizes=(2, 3)),
)


@FUZZ
@given(boxes=BOXES)
# zero length on a cell centre painted a line
@example(boxes=np.array([[0.25, 0.25, 0.0, 2.0, 0.0, 1.0]]))
@example(boxes=np.array([[0.0, 0.0, 2.0, 2.0, 0.0, math.inf]]))  # an infinite value was painted
@example(boxes=np.array([[0.0, 0.0, 1e12, 1e12, 0.7, 1.0], [0.0, 0.0, 2.0, 2.0, math.nan, 1.0]]))
def test_fill_boxes_skips_invalid_and_matches_numpy(boxes):
    out = np.zeros(SHAPE)
    fill_boxes(out, *columns(boxes), *ARGS)
    np.testing.assert_array_equal(out, _boxes_reference(*columns(boxes[finite_rows(boxes, 2, 3)])))


# -------------------------------------------------------------------------------------- polygons

POLY_COORD = coords(1e6)


@st.composite
def star_ring(draw) -> np.ndarray:
    """A simple ring: 3-12 vertices at increasing angles around a centre (collinear ones
    allowed)."""
    k = draw(st.integers(3, 12))
    cx, cy, radius = draw(POLY_COORD), draw(POLY_COORD), draw(st.floats(0.3, 40))
    factor = np.array(draw(st.lists(st.floats(0.2, 1.0), min_size=k, max_size=k)))
    angle = draw(st.floats(0, 1)) + np.arange(k) * (2 * np.pi / k)
    return np.column_stack(
        [cx + radius * factor * np.cos(angle), cy + radius * factor * np.sin(angle)]
    )


@st.composite
def lattice_ring(draw) -> np.ndarray:
    """0-8 vertices on the cell lattice: empty, single-point, collinear, duplicated,
    self-intersecting."""
    pts = draw(st.lists(st.tuples(LATTICE, LATTICE), max_size=8))
    return np.array(pts, dtype=np.float64).reshape(-1, 2)


@st.composite
def spoiled_ring(draw) -> np.ndarray:
    """A ring with one non-finite coordinate."""
    ring = draw(st.one_of(star_ring(), lattice_ring().filter(len)))
    ring[draw(st.integers(0, len(ring) - 1)), draw(st.integers(0, 1))] = draw(NONFINITE)
    return ring


def subdivided(ring: np.ndarray, times: int) -> np.ndarray:
    """The same ring with ``times`` collinear points on each edge and its vertices doubled."""
    t = np.arange(times + 1)[:, None, None] / (times + 1)
    edges = ring + t * (np.roll(ring, -1, axis=0) - ring)  # (times + 1, V, 2)
    out = np.swapaxes(edges, 0, 1).reshape(-1, 2)
    return np.repeat(out, 2, axis=0)


RING = st.one_of(
    star_ring(),
    lattice_ring(),
    spoiled_ring(),
    st.builds(subdivided, star_ring(), st.integers(1, 3)),
)
POLYGON = st.lists(RING, min_size=1, max_size=3)  # exterior, then holes


def pack(polygons: list[list[np.ndarray]]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``(xy, ring_start, poly_start)`` of polygons given as lists of (V, 2) rings."""
    rings = [r for poly in polygons for r in poly]
    xy = np.concatenate(rings) if rings else np.zeros((0, 2))
    ring_start = np.cumsum([0] + [len(r) for r in rings], dtype=np.int64)
    poly_start = np.cumsum([0] + [len(p) for p in polygons], dtype=np.int64)
    return np.ascontiguousarray(xy, dtype=np.float64), ring_start, poly_start


def shapely_polygon(poly: list[np.ndarray]) -> shapely.Polygon | None:
    """The polygon as a valid shapely geometry, or None where shapely has no valid one."""
    try:
        geom = shapely.Polygon(poly[0], poly[1:])
    except (ValueError, shapely.errors.GEOSException):  # a ring of fewer than 3 points
        return None
    return geom if shapely.is_valid(geom) and not geom.is_empty else None


def even_odd(poly: list[np.ndarray], points: np.ndarray) -> np.ndarray:
    """Even-odd rule over all rings: XOR of matplotlib's per-ring crossing test."""
    inside = np.zeros(len(points), dtype=bool)
    for ring in poly:
        if len(ring) >= 3:
            inside ^= MplPath(np.vstack([ring, ring[:1]]), closed=True).contains_points(points)
    return inside


def near_edges(rings: list[np.ndarray], points: np.ndarray, tol: float) -> np.ndarray:
    """Whether each point lies within ``tol`` of an edge of the closed rings (an STRtree query)."""
    segs = [np.stack([r, np.roll(r, -1, axis=0)], axis=1) for r in rings if len(r) >= 2]
    near = np.zeros(len(points), dtype=bool)
    if segs:
        tree = shapely.STRtree(shapely.linestrings(np.concatenate(segs)))
        near[tree.query(shapely.points(points), predicate="dwithin", distance=tol)[0]] = True
    return near


def polygon_oracle(polygons: list[list[np.ndarray]]) -> tuple[np.ndarray, np.ndarray]:
    """(inside, on_boundary) per cell centre for the finite polygons: shapely where every polygon is
    valid, else the even-odd rule; ``on_boundary`` cells lie within 1e-6 m of an edge."""
    x, y = _centers()
    points = np.column_stack([x.ravel(), y.ravel()])
    finite = [p for p in polygons if all(np.isfinite(r).all() for r in p) and sum(map(len, p)) >= 3]
    geoms = [shapely_polygon(p) for p in finite]
    if all(g is not None for g in geoms):
        union = shapely.union_all(geoms)
        shapely.prepare(union)
        inside = shapely.contains_xy(union, points[:, 0], points[:, 1])
    else:
        inside = np.zeros(len(points), dtype=bool)
        for poly in finite:
            inside |= even_odd(poly, points)
    boundary = near_edges([r for p in finite for r in p], points, 1e-6)
    return inside.reshape(SHAPE), boundary.reshape(SHAPE)


def assert_fill_matches(polygons: list[list[np.ndarray]]) -> np.ndarray:
    """fill_polygons against `polygon_oracle` off the boundary; returns the oracle's inside mask."""
    out = np.zeros(SHAPE, np.uint8)
    fill_polygons(out, *pack(polygons), 1, *ARGS)
    inside, boundary = polygon_oracle(polygons)
    assert set(np.unique(out)) <= {0, 1}
    np.testing.assert_array_equal(out.astype(bool)[~boundary], inside[~boundary])
    return inside


BOWTIE = np.array([[-10.0, -10.0], [10.0, 10.0], [10.0, -10.0], [-10.0, 10.0]])
SQUARE = np.array([[-20.0, -15.0], [20.0, -15.0], [20.0, 25.0], [-20.0, 25.0]])


@FUZZ
@given(polygons=st.lists(POLYGON, max_size=4))
@example(polygons=[[BOWTIE]])
# empty, 1-point ring
@example(polygons=[[SQUARE, np.zeros((0, 2)), np.array([[0.25, 0.25]]), SQUARE * 0.5]])
# wrote out of bounds
@example(polygons=[[SQUARE + [[0.0, 0.0], [math.nan, 0.0], [0.0, 0.0], [0.0, 0.0]]], [BOWTIE]])
@example(polygons=[[SQUARE * 1e6, SQUARE * 0.25]])  # far outside the grid, covering it
def test_fill_polygons_even_odd_matches_oracles(polygons):
    assert_fill_matches(polygons)


def test_fill_polygons_ring_of_200k_vertices():
    """One 200k-vertex exterior with a hole, next to a polygon with a NaN vertex (skipped)."""
    a = np.linspace(0, 2 * np.pi, 200_000, endpoint=False)
    outer = np.column_stack([30 * np.cos(a), 8 + 30 * np.sin(a)])
    hole = np.column_stack([5 + 8 * np.cos(a[::200]), 8 + 8 * np.sin(a[::200])])
    broken = SQUARE.copy()
    broken[2, 1] = math.nan
    inside = assert_fill_matches([[outer, hole[::-1]], [broken]])
    assert 8000 < inside.sum() < 16384 and not inside[GRID.cell_of(5.0, 8.0)]


# ----------------------------------------------------------------------------------------- lines

LINE_COORD = st.one_of(coords(1e6), NONFINITE)
POLYLINES = st.lists(st.lists(st.tuples(LINE_COORD, LINE_COORD), max_size=8), max_size=5)


def pack_lines(polylines: list[list[tuple[float, float]]]) -> tuple[np.ndarray, np.ndarray]:
    """``(xy, ring_start)`` of polylines given as vertex lists."""
    xy = np.array([p for line in polylines for p in line], dtype=np.float64).reshape(-1, 2)
    return xy, np.cumsum([0] + [len(line) for line in polylines], dtype=np.int64)


def finite_segments(segs: list) -> list:
    """The segments whose endpoints are both finite."""
    return [(a, b) for a, b in segs if np.isfinite(a).all() and np.isfinite(b).all()]


@FUZZ
@given(polylines=POLYLINES, closed=st.booleans(), radius=st.floats(0.1, 6.0))
@example(
    polylines=[[(0.0, 0.0), (math.nan, 1.0), (5.0, 5.0), (-3.0, 8.0)]], closed=True, radius=3.0
)
@example(polylines=[[(-1e6, 0.25), (1e6, 0.25)], [(2.25, 3.75)], []], closed=False, radius=3.0)
def test_polyline_distance_skips_non_finite_segments(polylines, closed, radius):
    xy, start = pack_lines(polylines)
    dist = np.full(SHAPE, np.inf)
    polyline_distance(dist, xy, start, closed, radius, *ARGS)
    ref = _distance_reference(finite_segments(_segments(xy, start, closed)), radius)
    np.testing.assert_allclose(dist, ref, rtol=0, atol=1e-8)


TUBES = rows(
    [coords(1e6), coords(1e6), coords(1e6), coords(1e6), st.floats(-1, 2)],  # ax ay bx by peak
    spoilers(5),
)


@FUZZ
@given(tubes=TUBES)
# NaN peak painted NaN
@example(tubes=np.array([[0.0, 0.0, 1.0, 1.0, math.nan], [2.0, 2.0, 2.0, 2.0, 0.5]]))
def test_accumulate_tubes_skips_invalid_and_matches_numpy(tubes):
    sigma, truncation = TUBE
    out = np.zeros(SHAPE)
    accumulate_tubes(
        out, np.ascontiguousarray(tubes[:, :4]), np.ascontiguousarray(tubes[:, 4]), *TUBE, *ARGS
    )
    ref = np.zeros(SHAPE)
    for ax, ay, bx, by, peak in tubes[np.isfinite(tubes).all(axis=1)]:
        d = _distance_reference([(np.array([ax, ay]), np.array([bx, by]))], truncation * sigma)
        ref += np.where(np.isfinite(d), peak * np.exp(-(d**2) / (2 * sigma**2)), 0.0)
    np.testing.assert_allclose(out, ref, rtol=1e-12, atol=1e-12)


# ---------------------------------------------------------------- motion, flow, collisions, pairs

# the last two: squares under/overflow
EXTENT = st.one_of(st.floats(1e-3, 50), st.sampled_from([1e-200, 1e200]))
MOTION_ROWS = rows(
    [coords(1e6), coords(1e6), YAW, EXTENT, EXTENT, UNIT, st.floats(-0.9, 0.9), UNIT],
    spoilers(8, sizes=(3, 4)),
)
DRIVABLE = (np.abs(_centers()[0]) < 12).astype(np.uint8)


def motion_field(actors: np.ndarray) -> np.ndarray:
    out = np.zeros(SHAPE)
    accumulate_motion(out, *columns(actors), DRIVABLE, *MOTION, *ARGS)
    return out


@FUZZ
@given(actors=MOTION_ROWS)
@example(actors=np.array([[0.0, 0.0, 0.0, 0.0, 1.0, 1.0, 0.0, 1.0]]))  # sx = 0: ZeroDivisionError
# sx^2 overflows: ZeroDivisionError
@example(actors=np.array([[0.0, 0.0, 0.0, 1e200, 1.0, 1.0, 0.0, 1.0]]))
def test_accumulate_motion_skips_invalid_actors(actors):
    """Hostile actors add nothing: the field equals the one of the usable actors alone (the values
    of usable actors are checked against numpy in test_raster_kernels)."""
    with np.errstate(over="ignore"):
        usable = finite_rows(actors, 3, 4) & np.all(
            (actors[:, 3:5] ** 2 > 0) & (actors[:, 3:5] ** 2 < np.inf), axis=1
        )
    out = motion_field(actors)
    assert np.isfinite(out).all()
    np.testing.assert_array_equal(out, motion_field(actors[usable]))


FLOW_BOXES = rows(
    # box, other x y yaw
    [coords(1e3), coords(1e3), YAW, SIZE, SIZE, coords(1e3), coords(1e3), YAW],
    spoilers(8, sizes=(3, 4)),
)


def flow_targets(b: np.ndarray, backward: bool) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(flow, flow_mask, events) of boxes ``b[:, :5]`` matched to ``b[:, 5:8]`` (x, y, yaw)."""
    flow, mask, events = (
        np.zeros((2, *SHAPE), np.float32),
        np.zeros(SHAPE, np.uint8),
        np.zeros(SHAPE, np.uint8),
    )
    other = np.column_stack([b[:, 5:8], b[:, 3:5]])
    transport_targets(flow, mask, events, np.ascontiguousarray(b[:, :5]), other, backward, *ARGS)
    return flow, mask, events


def box_union(b: np.ndarray) -> np.ndarray:
    """Cells inside any of the boxes ``(x, y, yaw, length, width)`` (`_boxes_reference`)."""
    return _boxes_reference(b[:, 0], b[:, 1], b[:, 3], b[:, 4], b[:, 2], np.ones(len(b))) > 0


@FUZZ
@given(boxes=FLOW_BOXES, backward=st.booleans())
# NaN flow written
@example(boxes=np.array([[0.0, 0.0, 0.0, 4.0, 2.0, 1.0, math.nan, 0.0]]), backward=True)
def test_transport_targets_skip_invalid_boxes(boxes, backward):
    """Invalid boxes are skipped and a partly non-finite match is an absent instance; every cell
    of a valid box gets flow (matched, backward) or an event (absent)."""
    valid = finite_rows(boxes[:, :5], 3, 4)
    matched = valid & np.isfinite(boxes[:, 5:8]).all(axis=1)
    flow, mask, events = flow_targets(boxes, backward)
    clean = boxes[valid].copy()
    clean[~matched[valid], 5:] = math.nan  # the documented "absent" row
    for got, want in zip((flow, mask, events), flow_targets(clean, backward), strict=True):
        np.testing.assert_array_equal(got, want)
    assert np.isfinite(flow).all() and not flow[:, mask == 0].any()
    assert not (events & ~box_union(boxes[valid])).any()
    if backward:
        np.testing.assert_array_equal(mask > 0, box_union(boxes[matched]))
        np.testing.assert_array_equal((mask | events) > 0, box_union(boxes[valid]))
    else:
        assert not mask.any() and not flow.any()
        assert events[box_union(boxes[valid & ~matched])].all()


def rectangles(x, y, yaw, length, width) -> np.ndarray:
    """shapely polygons of oriented rectangles (any broadcastable shapes -> flat array)."""
    x, y, yaw, length, width = np.broadcast_arrays(x, y, yaw, length, width)
    corners = box_corners_xy(
        np.column_stack([x.ravel(), y.ravel()]), length.ravel(), width.ravel(), yaw.ravel()
    )
    return shapely.polygons(corners)


@FUZZ
@given(
    waypoints=rows([coords(40), coords(40), YAW], spoilers(3), 12),
    boxes=rows(
        [coords(40), coords(40), YAW, SIZE, SIZE, st.sampled_from([0.0, 1.0])],
        spoilers(5, sizes=(3, 4)),
        12,
    ),
)
@example(
    waypoints=np.array([[0.0, 0.0, 0.0], [math.nan, 0.0, 0.0]]),  # NaN boxes and poses collided
    boxes=np.array([[math.nan, 0.0, 0.0, 4.0, 2.0, 1.0], [50.0, 0.0, 0.0, 4.0, 2.0, 1.0]]),
)
def test_footprint_collisions_match_shapely(waypoints, boxes):
    """Waypoints form one (K=1, T) trajectory and every box exists at every step (mask column 5)."""
    length, width, offset = EGO
    t_n = len(waypoints)
    xy, yaw = waypoints[None, :, :2].copy(), waypoints[None, :, 2].copy()
    box_steps = np.repeat(boxes[:, None, :5], t_n, axis=1).copy()
    mask = np.repeat(boxes[:, None, 5], t_n, axis=1).astype(np.uint8)
    got = footprint_collisions(xy, yaw, length, width, offset, box_steps, mask)
    assert got.dtype == np.uint8 and got.shape == (1, t_n)
    pose_ok = np.isfinite(waypoints).all(axis=1)
    b = boxes[finite_rows(boxes[:, :5], 3, 4) & (boxes[:, 5] > 0)]
    for t in np.flatnonzero(~pose_ok):
        assert got[0, t] == 0
    for t in np.flatnonzero(pose_ok):
        x, y, h = waypoints[t]
        cx, cy = x + offset * math.cos(h), y + offset * math.sin(h)
        shapes = rectangles(b[:, 0], b[:, 1], b[:, 2], b[:, 3], b[:, 4])
        inner, outer = rectangles(
            cx, cy, h, [length - 2e-6, length + 2e-6], [width - 2e-6, width + 2e-6]
        )
        if shapely.intersects(inner, shapes).any():
            assert got[0, t] == 1
        elif not shapely.intersects(outer, shapes).any():
            assert got[0, t] == 0  # within 1e-6 m of touching either answer is right


@FUZZ
@given(
    waypoints=rows([coords(20), coords(20), YAW], spoilers(3), 8),
    boxes=rows(
        [coords(20), coords(20), YAW, SIZE, SIZE, coords(3), coords(3), st.sampled_from([0, 1])],
        spoilers(8, sizes=(3, 4)),
        10,
    ),
)
def test_collision_kinds_match_shapely(waypoints, boxes):
    """Each box stands at (x, y) at t = 0 and moves by (dx, dy) per step (columns 5, 6); column 7
    says whether it exists at t = 0 (it always does later). A footprint step meets the boxes of
    that step; a met object is persistent where its t = 0 box meets the same footprint."""
    length, width, offset = EGO
    t_n = len(waypoints)
    xy, yaw = waypoints[None, :, :2].copy(), waypoints[None, :, 2].copy()
    steps = np.arange(t_n + 1)
    box_steps = np.repeat(boxes[:, None, :5], t_n + 1, axis=1).copy()
    with np.errstate(invalid="ignore"):  # an infinite step times t = 0: NaN, an invalid box
        box_steps[..., 0] += boxes[:, None, 5] * steps
        box_steps[..., 1] += boxes[:, None, 6] * steps
    mask = np.ones((len(boxes), t_n + 1), np.uint8)
    mask[:, 0] = np.nan_to_num(boxes[:, 7]) > 0
    got = collision_kinds(xy, yaw, length, width, offset, box_steps, mask)
    assert got.dtype == np.uint8 and got.shape == (1, t_n)
    # the kind agrees with footprint_collisions on whether anything is met
    met = footprint_collisions(xy, yaw, length, width, offset, box_steps[:, 1:], mask[:, 1:])
    np.testing.assert_array_equal(got > 0, met > 0)
    ok = finite_rows(box_steps[:, 0, :5], 3, 4)
    for t in np.flatnonzero(np.isfinite(waypoints).all(axis=1)):
        x, y, h = waypoints[t]
        cx, cy = x + offset * math.cos(h), y + offset * math.sin(h)
        inner, outer = rectangles(
            cx, cy, h, [length - 2e-6, length + 2e-6], [width - 2e-6, width + 2e-6]
        )
        # the valid boxes present at t = 0, at step t and at t = 0
        now, then = box_steps[ok & (mask[:, 0] > 0), t + 1], box_steps[ok & (mask[:, 0] > 0), 0]

        def meets(shape, b):
            return shapely.intersects(shape, rectangles(*b.T))

        surely = meets(inner, now) & meets(inner, then)
        maybe = meets(outer, now) & meets(outer, then)
        if surely.any():
            assert got[0, t] == 2
        elif not maybe.any() and got[0, t] > 0:
            assert got[0, t] == 1  # within 1e-6 m of touching either answer is right


def test_collision_kinds_of_a_parked_and_an_arriving_car():
    """The ego drives up +y at 5 m/s; a car parked at y = 10 is met from step 2 on (persistent);
    a car arriving from the left at 5 m/s reaches x = 0, y = 5 at step 1 (incoming) and is past
    by step 2; nothing is met at step 3 of a trajectory that stops short."""
    length, width, offset = EGO
    xy = np.array([[[0.0, 2.5], [0.0, 7.5], [0.0, 30.0]]])
    yaw = np.full((1, 3), math.pi / 2)
    car = (4.5, 1.9)
    boxes = np.zeros((2, 4, 5))
    boxes[0, :] = (0.0, 10.5, math.pi / 2, *car)  # parked
    boxes[1, :, 0] = -5.0 + 5.0 * np.arange(4)  # arriving: x = -5, 0, 5, 10 at t = 0..3
    boxes[1, :, 1:] = (3.0, 0.0, *car)
    mask = np.ones((2, 4), np.uint8)
    got = collision_kinds(xy, yaw, length, width, offset, boxes, mask)
    np.testing.assert_array_equal(got, [[1, 2, 0]])
    mask[0, 0] = 0  # the parked car not annotated at t = 0: it counts as arriving
    np.testing.assert_array_equal(
        collision_kinds(xy, yaw, length, width, offset, boxes, mask), [[1, 1, 0]]
    )


# the reference's math.sqrt refuses w < 0
PAIR_ROWS = rows(
    [coords(40), coords(40), st.floats(-8, 8), st.floats(-8, 8), st.floats(0, 2), st.floats(0, 1)],
    spoilers(5) | {5: st.sampled_from([math.nan, math.inf])},
    12,
)


@FUZZ
@given(actors=PAIR_ROWS, upper=st.booleans())
# a NaN radius kept the pair with a NaN peak
@example(
    actors=np.array([[0.0, 0.0, 1.0, 0.0, math.nan, 1.0], [0.0, 5.0, 0.0, 0.0, 1.0, 1.0]]),
    upper=True,
)
def test_closest_approach_drops_non_finite_pairs(actors, upper):
    """Rows are (x, y, vx, vy, half width, class weight); the reference keeps the pairs whose
    peak is finite and > 0."""
    p, v = actors[:, :2].copy(), actors[:, 2:4].copy()
    r, w = actors[:, 4].copy(), actors[:, 5].copy()
    seg, peak = closest_approach(p, v, r, w, p, v, r, w, upper, *PAIRS)
    with np.errstate(invalid="ignore"):  # NaN and inf rows
        ref_seg, ref_peak = _pairs_reference(p, v, r, w, p, v, r, w, upper, PAIRS)
    keep = np.isfinite(ref_peak)
    assert seg.dtype == peak.dtype == np.float64 and seg.shape == (len(peak), 4)
    assert np.isfinite(peak).all() and (peak > 0).all()
    np.testing.assert_allclose(peak, ref_peak[keep], rtol=1e-12)
    np.testing.assert_allclose(seg, ref_seg[keep], rtol=1e-12, atol=1e-12)


# ------------------------------------------------------------------------------------- normalize

CELL_VALUE = st.one_of(
    st.just(0.0), st.floats(1e-3, 1e6), st.floats(-5, 0), st.floats(1e-300, 1e-3), NONFINITE
)


@FUZZ
@given(
    cells=st.lists(CELL_VALUE, min_size=48, max_size=48),
    q=st.tuples(st.floats(0, 100), st.floats(0, 100)),
    support_only=st.booleans(),
)
# subnormal range: out of bounds
@example(cells=[1e-308, 2.3e-308] + [0.0] * 46, q=(5.0, 95.0), support_only=True)
# +inf: out of bounds
@example(cells=[math.inf, 1.0, 2.0] + [0.0] * 45, q=(5.0, 95.0), support_only=False)
def test_normalize_field_counts_non_finite_as_zero(cells, q, support_only):
    field = np.array(cells).reshape(6, 8)
    lo, hi = sorted(q)
    out = normalize_field(field, lo, hi, 1.0, 1e-6, support_only)
    assert out.dtype == np.float32 and out.shape == field.shape
    assert out.min() >= 0 and out.max() <= 1
    ref = _normalize_reference(np.where(np.isfinite(field), field, 0.0), support_only, lo, hi)
    np.testing.assert_allclose(out, ref, atol=1e-6)


@FUZZ
@given(
    values=st.lists(
        st.one_of(st.floats(-1e300, 1e300), st.floats(-1e-300, 1e-300), st.just(0.0)),
        min_size=1,
        max_size=40,
    ),
    q=st.floats(0, 100),
)
@example(values=[1e-310, 2e-310, 3e-310], q=50.0)  # subnormal range: out of bounds
def test_percentile_matches_numpy_on_any_finite_values(values, q):
    a = np.array(values)
    want = np.percentile(a, q)
    assert percentile(a, q) == pytest.approx(want, rel=1e-12, abs=1e-12 * np.abs(a).max())


@pytest.mark.parametrize(
    "call",
    [
        # wrote out of bounds
        lambda: normalize_field(np.ones((2, 2)), 5.0, 150.0, 1.0, 1e-6, True),
        lambda: normalize_field(np.ones((2, 2)), 95.0, 5.0, 1.0, 1e-6, True),
        lambda: normalize_field(np.ones((2, 2)), 5.0, 95.0, 0.0, 1e-6, True),  # ZeroDivisionError
    ],
)
def test_normalize_field_rejects_invalid_options(call):
    with pytest.raises(InputError):
        call()


@pytest.mark.parametrize(
    "values, q",
    [
        ([math.nan, 1.0, 2.0], 50.0),
        ([1.0, math.inf], 50.0),
        ([], 50.0),
        ([1.0, 2.0], 101.0),
        ([1.0, 2.0], math.nan),
    ],
)
def test_percentile_rejects_invalid_input(values, q):
    with pytest.raises(ValueError):
        percentile(np.array(values, dtype=np.float64), q)


# ---------------------------------------------------------------------------- out-of-bounds writes

HUGE = [1e300, -1e300, 1.7e308, -1.7e308, 1e19, -1e19]
BAD = [math.nan, math.inf, -math.inf, 0.0, -1.0, 5e-324, *HUGE]  # coordinates and sizes
# amplitudes, peaks (huge ones overflow, as they may)
BAD_VALUE = [math.nan, math.inf, -math.inf, 0.0, -1.0]


def hostile_batch() -> dict[str, np.ndarray]:
    """Every kernel once on a fixed batch of hostile input (each bad value in each position, next
    to valid rows); returns the outputs."""
    good = np.array([1.0, 2.0, 0.3, 4.0, 2.0, 0.5, 0.2, 0.7])

    def spoil(n_cols: int, n_values: int = 0) -> np.ndarray:
        """One row per (column, bad value), then a valid row; the last ``n_values`` columns are
        values."""
        bad = [(c, v) for c in range(n_cols) for v in (BAD if c < n_cols - n_values else BAD_VALUE)]
        out = np.tile(good[:n_cols], (len(bad) + 1, 1))
        for k, (c, v) in enumerate(bad):
            out[k, c] = v
        return out

    res = {}
    boxes = spoil(6, 1)
    res["boxes"] = np.zeros(SHAPE)
    fill_boxes(res["boxes"], *columns(boxes), *ARGS)
    res["motion"] = motion_field(spoil(8, 3))
    ring = np.array([[-10.0, -10.0], [10.0, -10.0], [10.0, 10.0], [-10.0, 10.0]])
    polygons = [[np.where(np.arange(8).reshape(4, 2) == k, v, ring)] for k in range(8) for v in BAD]
    polygons += [[BOWTIE], [np.array(HUGE).reshape(3, 2)]]
    for name, polys in (("polygons", polygons), ("polygon 1e19", [[ring * 1e19, ring]])):
        res[name] = np.zeros(SHAPE, np.uint8)
        fill_polygons(res[name], *pack(polys), 1, *ARGS)
    xy, start = pack_lines([r for p in polygons for r in p])  # every ring as a polyline
    for closed in (False, True):
        res[f"distance {closed}"] = np.full(SHAPE, np.inf)
        polyline_distance(res[f"distance {closed}"], xy, start, closed, 3.0, *ARGS)
    tubes = spoil(5, 1)
    res["tubes"] = np.zeros(SHAPE)
    accumulate_tubes(
        res["tubes"],
        np.ascontiguousarray(tubes[:, :4]),
        np.ascontiguousarray(tubes[:, 4]),
        *TUBE,
        *ARGS,
    )
    actors = spoil(6)
    res["pair peaks"] = closest_approach(
        actors[:, :2].copy(),
        actors[:, 2:4].copy(),
        actors[:, 4].copy(),
        actors[:, 5].copy(),
        actors[:, :2].copy(),
        actors[:, 2:4].copy(),
        actors[:, 4].copy(),
        actors[:, 5].copy(),
        True,
        *PAIRS,
    )[1]
    for backward in (True, False):
        for name, a in zip(
            ("flow", "flow mask", "events"), flow_targets(spoil(8), backward), strict=True
        ):
            res[f"{name} {backward}"] = a
    way, b = spoil(3), spoil(5)
    res["collisions"] = footprint_collisions(
        way[None, :, :2].copy(),
        way[None, :, 2].copy(),
        *EGO,
        np.repeat(b[:, None, :], len(way), axis=1),
        np.ones((len(b), len(way)), np.uint8),
    )
    for k, v in enumerate(BAD):
        field = np.zeros((4, 4))
        field.flat[[0, 5, 9]] = [v, 1.0, 2.0]
        res[f"normalized {k}"] = normalize_field(field, 5.0, 95.0, 1.0, 1e-6, k % 2 == 0)
    res["normalized subnormal"] = normalize_field(
        np.array([[1e-308, 2.3e-308]]), 5.0, 95.0, 1.0, 1e-6, True
    )
    res["percentiles"] = np.array(
        [
            percentile(np.array(a), q)
            for a in ([-1.7e308, 0.0, 1.7e308], [1e-310, 3e-310])
            for q in (0.0, 50.0, 100.0)
        ]
    )
    return res


def test_hostile_batch_outputs_are_sane():
    """What the batch leaves: painted values only, no NaN, finite fields, masks of 0/1."""
    res = hostile_batch()
    # the one valid value: nothing else was painted
    assert set(np.unique(res["boxes"])) <= {0.0, 0.5}
    x, y = _centers()
    # was left empty
    np.testing.assert_array_equal(res["polygon 1e19"], ~((np.abs(x) < 10) & (np.abs(y) < 10)))
    for closed in (False, True):
        d = res[f"distance {closed}"]
        assert np.all(np.isinf(d) | ((d >= 0) & (d < 3.0))) and np.isfinite(d).any()
    for name in ("motion", "tubes", "pair peaks"):
        assert np.isfinite(res[name]).all(), name
    # a match at 1e300 m is an infinite float32 flow, not NaN
    assert not np.isnan(res["flow True"]).any()
    for name in ("flow mask True", "events True", "events False", "collisions"):
        assert set(np.unique(res[name])) <= {0, 1}, name
    assert res["motion"].any() and res["tubes"].any() and res["events True"].any()
    for k in range(len(BAD)):
        out = res[f"normalized {k}"]
        assert out.dtype == np.float32 and 0 <= out.min() and out.max() == 1.0
    np.testing.assert_allclose(res["normalized subnormal"], [[1e-308 / 2.3e-308, 1.0]], rtol=1e-6)
    assert res["percentiles"][1] == 0.0 and res["percentiles"][4] == pytest.approx(
        2e-310, rel=1e-6, abs=0
    )


BOUNDSCHECK = """
import numba
import numpy as np
from numba import njit

assert numba.config.BOUNDSCHECK, "bounds checking is off"

@njit
def canary(a):
    return a[a.shape[0]]

try:
    canary(np.zeros(3))
    raise SystemExit("the canary read past the end unchecked")
except IndexError:
    pass

import test_fuzz_raster
test_fuzz_raster.hostile_batch()
"""


@pytest.mark.slow
def test_no_kernel_writes_out_of_bounds(tmp_path):
    """The hostile batch under numba bounds checking in a subprocess: an out-of-bounds index raises
    IndexError and fails it. Its JIT cache is a folder of its own that only ever holds
    bounds-checked code (the usual one holds unchecked code), keyed by the sources like the usual
    one."""
    folder = (
        Path(os.environ["NUMBA_CACHE_DIR"]) / "boundscheck"
        if "NUMBA_CACHE_DIR" in os.environ
        else tmp_path
    )
    env = {
        **os.environ,
        "NUMBA_BOUNDSCHECK": "1",
        "NUMBA_CACHE_DIR": str(folder),
        "PYTHONPATH": os.pathsep.join(
            [str(Path(__file__).parent), os.environ.get("PYTHONPATH", "")]
        ),
    }
    run = subprocess.run(
        [sys.executable, "-c", BOUNDSCHECK],
        check=False,
        env=env,
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert run.returncode == 0, run.stderr[-4000:]
