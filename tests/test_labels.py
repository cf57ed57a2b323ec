"""Planning labels and world-model targets on hand-computed cases and independent references."""

from __future__ import annotations

import math

import numpy as np
import pytest
import shapely
from conftest import SPECS

from riskprep.codebook import Codebook, _finish, fit_codebook, load_codebook, save_codebook
from riskprep.geometry import box_corners_xy
from riskprep.labels import candidate_set
from riskprep.raster.collide import footprint_collisions, rectangles_intersect
from riskprep.sample import SamplePipeline, label_sample
from riskprep.schema import sample_arrays
from riskprep.sources import open_logs
from riskprep.spec import load_spec
from riskprep.trajectory import (
    LEFT,
    RIGHT,
    STRAIGHT,
    command_of,
    path_headings,
    prefix_errors,
    reference_path,
)

SPEC = load_spec(SPECS / "nuscenes_drf.toml")
MINI = load_spec(SPECS / "mini.toml")


def zero_codebook(spec=SPEC) -> Codebook:
    n_bins = len(spec.codebook.speed_bins)
    protos = np.zeros((n_bins, 3, spec.codebook.prototypes, spec.time.future, 2))
    return _finish(
        spec.codebook.speed_bins,
        protos,
        np.ones((n_bins, 3), int),
        (("zero",) * 3,) * n_bins,
        0.5,
        1,
    )


# ---------------------------------------------------------------------------------- trajectories


def test_zero_residual_gives_the_straight_constant_speed_reference():
    cands = candidate_set(8.0, math.pi / 2, STRAIGHT, zero_codebook(), SPEC)
    assert cands.shape == (12, 6, 3)
    t = 0.5 * np.arange(1, 7)
    for k in range(10):
        np.testing.assert_allclose(cands[k, :, 0], 0.0, atol=1e-12)
        np.testing.assert_allclose(cands[k, :, 1], 8.0 * t)
        np.testing.assert_allclose(cands[k, :, 2], math.pi / 2)
    np.testing.assert_allclose(cands[10, :, 1], 4.0 * t)  # half speed
    np.testing.assert_allclose(cands[11, :, :2], 0.0)  # standing still keeps the current heading
    np.testing.assert_allclose(cands[11, :, 2], math.pi / 2)
    ref = reference_path(5.0, 0.3, 3, 0.5)
    np.testing.assert_allclose(
        ref, [[2.5 * math.cos(0.3) * k, 2.5 * math.sin(0.3) * k] for k in (1, 2, 3)]
    )


def test_headings_of_a_circular_arc():
    r, step = 20.0, 0.1
    theta = step * np.arange(1, 7)
    xy = np.stack([r - r * np.cos(theta), r * np.sin(theta)], -1)  # a right turn from heading +y
    heading = path_headings(xy, math.pi / 2)
    # central chords = tangents
    np.testing.assert_allclose(heading[:5], math.pi / 2 - theta[:5], atol=1e-12)
    # last: backward chord
    np.testing.assert_allclose(heading[5], math.pi / 2 - 5.5 * step, atol=1e-12)


def test_command_rule_and_prefix_errors_by_hand():
    fut = np.zeros((6, 2))
    mask = np.ones(6, np.uint8)
    fut[-1, 0] = 2.0
    assert command_of(fut, mask) == RIGHT
    fut[-1, 0] = 1.999
    assert command_of(fut, mask) == STRAIGHT
    fut[-1, 0] = -2.0
    assert command_of(fut, mask) == LEFT
    fut[2, 0], mask[3:] = 3.0, 0  # the scene ends after 3 steps: the last valid waypoint decides
    assert command_of(fut, mask) == RIGHT
    assert command_of(fut, np.zeros(6, np.uint8)) == STRAIGHT
    gt = np.zeros((6, 2))
    pred = np.stack([np.zeros(6), np.arange(1.0, 7.0)], -1)  # errors 1..6 m
    np.testing.assert_allclose(prefix_errors(pred, gt, np.ones(6), (2, 4, 6)), [1.5, 2.5, 3.5])
    np.testing.assert_allclose(
        prefix_errors(pred, gt, np.r_[1, 1, 1, 0, 0, 0], (2, 4, 6)), [1.5, 2.0, 2.0]
    )


# ------------------------------------------------------------------------------------ collisions


