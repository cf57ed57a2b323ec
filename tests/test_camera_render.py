"""The camera renderer (`riskprep.raster.camera.render_view`) against an independent numpy renderer
and against geometry computed by hand with the pinhole formula.

The reference below shares no code with the kernel: it builds every pixel's ray with
``np.linalg.solve(K, [u, v, 1])``, intersects all rays with all boxes at once by slabs in the box
frames, and applies the shading, ground and sky rules of the module docstring from their
definitions (only the colour constants FACE_SHADES, SKY_HORIZON and SKY_ZENITH are read from the
module, and FACE_SHADES is checked against the brief's values). Pixels whose ray grazes a box edge
or a texel border may be decided either way by rounding, hence the 99.9 % agreement.
"""

from __future__ import annotations

import math

import numba
import numpy as np
import pytest

from riskprep.raster.camera import (
    FACE_SHADES,
    SKY_HORIZON,
    SKY_ZENITH,
    render_view,
    shaded_colours,
)

# camera frame (x right, y down, z forward) -> a frame with x forward, y left, z up
CAM_AXES = np.array([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])
# nuScenes CAM_FRONT intrinsic (1600 x 900), scaled to 96 x 54
K_NUSC = np.array([[1266.417, 0.0, 816.267], [0.0, 1266.417, 491.507], [0.0, 0.0, 1.0]])
SCALE = 96 / 1600
K_SMALL = np.diag([SCALE, SCALE, 1.0]) @ K_NUSC


def _rot_z(a):
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def _rot_y(a):
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])


def _pose(position, heading=0.0, pitch=0.0):
    """cam_to_world of a camera at ``position`` looking along ``heading`` (CCW from +x), tilted
    down by ``pitch`` rad."""
    out = np.eye(4)
    out[:3, :3] = _rot_z(heading) @ _rot_y(pitch) @ CAM_AXES
    out[:3, 3] = position
    return out


# --------------------------------------------------------------------------- numpy reference


