"""Each numba kernel against a plain numpy (or shapely) reference."""

from __future__ import annotations

import math

import numpy as np
import pytest
import shapely

from riskprep.raster.boxes import fill_boxes
from riskprep.raster.compose import weighted_sum
from riskprep.raster.grid import RasterGrid
from riskprep.raster.lines import accumulate_tubes, polyline_distance
from riskprep.raster.motion import accumulate_motion
from riskprep.raster.normalize import Scratch, normalize_field, normalize_into, percentile
from riskprep.raster.pairs import closest_approach
from riskprep.raster.polygons import fill_polygons

GRID = RasterGrid(x_min=-32.0, y_max=40.0, res=0.5, height=128, width=128)


def _centers(grid=GRID):
    return grid.centers()


# ------------------------------------------------------------------------------------------ grid


def test_grid_convention_and_frame_offsets():
    x, y = _centers()
    assert x[0, 0] == -31.75 and y[0, 0] == 39.75  # row 0 is the far-forward edge
    assert x[0, 1] - x[0, 0] == 0.5 and y[1, 0] - y[0, 0] == -0.5
    ego = GRID.cell_of(0.0, 0.0)
    ahead = GRID.cell_of(0.0, 10.0)
    right = GRID.cell_of(4.0, 0.0)
    assert ahead == (ego[0] - 20, ego[1])  # 10 m ahead: 20 rows up at 0.5 m
    assert right == (ego[0], ego[1] + 8)  # 4 m right: 8 columns right


# ----------------------------------------------------------------------------------------- boxes


def _boxes_reference(cx, cy, length, width, yaw, value, grid=GRID):
    x, y = _centers(grid)
    out = np.zeros((grid.height, grid.width))
    for n in range(len(cx)):
        dx, dy = x - cx[n], y - cy[n]
        u = dx * np.cos(yaw[n]) + dy * np.sin(yaw[n])
        v = -dx * np.sin(yaw[n]) + dy * np.cos(yaw[n])
        inside = (np.abs(u) <= length[n] / 2) & (np.abs(v) <= width[n] / 2)
        out = np.where(inside, np.maximum(out, value[n]), out)
    return out


def test_fill_boxes_matches_numpy_and_shapely():
    rng = np.random.default_rng(0)
    n = 60
    cx, cy = rng.uniform(-40, 40, n), rng.uniform(-30, 48, n)  # some boxes leave the grid
    length, width = rng.uniform(0.3, 12, n), rng.uniform(0.3, 3, n)
    yaw, value = rng.uniform(-np.pi, np.pi, n), rng.uniform(0.1, 1.0, n)
    out = np.zeros((GRID.height, GRID.width))
    fill_boxes(out, cx, cy, length, width, yaw, value, *GRID.params[:3])
    np.testing.assert_array_equal(out, _boxes_reference(cx, cy, length, width, yaw, value))
    # shapely oracle for the union mask
    from riskprep.geometry import box_corners_xy

    polys = [shapely.Polygon(c) for c in box_corners_xy(np.stack([cx, cy], 1), length, width, yaw)]
    x, y = _centers()
    oracle = shapely.intersects_xy(shapely.unary_union(polys), x, y)
    np.testing.assert_array_equal(out > 0, oracle)


# -------------------------------------------------------------------------------------- polygons


def _pack(polygons):
    xy, rings, polys = [], [0], [0]
    for poly in polygons:
        for ring in [poly.exterior, *poly.interiors]:
            coords = np.asarray(ring.coords)[:-1]
            xy.append(coords)
            rings.append(rings[-1] + len(coords))
        polys.append(len(rings) - 1)
    return np.concatenate(xy), np.array(rings, np.int64), np.array(polys, np.int64)


def _random_polygon(rng, cx, cy, radius, holes):
    k = rng.integers(5, 14)
    ang = np.sort(rng.uniform(0, 2 * np.pi, k))
    rad = rng.uniform(0.5, 1.0, k) * radius
    shell = np.stack([cx + rad * np.cos(ang), cy + rad * np.sin(ang)], 1)
    interiors = []
    for _ in range(holes):
        hx, hy = cx + rng.uniform(-0.2, 0.2) * radius, cy + rng.uniform(-0.2, 0.2) * radius
        a = np.linspace(0, 2 * np.pi, 7)[:-1]
        interiors.append(
            np.stack([hx + 0.15 * radius * np.cos(a), hy + 0.15 * radius * np.sin(a)], 1)
        )
    return shapely.Polygon(shell, interiors[:1])


