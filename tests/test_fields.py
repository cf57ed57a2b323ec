"""Map layers and DRF channels against independent oracles: shapely at the cell centres and
nuscenes-devkit's own ``NuScenesMap.get_map_mask`` for the same patch, resolution and orientation.

Why the devkit oracle needs tolerances (and the shapely one does not):
- the devkit rounds polygon vertices to whole pixels and ``cv2.fillPoly`` fills every pixel the
  outline touches, so its polygons grow by about half a pixel per edge: its mask contains ours, and
  every pixel it adds touches ours. For a shape d cells deep that caps the IoU near d / (d + 1):
  ~0.97 for drivable areas, ~0.95 for lanes, ~0.87 for 4 m crosswalks, ~0.67 for 1 m stop lines at
  0.5 m (~0.86 for 3 m walkways). Every polygon layer is therefore checked by containment both
  ways (ours within the devkit's, the devkit's within one cell of ours), and the wide layers
  (drivable area, lanes, carparks) also by IoU >= 0.90;
- it draws lines 2 px thick at any resolution (1 m at 0.5 m/px) from int-truncated vertices, so
  line layers are compared by agreement within one cell rather than IoU;
- it paints drivable-area polygons in order and clears their holes, so where one polygon's hole is
  another polygon's road (real mini data) the devkit says "not drivable" and our union says
  drivable;
- it has no road_edge layer: ours is compared with the boundary of its drivable-area mask;
- under Shapely 2 its ``mask_for_lines`` raises for a divider clipped into a MultiLineString; the
  test patches that static method to iterate the parts (drawn exactly as the devkit draws them).
"""

from __future__ import annotations

import numpy as np
import pytest
import shapely
from conftest import SPECS

from riskprep.fields import (
    EgoPose,
    FieldRasterizer,
    frame_channels,
    map_context,
    motion_raw,
    occupancy_raw,
)
from riskprep.geometry import box_corners_xy
from riskprep.maps import MapIndex, devkit_line_masks, devkit_patch, rasterize_map
from riskprep.raster.grid import RasterGrid
from riskprep.sample import SamplePipeline
from riskprep.sources import open_logs
from riskprep.sources.base import VEHICLE
from riskprep.spec import LINE_LAYERS, MAP_LAYERS, POLYGON_LAYERS, load_spec
from riskprep.states import actor_states, planning_frame

SPEC = load_spec(SPECS / "nuscenes_drf.toml")
GRID = RasterGrid.from_spec(SPEC.grid)
# shapes >= ~7 cells deep: IoU >= 0.90 reachable
WIDE_LAYERS = ("drivable_area", "lane", "carpark_area")


def _iou(a: np.ndarray, b: np.ndarray) -> float:
    union = np.logical_or(a, b).sum()
    return 1.0 if union == 0 else np.logical_and(a, b).sum() / union


def _dilate(mask: np.ndarray) -> np.ndarray:
    out = mask.copy()
    out[1:] |= mask[:-1]
    out[:-1] |= mask[1:]
    out[:, 1:] |= mask[:, :-1]
    out[:, :-1] |= mask[:, 1:]
    return out


def _sample_rows(logs, n):
    return np.linspace(0, len(logs.sample_tokens) - 1, n).astype(int)


class _Oracle:
    """Exact layer membership of metric points: shapely on the global map geometry."""

    def __init__(self, logs):
        self.logs, self.cache = logs, {}

    def geometries(self, location, layer):
        if (location, layer) not in self.cache:
            table = self.logs.map_table(location)
            geoms = []
            for lay, rings in zip(
                table.column("layer").to_pylist(), table.column("rings").to_pylist(), strict=True
            ):
                if lay == layer:
                    pts = [np.reshape(r, (-1, 2)) for r in rings]
                    geoms.append(
                        shapely.Polygon(pts[0], pts[1:])
                        if layer in POLYGON_LAYERS
                        else shapely.LineString(pts[0])
                    )
            shapely.prepare(geoms)  # fast point queries, the same answers
            self.cache[(location, layer)] = (geoms, shapely.STRtree(geoms))
        return self.cache[(location, layer)]

    def layer(self, row, frame, layer):
        """(H, W) bool of the cell centres of our grid in ``layer`` (lines: within the half
        width)."""
        x, y = GRID.centers()
        a, b = frame.rotation[:2, :2], frame.translation[:2]  # local = a @ g + b on the ground
        g = (np.stack([x.ravel(), y.ravel()], 1) - b) @ np.linalg.inv(a).T
        gx, gy = g[:, 0].reshape(x.shape), g[:, 1].reshape(x.shape)
        geoms, tree = self.geometries(self.logs.sample_location(row), layer)
        out = np.zeros(x.shape, bool)
        view = shapely.box(gx.min() - 5, gy.min() - 5, gx.max() + 5, gy.max() + 5)
        half = SPEC.map.line_half_width
        for k in tree.query(view):
            if layer in POLYGON_LAYERS:
                part, pad = geoms[k], 0.0  # prepared: the whole polygon is as fast as its part
            else:
                part, pad = shapely.intersection(geoms[k], view), half  # exact inside the view
            # only the centres within reach of the part's bounding box can be in it
            x0, y0, x1, y1 = part.bounds
            near = (gx >= x0 - pad) & (gx <= x1 + pad) & (gy >= y0 - pad) & (gy <= y1 + pad)
            if not near.any():
                continue
            if layer in POLYGON_LAYERS:
                out[near] |= shapely.contains_xy(part, gx[near], gy[near])
            else:
                out[near] |= shapely.distance(part, shapely.points(gx[near], gy[near])) < half
        return out