def _reference(k, pose, w, h, texture, origin, res, palette, centres, sizes, yaws, colours, far):
    """rgb, depth, ids by the rules of the module docstring, vectorized over pixels and boxes."""
    cols, rows = np.meshgrid(np.arange(w) + 0.5, np.arange(h) + 0.5)
    pix = np.stack([cols.ravel(), rows.ravel(), np.ones(w * h)])
    d_cam = np.linalg.solve(k, pix).T  # (P, 3), z == 1: depth == ray parameter
    rot, o = pose[:3, :3], pose[:3, 3]
    d = d_cam @ rot.T
    length = np.linalg.norm(d, axis=1)
    n_pix = d.shape[0]

    # ground
    with np.errstate(divide="ignore", invalid="ignore"):
        t_ground = np.where(d[:, 2] < 0, -o[2] / d[:, 2], np.inf)
    t_ground = np.where((t_ground > 0) & (t_ground * length <= far), t_ground, np.inf)
    on_ground = np.isfinite(t_ground)
    gx = o[0] + np.where(on_ground, t_ground, 0) * d[:, 0]
    gy = o[1] + np.where(on_ground, t_ground, 0) * d[:, 1]
    c = np.floor((gx - origin[0]) / res).astype(np.int64)
    r = np.floor((gy - origin[1]) / res).astype(np.int64)
    inside = (c >= 0) & (c < texture.shape[1]) & (r >= 0) & (r < texture.shape[0])
    cls = np.where(
        inside, texture[r.clip(0, texture.shape[0] - 1), c.clip(0, texture.shape[1] - 1)], 0
    )

    # sky
    s = np.clip(d[:, 2] / length, 0.0, 1.0)[:, None]
    hor, zen = np.array(SKY_HORIZON, float), np.array(SKY_ZENITH, float)
    sky = np.floor(hor + (zen - hor) * s + 0.5).astype(np.uint8)

    rgb = np.where(on_ground[:, None], palette[cls], sky)
    depth = t_ground.copy()
    ids = np.full(n_pix, -1)

    if len(centres):
        cy, sy = np.cos(yaws), np.sin(yaws)  # (M,)
        rel = o - centres  # (M, 3)
        o_box = np.stack(
            [rel[:, 0] * cy + rel[:, 1] * sy, -rel[:, 0] * sy + rel[:, 1] * cy, rel[:, 2]], -1
        )
        d_box = np.stack(
            [
                d[:, None, 0] * cy + d[:, None, 1] * sy,
                -d[:, None, 0] * sy + d[:, None, 1] * cy,
                np.broadcast_to(d[:, None, 2], (n_pix, len(centres))),
            ],
            -1,
        )  # (P, M, 3)
        half = 0.5 * sizes[:, [1, 0, 2]]  # length along box x, width along y, height along z
        with np.errstate(divide="ignore", invalid="ignore"):
            ta = (-half - o_box) / d_box
            tb = (half - o_box) / d_box
        t_near, t_far = np.minimum(ta, tb), np.maximum(ta, tb)
        parallel = d_box == 0
        within = np.broadcast_to(np.abs(o_box) <= half, d_box.shape)
        t_near = np.where(parallel, np.where(within, -np.inf, np.inf), t_near)
        t_far = np.where(parallel, np.where(within, np.inf, -np.inf), t_far)
        t_enter, t_exit = t_near.max(-1), t_far.min(-1)
        axis = t_near.argmax(-1)  # the slab entered last: the face hit
        hit = (t_enter <= t_exit) & (t_enter > 0) & (t_enter * length[:, None] <= far)
        t_box = np.where(hit, t_enter, np.inf)
        first = t_box.argmin(1)  # lowest index on a tie
        every = np.arange(n_pix)
        t_first = t_box[every, first]
        wins = t_first < depth
        # faces: 0 top (1.0), 1 ends +-x (0.8), 2 sides +-y (0.6), 3 bottom (0.45)
        ax = axis[every, first]
        down = d_box[every, first, 2] < 0
        face = np.where(ax == 0, 1, np.where(ax == 1, 2, np.where(down, 0, 3)))
        shade = np.array([1.0, 0.8, 0.6, 0.45])[face]
        box_rgb = np.floor(colours[first].astype(float) * shade[:, None] + 0.5).astype(np.uint8)
        rgb = np.where(wins[:, None], box_rgb, rgb)
        depth = np.where(wins, t_first, depth)
        ids = np.where(wins, first, ids)
    return rgb.reshape(h, w, 3), depth.reshape(h, w), ids.reshape(h, w)


def _scene():
    """A 96 x 54 view over a random texture with 8 boxes: overlaps in depth, one behind the
    camera, one across the left border, one floating (bottom face visible), one across the far
    limit, one rotated."""
    rng = np.random.default_rng(7)
    pose = _pose([3.0, -2.0, 2.2], heading=0.25, pitch=0.06)
    texture = rng.integers(0, 5, (60, 90)).astype(np.uint8)
    palette = rng.integers(0, 256, (5, 3)).astype(np.uint8)
    fwd = np.array([math.cos(0.25), math.sin(0.25), 0.0])
    left = np.array([-math.sin(0.25), math.cos(0.25), 0.0])
    at = [
        (8, 0.5, 0.8),  # near, in front of the next two
        (14, 1.2, 0.9),
        (22, -0.8, 1.0),
        (-6, 0.0, 0.8),  # behind the camera
        (9, 6.0, 0.8),  # across the left border
        (12, -2.0, 3.2),  # floating above the camera: bottom face
        (40, 7.0, 1.2),  # beyond max_distance in part (a long box)
        (18, -4.0, 0.75),
    ]
    centres = np.array([[3.0, -2.0, 0.0] + a * fwd + b * left + [0, 0, z] for a, b, z in at])
    sizes = np.array(
        [
            [1.8, 4.2, 1.6],
            [2.0, 4.6, 1.8],
            [2.5, 10.0, 2.0],
            [1.8, 4.2, 1.6],
            [2.0, 4.4, 1.6],
            [3.0, 3.0, 1.0],
            [2.0, 30.0, 2.4],
            [1.9, 4.0, 1.5],
        ]
    )
    yaws = np.array([0.25, 0.6, -0.1, 0.0, 1.2, 0.4, 0.25, 2.3])
    colours = rng.integers(40, 256, (8, 3)).astype(np.uint8)
    return (
        K_SMALL,
        pose,
        96,
        54,
        texture,
        (-5.0, -20.0),
        0.5,
        palette,
        centres,
        sizes,
        yaws,
        colours,
        30.0,
    )