def test_fill_polygons_matches_shapely_cell_centres():
    rng = np.random.default_rng(1)
    polys = [
        _random_polygon(rng, *rng.uniform(-30, 40, 2), rng.uniform(3, 25), holes=i % 2)
        for i in range(25)
    ]
    xy, rings, starts = _pack(polys)
    out = np.zeros((GRID.height, GRID.width), np.uint8)
    fill_polygons(out, xy, rings, starts, 1, *GRID.params[:3])
    x, y = _centers()
    oracle = shapely.contains_xy(shapely.unary_union(polys), x, y)
    boundary = shapely.distance(shapely.unary_union(polys).boundary, shapely.points(x, y)) < 1e-9
    assert np.array_equal((out > 0)[~boundary], oracle[~boundary])
    assert oracle.sum() > 2000  # a real test: many cells filled, holes present
    assert any(len(p.interiors) for p in polys)


def test_overlapping_polygons_are_a_union_not_xor():
    a = shapely.box(-10, -10, 10, 10)
    b = shapely.box(0, 0, 20, 20)
    xy, rings, starts = _pack([a, b])
    out = np.zeros((GRID.height, GRID.width), np.uint8)
    fill_polygons(out, xy, rings, starts, 1, *GRID.params[:3])
    r, c = GRID.cell_of(5.1, 5.1)
    assert out[r, c] == 1
    assert out.sum() == (40 * 40) * 2 - 20 * 20


# ----------------------------------------------------------------------------------------- lines


def _segments(xy, rings, closed):
    segs = []
    for r in range(len(rings) - 1):
        pts = xy[rings[r] : rings[r + 1]]
        if closed:
            pts = np.vstack([pts, pts[:1]])
        segs += [(pts[k], pts[k + 1]) for k in range(len(pts) - 1)]
    return segs


def _distance_reference(segs, radius):
    x, y = _centers()
    best = np.full(x.shape, np.inf)
    for a, b in segs:
        d = b - a
        t = np.clip(((x - a[0]) * d[0] + (y - a[1]) * d[1]) / max(d @ d, 1e-300), 0, 1)
        dist = np.hypot(a[0] + t * d[0] - x, a[1] + t * d[1] - y)
        best = np.where(dist < radius, np.minimum(best, dist), best)
    return best


@pytest.mark.parametrize("closed", [False, True])
def test_polyline_distance_matches_numpy(closed):
    rng = np.random.default_rng(2)
    xy = np.cumsum(rng.normal(0, 6, (40, 2)), axis=0) + [0, 8]
    rings = np.array([0, 7, 8, 20, 40], np.int64)  # includes a single-vertex polyline
    dist = np.full((GRID.height, GRID.width), np.inf)
    polyline_distance(dist, xy, rings, closed, 3.0, *GRID.params[:3])
    ref = _distance_reference(_segments(xy, rings, closed), 3.0)
    np.testing.assert_allclose(dist, ref, atol=1e-9)
    assert np.isfinite(dist).sum() > 500
    # and against shapely for one polyline
    line = shapely.LineString(xy[8:20])
    x, y = _centers()
    d = shapely.distance(line, shapely.points(x, y))
    one = np.full(dist.shape, np.inf)
    polyline_distance(
        one, xy[8:20].copy(), np.array([0, 12], np.int64), False, 3.0, *GRID.params[:3]
    )
    np.testing.assert_allclose(np.where(d < 3.0, d, np.inf), one, atol=1e-9)


def test_accumulate_tubes_matches_numpy():
    rng = np.random.default_rng(3)
    seg = np.column_stack([rng.uniform(-30, 30, (30, 2)), rng.uniform(-30, 30, (30, 2))])
    seg[:, 1::2] += 8
    seg[0, 2:] = seg[0, :2]  # a degenerate (point) segment
    peak = rng.uniform(0.1, 1.0, 30)
    out = np.zeros((GRID.height, GRID.width))
    accumulate_tubes(out, seg, peak, 1.2, 3.0, *GRID.params[:3])
    x, y = _centers()
    ref = np.zeros_like(out)
    for n in range(len(seg)):
        d = _distance_reference([(seg[n, :2], seg[n, 2:])], 3.6)
        ref += np.where(np.isfinite(d), peak[n] * np.exp(-(d**2) / (2 * 1.2**2)), 0.0)
    np.testing.assert_allclose(out, ref, rtol=1e-12, atol=1e-12)


# ---------------------------------------------------------------------------------------- motion