def _datasets(request):
    return request.getfixturevalue(request.param)


@pytest.fixture(params=[pytest.param("real_logs", marks=pytest.mark.real_data), "synth_logs"])
def logs(request):
    return _datasets(request)


@pytest.fixture(scope="module")
def map_index():
    """The MapIndex of a location of some logs, built once per module (a real map takes seconds)."""
    built = {}

    def get(logs, location: str) -> MapIndex:
        if (id(logs), location) not in built:  # the logs are kept: their id stays theirs
            built[id(logs), location] = logs, MapIndex(logs.map_table(location))
        return built[id(logs), location][1]

    return get


# one worker runs both map tests of a dataset: they share its MapIndex
@pytest.mark.xdist_group("map_layers")
def test_map_layers_match_cell_centre_oracle(logs, map_index):
    oracle = _Oracle(logs)
    checked = 0
    for row in _sample_rows(logs, 8):
        frame = planning_frame(logs, row)
        raster = rasterize_map(map_index(logs, logs.sample_location(row)), frame, GRID, SPEC)
        for layer in MAP_LAYERS:
            exact = oracle.layer(row, frame, layer)
            ours = raster.layer(layer) > 0
            assert _iou(ours, exact) >= 0.99, (layer, row)
            assert np.sum(ours != exact) <= 3, (layer, row)
            checked += int(exact.any())
    assert checked >= 16


@pytest.fixture()
def devkit_line_patch():
    """The devkit's Shapely-2 crash on MultiLineString dividers worked around
    (`riskprep.maps.devkit_line_masks`)."""
    with devkit_line_masks():
        yield


@pytest.mark.xdist_group("map_layers")
def test_map_layers_match_devkit_get_map_mask(logs, devkit_line_patch, map_index):
    from nuscenes.map_expansion.map_api import NuScenesMap

    dataroot = logs.meta["dataroot"]
    maps = {}
    devkit_layers = [m for m in MAP_LAYERS if m != "road_edge"]
    stats = {m: [] for m in MAP_LAYERS}
    for row in _sample_rows(logs, 8):
        loc = logs.sample_location(row)
        if loc not in maps:
            maps[loc] = NuScenesMap(dataroot=dataroot, map_name=loc)
        frame = planning_frame(logs, row)
        ours = rasterize_map(map_index(logs, loc), frame, GRID, SPEC)
        patch, angle = devkit_patch(frame, GRID)
        masks = maps[loc].get_map_mask(
            patch, angle, devkit_layers, canvas_size=(GRID.height, GRID.width)
        )
        # devkit row 0 = rear edge
        devkit = {m: masks[k][::-1] > 0 for k, m in enumerate(devkit_layers)}
        drv = devkit["drivable_area"]
        edge = drv ^ np.roll(drv, 1, 0) | drv ^ np.roll(drv, 1, 1)
        edge[0, :] = edge[:, 0] = False
        devkit["road_edge"] = edge
        for layer in MAP_LAYERS:
            a, b = ours.layer(layer) > 0, devkit[layer]
            assert a.any() == b.any(), (layer, row)
            if not a.any():
                continue
            if layer in POLYGON_LAYERS:
                inside = (a & b).sum() / a.sum()  # ours within the devkit's
                grown = (b & _dilate(a)).sum() / b.sum()  # the devkit's within one cell of ours
                stats[layer].append((min(inside, grown), _iou(a, b)))
            else:  # 2 px lines from truncated vertices vs our 1 m band: agreement within two cells
                recall = (b & _dilate(_dilate(a))).sum() / b.sum()
                precision = (a & _dilate(_dilate(b))).sum() / a.sum()
                stats[layer].append((min(recall, precision), None))
    assert sum(len(v) for v in stats.values()) >= 20
    # the synthetic town holds every layer: none goes unchecked
    if logs.meta["version"] == "v1.0-trainval":
        assert all(stats[m] for m in MAP_LAYERS), {m: len(v) for m, v in stats.items()}
    for layer, values in stats.items():
        if not values:
            # absent from the real mini maps' sampled patches (both sides agree: asserted above)
            continue
        bound = 0.95 if layer in POLYGON_LAYERS else 0.90
        assert min(v[0] for v in values) >= bound, (layer, values)
        if layer in WIDE_LAYERS:
            assert min(v[1] for v in values) >= 0.90, (layer, values)