@pytest.mark.parametrize("w, h", [(1, 1), (7, 5), (13, 2), (3, 31)])
def test_tiny_and_odd_images_match_the_reference(w, h):
    """Every row and column is rendered once at any size (the rows run in a permuted order)."""
    k, pose, _, _, *rest, far = _scene()
    k = np.diag([w / 96, h / 54, 1.0]) @ k
    out = render_view(k, pose, w, h, *rest, max_distance=far)
    ref = _reference(k, pose, w, h, *rest, far)
    np.testing.assert_array_equal(out[0], ref[0])
    np.testing.assert_array_equal(out[2], ref[2])
    np.testing.assert_allclose(out[1], ref[1], rtol=1e-4)


def test_face_shades_and_colours_follow_the_rules():
    assert FACE_SHADES == (1.0, 0.8, 0.6, 0.45)
    base = np.array([255, 101, 3], np.uint8)
    expected = [[255, 101, 3], [204, 81, 2], [153, 61, 2], [115, 45, 1]]
    np.testing.assert_array_equal(shaded_colours(base), np.array(expected, np.uint8))


def test_render_matches_the_numpy_reference():
    args = _scene()
    rgb, depth, ids = render_view(*args[:12], max_distance=args[12])
    ref_rgb, ref_depth, ref_ids = _reference(*args)
    assert rgb.dtype == np.uint8 and depth.dtype == np.float32 and ids.dtype == np.int32
    n = ids.size
    assert (ids == ref_ids).sum() >= 0.999 * n
    assert (rgb == ref_rgb).all(-1).sum() >= 0.999 * n
    close = np.isclose(depth, ref_depth, rtol=1e-4, atol=0.0) | (
        np.isinf(depth) & np.isinf(ref_depth)
    )
    assert close.sum() >= 0.999 * n
    # a real scene: most boxes, ground, sky, occlusion and every face kind appear
    seen = set(np.unique(ids).tolist())
    assert {0, 1, 2, 4, 5, 6, 7} <= seen and 3 not in seen  # box 3 is behind the camera
    assert (ids[:, 0] == 4).any()  # box 4 is cut by the left border
    assert (ids == -1).any() and np.isinf(depth).any() and np.isfinite(depth[ids == -1]).any()
    table = {n_box: shaded_colours(args[11][n_box]) for n_box in seen - {-1}}
    faces = {
        f
        for n_box, tab in table.items()
        for f in range(4)
        if (rgb[ids == n_box] == tab[f]).all(-1).any()
    }
    assert faces == {0, 1, 2, 3}
    assert np.isfinite(depth[ids >= 0]).all() and (depth[ids >= 0] > 0).all()
    # box 6 reaches past max_distance: without the limit more of it shows
    _, _, unlimited = render_view(*args[:12], max_distance=np.inf)
    assert (unlimited == 6).sum() > (ids == 6).sum() + 15