def test_accumulate_motion_matches_numpy():
    rng = np.random.default_rng(4)
    n = 40
    cx, cy, yaw = rng.uniform(-35, 35, n), rng.uniform(-28, 44, n), rng.uniform(-np.pi, np.pi, n)
    sx, sy = rng.uniform(0.5, 8, n), rng.uniform(0.3, 2.5, n)
    amp, direction, offroad = (
        rng.uniform(0.5, 1, n),
        rng.uniform(-0.6, 0.6, n),
        rng.uniform(0, 1, n),
    )
    x, y = _centers()
    drivable = (np.abs(x) < 12).astype(np.uint8)
    out = np.zeros((GRID.height, GRID.width))
    accumulate_motion(
        out, cx, cy, yaw, sx, sy, amp, direction, offroad, drivable, 3.0, 1e-3, *GRID.params[:3]
    )
    ref = np.zeros_like(out)
    for k in range(n):
        dx, dy = x - cx[k], y - cy[k]
        u = dx * np.cos(yaw[k]) + dy * np.sin(yaw[k])
        v = -dx * np.sin(yaw[k]) + dy * np.cos(yaw[k])
        omega = 1 + direction[k] * u / np.sqrt(u**2 + sx[k] ** 2)
        phi = amp[k] * omega * np.exp(-(u**2) / (sx[k] ** 2 + 1e-3) - v**2 / (sy[k] ** 2 + 1e-3))
        phi = np.where(u**2 / sx[k] ** 2 + v**2 / sy[k] ** 2 > 9.0, 0.0, phi)
        ref += np.where(drivable > 0, phi, phi * offroad[k])
    np.testing.assert_allclose(out, ref, rtol=1e-10, atol=1e-12)
    assert out.max() > 0.5


def test_motion_kernel_weights_ahead_of_a_moving_actor():
    out = np.zeros((GRID.height, GRID.width))
    one = np.ones(1)
    accumulate_motion(
        out,
        np.zeros(1),
        np.full(1, 10.0),
        np.full(1, np.pi / 2),
        np.full(1, 4.0),
        one,
        one,
        np.full(1, 0.5),
        one,
        np.ones((128, 128), np.uint8),
        3.0,
        1e-3,
        *GRID.params[:3],
    )
    r, c = GRID.cell_of(0.25, 10.25)
    assert out[r - 4, c] > out[r + 4, c]  # heading +y (yaw pi/2): 2 m ahead beats 2 m behind


# ----------------------------------------------------------------------------------------- pairs


def _pairs_reference(pa, va, ra, wa, pb, vb, rb, wb, upper, spec):
    horizon, max_d, max_c, cs, ts, ss = spec
    segs, peaks = [], []
    for a in range(len(pa)):
        for b in range(len(pb)):
            if upper and b <= a:
                continue
            p, w = pb[b] - pa[a], vb[b] - va[a]
            if np.linalg.norm(p) > max_d:
                continue
            t = 0.0 if w @ w == 0 else float(np.clip(-(p @ w) / (w @ w), 0, horizon))
            c = max(np.linalg.norm(p + w * t) - ra[a] - rb[b], 0.0)
            if c > max_c:
                continue
            weight = math.sqrt(wa[a] * wb[b]) * math.exp(-c * c / (2 * cs * cs)) * math.exp(-t / ts)
            weight *= 1 - math.exp(-np.linalg.norm(w) / ss)
            if weight > 0:
                segs.append(np.concatenate([pa[a] + va[a] * t, pb[b] + vb[b] * t]))
                peaks.append(weight)
    return np.array(segs).reshape(-1, 4), np.array(peaks)


@pytest.mark.parametrize("upper", [True, False])
def test_closest_approach_matches_reference(upper):
    rng = np.random.default_rng(5)
    pa, va = rng.uniform(-20, 20, (25, 2)), rng.normal(0, 4, (25, 2))
    va[3] = 0.0
    ra, wa = rng.uniform(0.3, 1.2, 25), rng.uniform(0.5, 1, 25)
    pb, vb, rb, wb = (
        (pa, va, ra, wa)
        if upper
        else (np.zeros((1, 2)), np.array([[0.0, 8.0]]), np.ones(1), np.ones(1))
    )
    params = (3.0, 30.0, 4.0, 1.5, 1.5, 1.0)
    seg, peak = closest_approach(pa, va, ra, wa, pb, vb, rb, wb, upper, *params)
    ref_seg, ref_peak = _pairs_reference(pa, va, ra, wa, pb, vb, rb, wb, upper, params)
    assert len(peak) >= 3
    np.testing.assert_allclose(seg, ref_seg, atol=1e-12)
    np.testing.assert_allclose(peak, ref_peak, rtol=1e-12)


def test_head_on_pair_meets_in_the_middle():
    pa, va = np.array([[0.0, -10.0]]), np.array([[0.0, 5.0]])
    pb, vb = np.array([[0.0, 10.0]]), np.array([[0.0, -5.0]])
    seg, peak = closest_approach(
        pa,
        va,
        np.ones(1),
        np.ones(1),
        pb,
        vb,
        np.ones(1),
        np.ones(1),
        False,
        3.0,
        30.0,
        4.0,
        1.5,
        1.5,
        1.0,
    )
    # t* = 2 s, both at the origin
    np.testing.assert_allclose(seg, [[0.0, 0.0, 0.0, 0.0]], atol=1e-12)
    assert peak[0] == pytest.approx(math.exp(-2 / 1.5) * (1 - math.exp(-10.0)))