def _occupancy_oracle(actors) -> np.ndarray:
    """Shapely: per group the union of the oriented boxes at the cell centres, groups summed."""
    x, y = GRID.centers()
    oracle = np.zeros(x.shape)
    for g in (0, 1, 2):
        sel = actors.group == g
        polys = [
            shapely.Polygon(c)
            for c in box_corners_xy(
                actors.xy[sel], actors.length[sel], actors.width[sel], actors.yaw[sel]
            )
        ]
        if polys:
            oracle += shapely.intersects_xy(shapely.unary_union(polys), x, y)
    return oracle


def test_occupancy_matches_shapely_rasterization(logs):
    for row in _sample_rows(logs, 6):
        frame = planning_frame(logs, row)
        actors = actor_states(logs, row, frame)
        ours = occupancy_raw(actors, GRID)
        oracle = _occupancy_oracle(actors)
        np.testing.assert_array_equal(ours, oracle)
        assert ours.max() >= 1


def test_frame_offsets_of_placed_actors(real_logs_dir):
    logs = open_logs(real_logs_dir)  # a private copy: the test moves two boxes
    row = 100
    frame = planning_frame(logs, row)
    inv = frame.inverse()
    i, j = logs.box_start[row], logs.box_start[row] + 1
    for k, local in ((i, (0.0, 10.0)), (j, (4.0, 0.0))):
        logs.box_xyz[k] = inv.points(np.array([local[0], local[1], 0.0]))
        # 1 m boxes on a cell corner cover the 2 x 2 cells around it
        logs.box_wlh[k] = (1.0, 1.0, 1.5)
        logs.box_group[k] = VEHICLE
    actors = actor_states(logs, row, frame)
    np.testing.assert_allclose(actors.xy[:2], [[0.0, 10.0], [4.0, 0.0]], atol=1e-9)
    occ = occupancy_raw(actors.select(np.isin(actors.rows, [i, j])), GRID)
    ego_r, ego_c = GRID.cell_of(0.0, 0.0)  # the cell holding the lidar origin
    assert GRID.cell_of(0.0, 10.0) == (ego_r - 20, ego_c) and GRID.cell_of(4.0, 0.0) == (
        ego_r,
        ego_c + 8,
    )
    expected = {(ego_r - 20 + di, ego_c + dj) for di in (0, -1) for dj in (0, -1)}
    expected |= {(ego_r + di, ego_c + 8 + dj) for di in (0, -1) for dj in (0, -1)}
    assert set(zip(*np.nonzero(occ), strict=True)) == expected


def test_nan_velocity_is_a_standing_actor_and_never_nan(logs):
    pipeline = SamplePipeline(logs, SPEC)
    fr = pipeline.rasterizer
    for row in _sample_rows(logs, 4):
        out = pipeline.rasterize(pipeline.context(int(row)))
        assert np.isfinite(out["risk_hist"]).all()
        assert out["risk_hist"].min() >= 0 and out["risk_hist"].max() <= 1
    row = int(_sample_rows(logs, 4)[1])
    frame = planning_frame(logs, row)
    actors = actor_states(logs, row, frame)
    assert np.isnan(actors.velocity).any()
    drivable = rasterize_map(fr.map_index(logs.sample_location(row)), frame, GRID, SPEC).layer(
        "drivable_area"
    )
    zeroed = actors.__class__(
        **{**actors.__dict__, "velocity": np.nan_to_num(actors.velocity, nan=0.0)}
    )
    np.testing.assert_array_equal(
        motion_raw(actors, (0,), drivable, GRID, SPEC),
        motion_raw(zeroed, (0,), drivable, GRID, SPEC),
    )