def test_hand_computed_pixels():
    f, w, h, cx, cy = 100.0, 200, 100, 100.0, 50.0
    k = np.array([[f, 0.0, cx], [0.0, f, cy], [0.0, 0.0, 1.0]])
    pose = _pose([0.0, 0.0, 1.5])  # looking along +x from 1.5 m
    # texel (r, c) covers x in [0.5 + c, 1.5 + c), y in [-10.5 + r, -9.5 + r)
    texture = np.ones((20, 30), np.uint8)
    texture[7, 19] = 3  # x in [19.5, 20.5), y in [-3.5, -2.5)
    palette = np.array([[5, 5, 5], [40, 90, 40], [0, 0, 0], [250, 250, 250]], np.uint8)
    centres = np.array([[10.0, 2.0, 1.5]])  # unit cube, near face x = 9.5, right side y = 1.5
    args = (k, pose, w, h, texture, (0.5, -10.5), 1.0, palette, centres, np.ones((1, 3)))
    base = np.array([[200, 100, 50]], np.uint8)
    rgb, depth, ids = render_view(*args, np.zeros(1), base)

    # the near face's centre (9.5, 2, 1.5) is camera point (-2, 0, 9.5): u = 100 - 100 * 2 / 9.5
    u = cx + f * -2.0 / 9.5
    i, j = int(cy), int(math.floor(u))
    assert (i, j) == (50, 78)
    assert ids[i, j] == 0 and depth[i, j] == 9.5
    np.testing.assert_array_equal(rgb[i, j], [160, 80, 40])  # end face: floor(base * 0.8 + 0.5)
    # pixel (50, 84): ray (-0.155, 0.005, 1) meets the side y = 1.5 at depth 1.5 / 0.155
    assert ids[50, 84] == 0 and depth[50, 84] == np.float32(1.5 / 0.155)
    np.testing.assert_array_equal(rgb[50, 84], [120, 60, 30])  # side face: 0.6

    # pixel (57, 115): ray (0.155, 0.075, 1) meets the ground at depth 1.5 / 0.075 = 20, global
    # (20, -3.1): texel (7, 19), class 3; pixel (57, 125) lands at (20, -5.1): class 1
    assert ids[57, 115] == -1 and depth[57, 115] == pytest.approx(20.0, rel=1e-6)
    np.testing.assert_array_equal(rgb[57, 115], palette[3])
    np.testing.assert_array_equal(rgb[57, 125], palette[1])
    # pixel (52, 150): ground at depth 1.5 / 0.025 = 60, x = 60: outside the texture, class 0
    assert depth[52, 150] == pytest.approx(60.0, rel=1e-6)
    np.testing.assert_array_equal(rgb[52, 150], palette[0])

    # row 49 looks up (v = 49.5 < cy): sky; row 50 meets the ground 300 m away: sky at 250 m
    for r in (10, 49, 50):
        assert ids[r, 150] == -1 and depth[r, 150] == np.inf
    d = np.array([1.0, -(150.5 - cx) / f, -(10.5 - cy) / f])  # global ray of pixel (10, 150)
    s = d[2] / np.linalg.norm(d)
    sky = [math.floor(a + (b - a) * s + 0.5) for a, b in zip(SKY_HORIZON, SKY_ZENITH, strict=True)]
    np.testing.assert_array_equal(rgb[10, 150], sky)
    np.testing.assert_array_equal(rgb[50, 150], SKY_HORIZON)
    far_rgb, far_depth, _ = render_view(*args, np.zeros(1), base, max_distance=400.0)
    assert far_depth[50, 150] == pytest.approx(300.0, rel=1e-6)
    np.testing.assert_array_equal(far_rgb[50, 150], palette[0])


@pytest.mark.parametrize("near_first", [True, False])
def test_near_box_hides_the_far_one(near_first):
    k = np.array([[100.0, 0.0, 100.0], [0.0, 100.0, 50.0], [0.0, 0.0, 1.0]])
    pose = _pose([0.0, 0.0, 1.5])
    near = ([8.0, 0.0, 1.5], [1.0, 1.0, 1.0], [200, 0, 0])
    far = ([20.0, 0.3, 1.5], [4.0, 2.0, 3.0], [0, 200, 0])
    boxes = [near, far] if near_first else [far, near]
    i_near = 0 if near_first else 1
    common = (
        k,
        pose,
        200,
        100,
        np.zeros((1, 1), np.uint8),
        (0.0, 0.0),
        1.0,
        np.zeros((1, 3), np.uint8),
    )

    def render(bs):
        return render_view(
            *common,
            np.array([b[0] for b in bs], float),
            np.array([b[1] for b in bs], float),
            np.zeros(len(bs)),
            np.array([b[2] for b in bs], np.uint8),
        )

    _, depth, ids = render(boxes)
    _, near_depth, near_ids = render([near])
    _, _, far_ids = render([far])
    on_near, on_far = near_ids == 0, far_ids == 0
    overlap = on_near & on_far
    assert overlap.sum() > 100 and (on_far & ~on_near).sum() > 100
    assert (ids[overlap] == i_near).all()
    np.testing.assert_array_equal(depth[overlap], near_depth[overlap])
    assert (ids[on_far & ~on_near] == 1 - i_near).all()