def test_rectangle_intersection_agrees_with_shapely_on_random_pairs():
    rng = np.random.default_rng(0)
    n = 12000
    a = np.column_stack(
        [
            rng.uniform(-3, 3, n),
            rng.uniform(-3, 3, n),
            rng.uniform(-np.pi, np.pi, n),
            rng.uniform(0.2, 6, n),
            rng.uniform(0.2, 3, n),
        ]
    )
    b = np.column_stack(
        [
            rng.uniform(-3, 3, n),
            rng.uniform(-3, 3, n),
            rng.uniform(-np.pi, np.pi, n),
            rng.uniform(0.2, 6, n),
            rng.uniform(0.2, 3, n),
        ]
    )
    pa = shapely.polygons(box_corners_xy(a[:, :2], a[:, 3], a[:, 4], a[:, 2]))
    pb = shapely.polygons(box_corners_xy(b[:, :2], b[:, 3], b[:, 4], b[:, 2]))
    oracle = shapely.intersects(pa, pb)
    ambiguous = (shapely.distance(pa, pb) < 1e-6) & (
        shapely.area(shapely.intersection(pa, pb)) < 1e-9
    )
    ours = np.array([rectangles_intersect(*a[i], *b[i]) for i in range(n)])
    assert 0.2 < oracle.mean() < 0.8
    assert np.array_equal(ours[~ambiguous], oracle[~ambiguous])
    assert ambiguous.sum() < 5


def test_footprint_is_offset_and_rotated_with_the_heading():
    # a 1 x 1 box centred 3.0 m ahead: the footprint (centre 0.5 m ahead, half length 2.042)
    # reaches 2.542
    boxes = np.array([[[0.0, 3.0, 0.0, 1.0, 1.0]]])
    on = np.ones((1, 1), np.uint8)
    hit = footprint_collisions(
        np.zeros((1, 1, 2)), np.full((1, 1), math.pi / 2), 4.084, 1.85, 0.5, boxes, on
    )
    assert hit[0, 0] == 1  # 2.542 >= 2.5
    boxes[0, 0, 1] = 3.05
    hit = footprint_collisions(
        np.zeros((1, 1, 2)), np.full((1, 1), math.pi / 2), 4.084, 1.85, 0.5, boxes, on
    )
    assert hit[0, 0] == 0
    # turned to face +x, the footprint no longer reaches the box ahead, but one to the right
    hit = footprint_collisions(
        np.zeros((1, 1, 2)),
        np.zeros((1, 1)),
        4.084,
        1.85,
        0.5,
        np.array([[[2.9, 0.0, 0.0, 1.0, 1.0]]]),
        on,
    )
    assert hit[0, 0] == 1


# ------------------------------------------------------------------------------ toy-scene labels


def _label(logs, scene, index, spec=MINI, codebook=None):
    row = int(
        np.flatnonzero(
            (logs.samples.column("scene_name").to_numpy(zero_copy_only=False) == scene)
            & (logs.sample_index == index)
        )[0]
    )
    pipeline = SamplePipeline(logs, spec, codebook or zero_codebook(spec))
    return pipeline.label(pipeline.context(row))


def test_ego_future_command_and_scene_end(toy):
    out = _label(toy, "scene-straight", 16)  # 3 keyframes left in the scene
    np.testing.assert_array_equal(out["ego_fut_mask"], [1, 1, 1, 0, 0, 0])
    np.testing.assert_allclose(out["ego_fut"][:, 1], [5, 10, 15, 15, 15, 15], atol=1e-9)
    np.testing.assert_allclose(out["ego_fut"][:, 0], 0, atol=1e-9)
    np.testing.assert_allclose(out["ego_fut"][:, 2], math.pi / 2, atol=1e-9)
    assert out["command"] == STRAIGHT
    assert out["ego_fut"].dtype == np.float64
    np.testing.assert_array_equal(out["cand_coll_mask"][:, 3:], 0)


def test_ego_history_extrapolates_before_the_scene_start(toy):
    out = _label(toy, "scene-straight", 1)  # one real past keyframe (index 0)
    np.testing.assert_allclose(out["ego_hist"][:, 1], [-15, -10, -5, 0], atol=1e-5)
    np.testing.assert_allclose(out["ego_hist"][:, 5], 10.0, atol=1e-4)  # vy from pose differences
    np.testing.assert_allclose(out["ego_hist"][:, 3], 1.0, atol=1e-6)  # sin(heading) = 1: facing +y


def test_collision_labels_against_a_parked_car(toy):
    out = _label(toy, "scene-straight", 2)
    # speed 10 m/s: the reference reaches y = 5, 10, ... 30; the parked car spans y in [8, 12] now.
    # The footprint [y - 1.542, y + 2.542] overlaps it for y in [5.458, 13.542].
    for k in range(10):
        np.testing.assert_array_equal(out["cand_coll"][k], [0, 1, 0, 0, 0, 0])
    # half speed: y = 2.5 .. 15
    np.testing.assert_array_equal(out["cand_coll"][10], [0, 0, 1, 1, 1, 0])
    np.testing.assert_array_equal(out["cand_coll"][11], 0)  # standing still
    np.testing.assert_allclose(
        out["cand_err"][11],
        [np.mean([5, 10]), np.mean([5, 10, 15, 20]), np.mean([5, 10, 15, 20, 25, 30])],
        rtol=1e-6,
    )