def test_channel_order_and_shapes_follow_the_spec(logs):
    from riskprep.sample import rasterize_sample

    token = logs.sample_tokens[len(logs.sample_tokens) // 2]
    out = rasterize_sample(logs, token, SPEC)
    assert out["risk_hist"].shape == (4, 7, 128, 128) and out["risk_hist"].dtype == np.float32
    assert out["map_layers"].shape == (9, 128, 128) and out["map_layers"].dtype == np.uint8
    row = logs.sample_row[token]
    frame = planning_frame(logs, row)
    fr = FieldRasterizer(logs, SPEC)
    maps = fr.map_raster(row, frame)
    actors = actor_states(logs, row, frame)
    from riskprep.states import ego_states

    ego = ego_states(logs, np.array([row]), frame)
    pose = EgoPose(ego.xy[0], float(ego.yaw[0]), ego.velocity[0])
    sub = frame_channels(
        map_context(maps, SPEC), actors, pose, GRID, SPEC, ("occupancy", "aggregate")
    )
    np.testing.assert_array_equal(sub[0], out["risk_hist"][-1, 1])  # current frame is last
    np.testing.assert_array_equal(sub[1], out["risk_hist"][-1, 6])
    np.testing.assert_array_equal(out["map_layers"][0], maps.layer("drivable_area"))
    for k, name in enumerate(SPEC.channels.map):  # every layer in the spec's order
        np.testing.assert_array_equal(out["map_layers"][k], maps.layer(name), err_msg=name)
    # the current frame's occupancy channel against the shapely union oracle, scaled
    np.testing.assert_allclose(
        out["risk_hist"][-1, 1], _occupancy_oracle(actors) / SPEC.normalize.occupancy_max, atol=1e-7
    )
    with pytest.raises(KeyError, match="not in canonical logs"):
        rasterize_sample(logs, "nope", SPEC)
    assert LINE_LAYERS == MAP_LAYERS[6:]


def test_tiles_are_the_polygon_cut_by_the_tile_squares():
    """`_tiles` (clipping by halving) against one intersection per `TILE` square: the same pieces
    square by square, and their union is the polygon."""
    from riskprep.maps import TILE, _tiles

    # a 300 m x 200 m block with 4 x 3 holes (a street grid), corners off the tile lines
    outer = [(3.3, -7.1), (303.3, -7.1), (303.3, 192.9), (3.3, 192.9)]
    holes = [
        [(x, y), (x + 50.0, y), (x + 50.0, y + 40.0), (x, y + 40.0)]
        for x in (20.2, 90.2, 160.2, 230.2)
        for y in (10.4, 70.4, 130.4)
    ]
    polygon = shapely.Polygon(outer, holes)
    pieces = _tiles([np.ravel(outer).tolist(), *(np.ravel(h).tolist() for h in holes)])
    got: dict[tuple[int, int], float] = {}
    for rings in pieces:
        piece = shapely.Polygon(rings[0], rings[1:])
        x0, y0, x1, y1 = piece.bounds
        key = (int(np.floor(x0 / TILE + 1e-9)), int(np.floor(y0 / TILE + 1e-9)))
        assert x1 <= (key[0] + 1) * TILE + 1e-9 and y1 <= (key[1] + 1) * TILE + 1e-9
        got[key] = got.get(key, 0.0) + piece.area
    want = {}
    for i in range(0, 10):
        for j in range(-1, 7):
            square = shapely.box(i * TILE, j * TILE, (i + 1) * TILE, (j + 1) * TILE)
            area = shapely.intersection(polygon, square).area
            if area > 0:
                want[(i, j)] = area
    assert got.keys() == want.keys()
    for key, area in want.items():
        assert got[key] == pytest.approx(area, rel=1e-9), key
    union = shapely.union_all([shapely.Polygon(r[0], r[1:]) for r in pieces])
    assert shapely.symmetric_difference(union, polygon).area < 1e-6


def test_frames_in_threads_equal_frames_in_turn(synth_logs):
    """Each thread composes frames in its own work arrays (`thread_buffers`)."""
    from concurrent.futures import ThreadPoolExecutor

    from riskprep.sample import rasterize_sample

    tokens = [synth_logs.sample_tokens[r] for r in _sample_rows(synth_logs, 12)]
    alone = [rasterize_sample(synth_logs, t, SPEC)["risk_hist"] for t in tokens]
    with ThreadPoolExecutor(4) as pool:
        threaded = list(
            pool.map(lambda t: rasterize_sample(synth_logs, t, SPEC)["risk_hist"], tokens)
        )
    for a, b in zip(alone, threaded, strict=True):
        np.testing.assert_array_equal(a, b)