def test_output_is_deterministic_and_independent_of_threads():
    args = _scene()
    first = render_view(*args[:12], max_distance=args[12])
    again = render_view(*args[:12], max_distance=args[12])
    threads = numba.get_num_threads()
    try:
        numba.set_num_threads(1)
        single = render_view(*args[:12], max_distance=args[12])
    finally:
        numba.set_num_threads(threads)
    for a, b, c in zip(first, again, single, strict=True):
        assert a.tobytes() == b.tobytes() == c.tobytes()


def _bad(**change):
    args = dict(
        intrinsic=K_SMALL,
        cam_to_world=_pose([0.0, 0.0, 1.5]),
        width=96,
        height=54,
        texture=np.zeros((4, 4), np.uint8),
        tex_origin=(0.0, 0.0),
        tex_res=0.5,
        ground_palette=np.zeros((2, 3), np.uint8),
        centres=np.zeros((1, 3)),
        sizes=np.ones((1, 3)),
        yaws=np.zeros(1),
        colours=np.zeros((1, 3), np.uint8),
    )
    return {**args, **change}


@pytest.mark.parametrize(
    "change, message",
    [
        ({"intrinsic": np.eye(2)}, "intrinsic must have shape"),
        ({"intrinsic": np.full((3, 3), np.nan)}, "intrinsic must be finite"),
        ({"intrinsic": np.diag([1.0, 0.0, 1.0])}, "intrinsic must be invertible"),
        ({"intrinsic": np.ones((3, 3))}, "intrinsic's last row"),
        ({"cam_to_world": 2 * np.eye(4)}, "cam_to_world's last row"),
        ({"cam_to_world": np.diag([2.0, 1.0, 1.0, 1.0])}, "orthonormal"),
        ({"width": 0}, "width must be an integer >= 1"),
        ({"height": 5.0}, "height must be an integer >= 1"),
        ({"texture": np.zeros((4, 4), np.int64)}, "texture must be uint8"),
        ({"texture": np.full((4, 4), 2, np.uint8)}, "texture holds class 2"),
        ({"tex_res": 0.0}, "tex_res must be > 0"),
        ({"ground_palette": np.zeros((2, 4), np.uint8)}, "ground_palette must have shape"),
        ({"centres": np.zeros((2, 3))}, "sizes must have shape"),
        ({"sizes": np.zeros((1, 3))}, "sizes must be > 0"),
        ({"yaws": np.array([np.inf])}, "yaws must be finite"),
        ({"colours": np.zeros((1, 3))}, "colours must be uint8"),
        ({"max_distance": -1.0}, "max_distance must be a number > 0"),
    ],
)
def test_bad_input_raises_value_error(change, message):
    with pytest.raises(ValueError, match=message):
        render_view(**_bad(**change))


def test_no_boxes_and_an_empty_texture():
    rgb, depth, ids = render_view(
        **_bad(
            texture=np.zeros((0, 0), np.uint8),
            centres=np.zeros((0, 3)),
            sizes=np.zeros((0, 3)),
            yaws=np.zeros(0),
            colours=np.zeros((0, 3), np.uint8),
        )
    )
    assert (ids == -1).all() and np.isfinite(depth).any() and np.isinf(depth).any()