def _cells(mask):
    return set(zip(*np.nonzero(mask), strict=True))


def _footprint(logs, x, y, yaw=math.pi / 2, length=4.0, w=2.0):
    from riskprep.raster.boxes import fill_boxes
    from riskprep.raster.grid import RasterGrid

    grid = RasterGrid.from_spec(MINI.grid)
    out = np.zeros((grid.height, grid.width))
    fill_boxes(
        out,
        np.array([x]),
        np.array([y]),
        np.array([length]),
        np.array([w]),
        np.array([yaw]),
        np.ones(1),
        grid.x_min,
        grid.y_max,
        grid.res,
    )
    return out > 0


def test_sources_and_sinks_of_entering_leaving_and_appearing_actors(toy):
    out = _label(toy, "scene-still", 0)
    src, snk = out["source"][0], out["sink"][0]
    appears, enters = _footprint(toy, 10, 10), _footprint(toy, 20, -20)
    vanishes, leaves = _footprint(toy, -10, 5), _footprint(toy, 0, 37)
    # every entering cell comes from outside the grid
    assert _cells(src) == _cells(appears) | _cells(enters)
    assert _cells(snk) == _cells(vanishes) | _cells(leaves)
    assert (
        not (src & ~out["occ"][1].astype(bool)).any()
        and not (snk & ~out["occ"][0].astype(bool)).any()
    )
    # the entering car has flow (it was annotated before), pointing back 10 m
    r, c = next(iter(_cells(enters)))
    assert out["flow_mask"][0, r, c] == 1
    np.testing.assert_allclose(out["flow"][0, :, r, c], [0.0, 10.0], atol=1e-4)
    # step 2: nothing appears; the cars annotated only up to t = 1 vanish where they were at t = 1
    assert not out["source"][1].any()
    assert _cells(out["sink"][1]) == _cells(appears) | _cells(enters)
    # the two movers keep flowing
    assert out["flow_mask"][1].sum() == 2 * _footprint(toy, 0, 0).sum()


def _warp(prev, flow, mask, grid):
    """Bilinear backward warp O_{t-1}(x - F(x)) at flow-masked cells (zero outside the grid)."""
    h, w = prev.shape
    rows, cols = np.nonzero(mask)
    x = grid.x_min + (cols + 0.5) * grid.res - flow[0, rows, cols]
    y = grid.y_max - (rows + 0.5) * grid.res - flow[1, rows, cols]
    # continuous cell index
    fc, fr = (x - grid.x_min) / grid.res - 0.5, (grid.y_max - y) / grid.res - 0.5
    c0, r0 = np.floor(fc).astype(int), np.floor(fr).astype(int)
    out = np.zeros(prev.shape)
    for dr in (0, 1):
        for dc in (0, 1):
            rr, cc = r0 + dr, c0 + dc
            wgt = (1 - np.abs(fr - rr)) * (1 - np.abs(fc - cc))
            ok = (rr >= 0) & (rr < h) & (cc >= 0) & (cc < w)
            out[rows[ok], cols[ok]] += wgt[ok] * prev[rr[ok], cc[ok]]
    return out


@pytest.mark.parametrize("which", ["toy", pytest.param("real", marks=pytest.mark.real_data)])
def test_gt_flow_warps_occupancy_onto_the_next_step(which, request):
    """Rigid toy motion must warp exactly; real boxes change size and jitter in yaw between
    keyframes, so there the bound is lower (bilinear warp thresholded at 0.5, IoU over the
    flow-masked cells)."""
    from riskprep.raster.grid import RasterGrid

    cases, bound, min_cells = [], (0.95 if which == "toy" else 0.85), (8 if which == "toy" else 20)
    if which == "toy":
        toy = request.getfixturevalue("toy")
        spec, logs, rows = (
            MINI,
            toy,
            [
                int(
                    np.flatnonzero(
                        toy.samples.column("scene_name").to_numpy(zero_copy_only=False)
                        == "scene-still"
                    )[0]
                )
            ],
        )
    else:
        spec, logs, rows = SPEC, request.getfixturevalue("real_logs"), list(range(5, 300, 37))
    grid = RasterGrid.from_spec(spec.grid)
    pipeline = SamplePipeline(logs, spec, zero_codebook(spec))
    for row in rows:
        out = pipeline.label(pipeline.context(row))
        for t in range(1, 4):
            mask = out["flow_mask"][t - 1] > 0
            if mask.sum() < min_cells:
                continue
            warped = (
                _warp(
                    out["occ"][t - 1], out["flow"][t - 1], mask & ~(out["source"][t - 1] > 0), grid
                )
                >= 0.5
            )
            target = (out["occ"][t] > 0) & mask & ~(out["source"][t - 1] > 0)
            cases.append(np.logical_and(warped, target).sum() / np.logical_or(warped, target).sum())
    assert len(cases) >= 3 and min(cases) >= bound, cases