# ------------------------------------------------------------------------------------- normalize


def _normalize_reference(f, support_only, lo_q=5.0, hi_q=95.0, scale=1.0, degenerate=1e-6):
    g = np.log1p(np.maximum(f, 0) / scale)
    if g.max() <= 0:
        return np.zeros_like(f, dtype=np.float32)
    lo, hi = np.percentile(g[g > 0] if support_only else g, [lo_q, hi_q])
    if hi - lo <= degenerate:
        return (g / g.max()).astype(np.float32)
    return np.clip((g - lo) / (hi - lo), 0, 1).astype(np.float32)


def test_percentile_matches_numpy():
    rng = np.random.default_rng(6)
    for n in (1, 2, 3, 17, 16384):
        a = rng.exponential(1.0, n)
        a[: n // 3] = 0.0
        for q in (0.0, 5.0, 37.5, 95.0, 100.0):
            assert percentile(a, q) == pytest.approx(np.percentile(a, q), rel=1e-12, abs=1e-15)


@pytest.mark.parametrize("support_only", [True, False])
@pytest.mark.parametrize(
    "case",
    ["random", "all_zero", "constant", "sparse", "one_hot", "negative_ignored"],
)
def test_normalize_matches_reference_and_edge_cases(case, support_only):
    rng = np.random.default_rng(7)
    f = {
        "random": rng.exponential(2.0, (128, 128)),
        "all_zero": np.zeros((128, 128)),
        "constant": np.full((128, 128), 3.0),
        "sparse": np.where(rng.random((128, 128)) < 0.03, rng.uniform(1, 5, (128, 128)), 0.0),
        "one_hot": np.zeros((128, 128)),
        "negative_ignored": rng.normal(0, 1, (128, 128)),
    }[case]
    if case == "one_hot":
        f[40, 50] = 7.0
    out = normalize_field(f, 5.0, 95.0, 1.0, 1e-6, support_only)
    ref = _normalize_reference(f, support_only)
    assert out.dtype == np.float32 and out.min() >= 0 and out.max() <= 1
    np.testing.assert_allclose(out, ref, atol=1e-6)
    if case == "all_zero":
        assert not out.any()
    if case == "constant":
        assert np.all(out == 1.0)  # degenerate range: max scaling of a constant field gives 1
    if case == "one_hot" or (case == "sparse" and not support_only):
        g = np.log1p(f)  # all-cell percentiles of a 3 %-support field: p5 = p95 = 0 -> max scaling
        np.testing.assert_allclose(out, g / g.max(), atol=1e-6)
    # percentile scaling over the support: 5 % clip at each end
    if case == "sparse" and support_only:
        support = f > 0
        assert (
            0.03 < np.mean(out[support] == 1.0) < 0.07
            and 0.03 < np.mean(out[support] == 0.0) < 0.07
        )
    if case == "one_hot":
        assert out[40, 50] == 1.0 and out.sum() == 1.0


def test_normalize_into_reused_scratch_gives_normalize_field_bytes():
    """A rasterizer reuses one scratch for every field: leftovers of a dense field must not leak
    into the next (sparse, all-zero, degenerate) ones."""
    rng = np.random.default_rng(11)
    n = 64 * 64
    fields = [
        rng.exponential(2.0, n),
        np.where(rng.random(n) < 0.02, rng.uniform(1, 5, n), 0.0),
        np.zeros(n),
        np.full(n, 3.0),
        rng.normal(0, 1, n),
    ]
    scratch = Scratch.of_size(n)
    scratch.g[:] = 7.0  # dirty from an earlier call
    scratch.support[:] = 9.0
    for support_only in (True, False):
        for f in fields:
            out = np.full(n, -1.0, dtype=np.float32)
            normalize_into(out, f, 5.0, 95.0, 2.0, 1e-6, support_only, scratch)
            ref = _normalize_reference(f, support_only, scale=2.0)
            np.testing.assert_allclose(out, ref, atol=1e-6)
            np.testing.assert_array_equal(
                out, normalize_field(f.reshape(64, 64), 5.0, 95.0, 2.0, 1e-6, support_only).ravel()
            )


def test_weighted_sum_is_the_numpy_expression_bit_for_bit():
    rng = np.random.default_rng(12)
    static, occ, mv, mvru, inter, ttc = (rng.exponential(1.0, (32, 48)) for _ in range(6))
    w = np.array([0.7, 1.3, 0.9, 2.1, 0.4])
    out = np.full((32, 48), np.nan)
    weighted_sum(out, static, occ, mv, mvru, inter, ttc, w)
    ref = w[0] * static + w[1] * occ + w[2] * (mv + mvru) + w[3] * inter + w[4] * ttc
    np.testing.assert_array_equal(out, ref)