# -------------------------------------------------------------------------------------- codebook


def test_codebook_ignores_val_samples(toy, tmp_path):
    from dataclasses import replace

    spec = replace(MINI, codebook=replace(MINI.codebook, min_group=10))
    base = fit_codebook(toy, spec)
    assert base.n_train == 3 * 14  # 3 train scenes of 20 keyframes, 14 with a complete future
    path = save_codebook(base, tmp_path / "cb.json")
    assert load_codebook(path).hash == base.hash
    # edit every val scene's ego poses: the codebook must not change
    logs2 = open_logs(toy.root)
    val = logs2.samples.column("split").to_numpy(zero_copy_only=False) == "val"
    logs2.ego_t[val] += np.array([3.0, -2.0, 0.0])
    logs2.ego_q[val] = [math.cos(0.3), 0, 0, math.sin(0.3)]
    assert fit_codebook(logs2, spec).hash == base.hash
    logs2.ego_t[~val] *= 1.01  # a train edit does change it
    assert fit_codebook(logs2, spec).hash != base.hash
    (tmp_path / "cb.json").write_text(path.read_text().replace('"n_train": 42', '"n_train": 41'))
    with pytest.raises(ValueError, match="does not match its hash"):
        load_codebook(tmp_path / "cb.json")


def test_label_sample_names_shapes_and_dtypes_follow_the_schema(real_logs):
    cb = zero_codebook()
    out = label_sample(real_logs, real_logs.sample_tokens[40], SPEC, cb)
    arrays = sample_arrays(SPEC)
    for name, arr in out.items():
        if name in arrays:
            assert np.shape(arr) == arrays[name].shape, name
            assert np.can_cast(np.asarray(arr).dtype, np.float64), name
            got, spec = np.asarray(arr), arrays[name]
            # quantized later, or floats
            if spec.scale is not None or np.dtype(spec.dtype).kind == "f":
                assert got.dtype.kind == "f", name
            elif name == "command":
                assert got.dtype.kind in "iu" and int(got) in (0, 1, 2), name
            elif spec.dtype == "uint8":  # masks and labels: binary
                assert got.dtype.kind in "bu" and set(np.unique(got).tolist()) <= {0, 1}, name
            else:
                assert got.dtype.kind in "iu" and np.can_cast(got.dtype, spec.dtype), name
    assert set(arrays) - {"risk_hist", "map_layers"} <= set(out)
    assert out["actors_mask"].sum() > 20 and out["fut_boxes_mask"].sum() > 50
    assert (out["fut_boxes_class"] >= 0).sum() == (out["fut_boxes_mask"].sum(1) > 0).sum()
    with pytest.raises(KeyError):
        label_sample(real_logs, "nope", SPEC, cb)


def test_one_sample_calls_reuse_the_map_index_and_match_a_fresh_pipeline(real_logs, monkeypatch):
    import riskprep.fields
    from riskprep import sample

    built = []
    original = riskprep.fields.MapIndex

    def counting(table):
        built.append(1)
        return original(table)

    monkeypatch.setattr(riskprep.fields, "MapIndex", counting)
    sample._pipeline.cache_clear()
    cb = zero_codebook()
    location = real_logs.sample_location(40)
    tokens = [
        t for r, t in enumerate(real_logs.sample_tokens) if real_logs.sample_location(r) == location
    ]
    first = label_sample(real_logs, tokens[0], SPEC, cb)
    label_sample(real_logs, tokens[1], SPEC, cb)
    sample.rasterize_sample(real_logs, tokens[2], SPEC)
    assert len(built) == 1  # one index for the location, not one per call
    fresh = SamplePipeline(real_logs, SPEC, cb)
    expected = fresh.label(fresh.context(real_logs.row_of(tokens[0])))
    assert set(first) == set(expected)
    for name in expected:
        np.testing.assert_array_equal(first[name], expected[name], err_msg=name)
