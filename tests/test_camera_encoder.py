"""The camera BEV encoder: the torchvision-compatible ResNet, lift-splat against a numpy loop
reference and the real nuScenes rig, and the encoder end to end."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from pyquaternion import Quaternion

from riskprep.cameras import CAMERAS
from riskprep.errors import CheckpointError
from riskprep.images import adjust_intrinsic, fit_geometry
from riskprep.synthetic.cameras import NATIVE_SIZE, RIG
from riskworld_model.camera import (
    BACKBONES,
    CameraEncoder,
    lift_splat,
    load_backbone_weights,
    parameter_counts,
)
from riskworld_model.grid import Grid

LIDAR_TO_EGO = ((0.943713, 0.0, 1.84023), (0.7077955, -0.0064922, 0.0106462, -0.7063073))
"""LIDAR_TOP calibration of the rig's log: translation, rotation [w, x, y, z] lidar -> ego."""


def _transform(translation, rotation) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = Quaternion(np.asarray(rotation) / np.linalg.norm(rotation)).rotation_matrix
    T[:3, 3] = translation
    return T


def rig(size: tuple[int, int]) -> tuple[np.ndarray, np.ndarray]:
    """The real nuScenes rig at image size (W, H) after the loaders' resize and crop: intrinsics
    (6, 3, 3) and cam_to_plan (6, 4, 4) float64, in `CAMERAS` order."""
    lidar_inv = np.linalg.inv(_transform(*LIDAR_TO_EGO))
    g = fit_geometry(NATIVE_SIZE, size)
    K, T = [], []
    for channel in CAMERAS:
        t, q, (f, cx, cy) = RIG[channel]
        K.append(adjust_intrinsic(np.array([[f, 0, cx], [0, f, cy], [0, 0, 1.0]]), g))
        T.append(lidar_inv @ _transform(t, q))
    return np.stack(K), np.stack(T)


# --- backbone ----------------------------------------------------------------------------------


@pytest.mark.parametrize(("name", "count"), [("resnet18", 11_176_512), ("resnet50", 23_508_032)])
def test_backbone_parameter_counts_are_torchvisions_without_fc(name, count):
    net = BACKBONES[name]()
    assert sum(p.numel() for p in net.parameters()) == count
    keys = net.state_dict().keys()
    assert {"conv1.weight", "bn1.running_mean", "layer1.0.conv1.weight"} <= keys
    assert "layer4.0.downsample.1.weight" in keys and not any(k.startswith("fc.") for k in keys)
    if name == "resnet50":
        assert "layer3.5.bn3.num_batches_tracked" in keys


def test_backbone_strides_and_shapes():
    torch.manual_seed(0)
    net = BACKBONES["resnet18"]().eval()
    with torch.no_grad():
        c8, c16, c32 = net(torch.randn(1, 3, 128, 352))
    assert c8.shape == (1, 128, 16, 44)
    assert c16.shape == (1, 256, 8, 22)
    assert c32.shape == (1, 512, 4, 11)
    assert BACKBONES["resnet50"]().out_channels == (512, 1024, 2048)


@pytest.mark.slow
def test_load_backbone_weights(tmp_path):
    torch.manual_seed(0)
    src = BACKBONES["resnet18"]()
    with torch.no_grad():
        for p in src.parameters():
            p.normal_()
    state = dict(src.state_dict())
    state["fc.weight"] = torch.zeros(1000, 512)
    state["fc.bias"] = torch.zeros(1000)
    path = tmp_path / "resnet18.pth"
    torch.save(state, path)
    dst = BACKBONES["resnet18"]()
    load_backbone_weights(dst, path)
    for k, v in src.state_dict().items():
        assert torch.equal(dst.state_dict()[k], v), k

    # old torchvision files have no num_batches_tracked
    old = {k: v for k, v in state.items() if not k.endswith("num_batches_tracked")}
    torch.save(old, tmp_path / "old.pth")
    load_backbone_weights(BACKBONES["resnet18"](), tmp_path / "old.pth")

    del state["layer2.1.conv2.weight"]
    torch.save(state, tmp_path / "missing.pth")
    with pytest.raises(CheckpointError, match=r"missing\.pth.*'layer2\.1\.conv2\.weight'"):
        load_backbone_weights(dst, tmp_path / "missing.pth")

    with pytest.raises(CheckpointError, match=r"bad\.pth.*unexpected key 'layer3\.0\.conv1\.w'"):
        torch.save({**old, "layer3.0.conv1.w": torch.zeros(1)}, tmp_path / "bad.pth")
        load_backbone_weights(dst, tmp_path / "bad.pth")

    with pytest.raises(
        CheckpointError, match=r"k7\.pth.*'conv1\.weight' has shape \(64, 3, 5, 5\)"
    ):
        torch.save({**old, "conv1.weight": torch.zeros(64, 3, 5, 5)}, tmp_path / "k7.pth")
        load_backbone_weights(dst, tmp_path / "k7.pth")

    with pytest.raises(CheckpointError, match=r"r50\.pth.*unexpected key 'layer1\.0\.conv3"):
        torch.save(BACKBONES["resnet50"]().state_dict(), tmp_path / "r50.pth")
        load_backbone_weights(dst, tmp_path / "r50.pth")

    (tmp_path / "junk.pth").write_bytes(b"not a torch file")
    with pytest.raises(CheckpointError, match=r"junk\.pth"):
        load_backbone_weights(dst, tmp_path / "junk.pth")
    with pytest.raises(FileNotFoundError):
        load_backbone_weights(dst, tmp_path / "absent.pth")


# --- lift_splat against a numpy loop reference -------------------------------------------------


def reference(depth, context, K, T, depths, stride, grid, z_range):
    """lift_splat by loops over every point, float64: the output (B, C, H, W) and the in-range
    mask (B, N, D, h, w) and the points' fractional cell coordinates (for boundary margins)."""
    B, N, D, h, w = depth.shape
    C = context.shape[2]
    out = np.zeros((B, C, grid.height, grid.width))
    inside = np.zeros(depth.shape, bool)
    frac = []
    for b in range(B):
        for n in range(N):
            k_inv = np.linalg.inv(K[b, n])
            for d in range(D):
                for i in range(h):
                    for j in range(w):
                        p = (
                            depths[d]
                            * k_inv
                            @ np.array([(j + 0.5) * stride, (i + 0.5) * stride, 1])
                        )
                        x, y, z = (T[b, n] @ np.r_[p, 1.0])[:3]
                        cx = (x - grid.x_min) / grid.res_x
                        cy = (grid.y_max - y) / grid.res_y
                        frac += [cx, cy]
                        col, row = int(np.floor(cx)), int(np.floor(cy))
                        ok = 0 <= col < grid.width and 0 <= row < grid.height
                        if ok and z_range[0] <= z < z_range[1]:
                            inside[b, n, d, i, j] = True
                            out[b, :, row, col] += depth[b, n, d, i, j] * context[b, n, :, i, j]
    return out, inside, np.asarray(frac)


# camera frame (x right, y down, z forward) -> planning frame (x right, y forward, z up)
FORWARD = np.array([[1.0, 0, 0], [0, 0, 1], [0, -1, 0]])
HAND_K = np.array([[10.0, 0, 20], [0, 10, 10], [0, 0, 1]])
HAND_GRID = Grid(0.0, 16.0, 0.0, 16.0, 8, 8)  # 2 m cells


def _camera(t) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = FORWARD
    T[:3, 3] = t
    return T


def _lift(depth, context, K, T, depths, stride=8, grid=HAND_GRID, z_range=(-3.0, 2.0), **kw):
    return lift_splat(
        torch.as_tensor(depth, dtype=torch.float32, **kw),
        torch.as_tensor(context, dtype=torch.float32, **kw),
        torch.as_tensor(K, dtype=torch.float32),
        torch.as_tensor(T, dtype=torch.float32),
        torch.as_tensor(depths, dtype=torch.float32),
        stride,
        grid,
        z_range,
    )


def test_a_single_feature_lands_in_the_hand_computed_cell():
    """Pixel (1, 3) of a stride-8 map is image point (28, 12); at 10 m it is camera point
    10 * ((28 - 20) / 10, (12 - 10) / 10, 1) = (8, 2, 10), planning point (8, 10, -2) + (1, 3, 0.5)
    = (9, 13, -1.5): column floor(9 / 2) = 4, row floor((16 - 13) / 2) = 1."""
    depth = np.zeros((1, 1, 2, 2, 4))
    depth[0, 0, 1, 1, 3] = 0.75
    context = np.zeros((1, 1, 2, 2, 4))
    context[0, 0, :, 1, 3] = (3.0, -2.0)
    K, T = HAND_K[None, None], _camera((1.0, 3.0, 0.5))[None, None]
    out = _lift(depth, context, K, T, (5.0, 10.0))
    assert out.shape == (1, 2, 8, 8) and out.dtype == torch.float32
    expected = torch.zeros(1, 2, 8, 8)
    expected[0, :, 1, 4] = torch.tensor([2.25, -1.5])
    assert torch.equal(out, expected)
    ref, _, _ = reference(depth, context, K, T, np.array([5.0, 10.0]), 8, HAND_GRID, (-3.0, 2.0))
    np.testing.assert_array_equal(ref, expected.numpy())


def test_b_features_in_one_cell_add_up():
    """Camera 0's pixel (1, 3) at 10 m and at 10.5 m ((9.4, 13.5, -1.6)) and camera 1's (moved
    by (0.5, 0.2)) at 10 m, (9.5, 13.2, -1.5): all in cell (1, 4)."""
    depth = np.zeros((1, 2, 2, 2, 4))
    depth[0, 0, :, 1, 3] = (0.75, 0.25)
    depth[0, 1, 0, 1, 3] = 0.5
    context = np.zeros((1, 2, 2, 2, 4))
    context[0, 0, :, 1, 3] = (3.0, -2.0)
    context[0, 1, :, 1, 3] = (1.0, 4.0)
    K = np.stack([HAND_K, HAND_K])[None]
    T = np.stack([_camera((1.0, 3.0, 0.5)), _camera((1.5, 3.2, 0.5))])[None]
    out = _lift(depth, context, K, T, (10.0, 10.5))
    expected = torch.zeros(1, 2, 8, 8)
    expected[0, :, 1, 4] = torch.tensor([3.0 + 0.5, -2.0 + 2.0])
    torch.testing.assert_close(out, expected, rtol=0, atol=1e-6)


def _random_case(seed: int = 0):
    rng = np.random.default_rng(seed)
    B, N, D, h, w, C, stride = 2, 2, 4, 3, 5, 3, 2
    grid = Grid(-4.0, 4.0, -1.0, 9.0, 5, 4)  # 2 m x 2 m cells
    depth = rng.random((B, N, D, h, w))
    context = rng.normal(size=(B, N, C, h, w))
    K = np.zeros((B, N, 3, 3))
    T = np.zeros((B, N, 4, 4))
    for b in range(B):
        for n in range(N):
            f = rng.uniform(3.0, 6.0)
            K[b, n] = [[f, 0, rng.uniform(4, 6)], [0, f * rng.uniform(0.9, 1.1), 3], [0, 0, 1]]
            yaw, pitch = rng.uniform(-0.6, 0.6), rng.uniform(-0.2, 0.2)
            c, s, cp, sp = np.cos(yaw), np.sin(yaw), np.cos(pitch), np.sin(pitch)
            turn = np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]]) @ np.array(
                [[1, 0, 0], [0, cp, -sp], [0, sp, cp]]
            )
            T[b, n] = np.eye(4)
            T[b, n, :3, :3] = turn @ FORWARD
            T[b, n, :3, 3] = rng.uniform(-1, 1, 3) + (0, 0, 0.5)
    depths = np.array([1.5, 3.7, 6.2, 9.9])
    return depth, context, K, T, depths, stride, grid


def test_c_random_inputs_equal_the_numpy_loop_reference():
    depth, context, K, T, depths, stride, grid = _random_case()
    ref, inside, frac = reference(depth, context, K, T, depths, stride, grid, (-1.0, 1.5))
    # a fixed case with no point near a cell boundary (float32 vs float64 would disagree there)
    assert np.abs(frac - np.round(frac)).min() > 1e-4
    assert 0.2 < inside.mean() < 0.9  # some in, some dropped
    out = _lift(depth, context, K, T, depths, stride, grid, (-1.0, 1.5))
    np.testing.assert_allclose(out.numpy(), ref, rtol=0, atol=1e-5)
    assert (np.abs(ref) > 0).sum() >= 10


def test_d_points_outside_the_grid_or_z_range_are_dropped():
    depth, context, K, T, depths, stride, grid = _random_case(1)
    z_range = (-1.0, 1.5)
    ones = np.ones_like(context[:, :, :1])
    _, inside, frac = reference(depth, ones, K, T, depths, stride, grid, z_range)
    assert np.abs(frac - np.round(frac)).min() > 1e-4
    assert 0 < inside.sum() < inside.size
    out = _lift(depth, ones, K, T, depths, stride, grid, z_range)
    np.testing.assert_allclose(out.sum().item(), depth[inside].sum(), rtol=1e-6)
    # a camera without a transform (NaN: a missing image) contributes nothing
    T[1, 0] = np.nan
    out = _lift(depth, ones, K, T, depths, stride, grid, z_range)
    inside[1, 0] = False
    np.testing.assert_allclose(out.sum().item(), depth[inside].sum(), rtol=1e-6)
    # the hand-built camera: (0, 3) at 10 m is z = 6.5 (above), (1, 3) at 20 m is x = 17 (right
    # of the grid), (1, 3) at 10 m is in
    one = np.zeros((1, 1, 2, 2, 4))
    one[0, 0, 0, :, 3] = 1.0
    one[0, 0, 1, 1, 3] = 1.0
    K1, T1 = HAND_K[None, None], _camera((1.0, 3.0, 0.5))[None, None]
    out = _lift(one, np.ones((1, 1, 1, 2, 4)), K1, T1, (10.0, 20.0))
    assert out.sum() == 1.0 and out[0, 0, 1, 4] == 1.0


def test_e_gradients_flow_to_depth_and_context():
    depth = torch.zeros(1, 1, 2, 2, 4, requires_grad=True)
    context = torch.zeros(1, 1, 2, 2, 4)
    context[0, 0, :, 1, 3] = torch.tensor([3.0, -2.0])
    context.requires_grad_(True)
    with torch.no_grad():
        depth[0, 0, 1, 1, 3] = 0.75
        depth[0, 0, 1, 0, 3] = 0.5  # z = 6.5: dropped
    K = torch.tensor(HAND_K, dtype=torch.float32)[None, None]
    T = torch.tensor(_camera((1.0, 3.0, 0.5)), dtype=torch.float32)[None, None]
    out = lift_splat(depth, context, K, T, torch.tensor([5.0, 10.0]), 8, HAND_GRID)
    weight = torch.zeros_like(out)
    weight[0, :, 1, 4] = torch.tensor([1.0, 2.0])
    (out * weight).sum().backward()
    assert depth.grad[0, 0, 1, 1, 3] == 3.0 * 1.0 - 2.0 * 2.0
    assert depth.grad[0, 0, 1, 0, 3] == 0.0
    torch.testing.assert_close(context.grad[0, 0, :, 1, 3], torch.tensor([0.75, 1.5]))
    assert context.grad[0, 0, :, 0, 3].abs().sum() == 0


def test_geometry_is_float32_under_autocast():
    """bfloat16 inputs under CPU autocast: the sum is the float32 sum of the bfloat16 values."""
    depth, context, K, T, depths, stride, grid = _random_case()
    d16 = torch.tensor(depth).bfloat16()
    c16 = torch.tensor(context).bfloat16()
    args = (torch.tensor(K).float(), torch.tensor(T).float(), torch.tensor(depths).float())
    with torch.autocast("cpu", dtype=torch.bfloat16):
        out = lift_splat(d16, c16, *args, stride, grid, (-1.0, 1.5))
    assert out.dtype == torch.float32
    expected = lift_splat(d16.float(), c16.float(), *args, stride, grid, (-1.0, 1.5))
    torch.testing.assert_close(out, expected, rtol=0, atol=1e-6)


# --- the real nuScenes rig ---------------------------------------------------------------------


def test_real_rig_points_land_in_their_cells():
    """For each camera: a point 10 m out along the camera's heading, on the ground (z = -1.84),
    at the centre of its 1 m cell, projected by hand into the 704 x 256 image; lifted from the
    stride-16 feature pixel it falls in with a one-hot depth at its camera-z depth, it lands in
    its own cell (the feature pixel centre is at most 11 px off: < 0.35 m at 10 m)."""
    size, stride = (704, 256), 16
    grid = Grid(-32.0, 32.0, -32.0, 32.0, 64, 64)
    K, T = rig(size)
    h, w = size[1] // stride, size[0] // stride
    n = len(CAMERAS)
    depth = np.zeros((1, n, n, h, w))
    context = np.zeros((1, n, n, h, w))
    depths, cells = [], []
    for c, channel in enumerate(CAMERAS):
        heading = T[c, :2, 2] / np.linalg.norm(T[c, :2, 2])
        x, y = T[c, :2, 3] + 10.0 * heading
        col, row = int(np.floor(x - grid.x_min)), int(np.floor(grid.y_max - y))
        point = np.array([grid.x_min + col + 0.5, grid.y_max - row - 0.5, -1.84, 1.0])
        p_cam = (np.linalg.inv(T[c]) @ point)[:3]
        u, v, _ = K[c] @ p_cam / p_cam[2]
        assert 0 <= u < size[0] and 0 <= v < size[1], channel
        i, j = int(v // stride), int(u // stride)
        depth[0, c, c, i, j] = 1.0
        context[0, c, c, i, j] = 1.0
        depths.append(p_cam[2])
        cells.append((row, col))
    front, back = cells[CAMERAS.index("CAM_FRONT")], cells[CAMERAS.index("CAM_BACK")]
    assert front[0] < 32 - 9 and back[0] > 32 + 8  # forward is +y (row 0 at the front)
    out = _lift(depth, context, K[None], T[None], depths, stride, grid)
    for c, channel in enumerate(CAMERAS):
        assert out[0, c].sum() == 1.0, channel
        hit = divmod(int(out[0, c].argmax()), grid.width)
        assert hit == cells[c], (channel, hit, cells[c])


# --- the encoder -------------------------------------------------------------------------------


def _inputs(size=(352, 128), batch=1, seed=0):
    K, T = rig(size)
    g = torch.Generator().manual_seed(seed)
    images = torch.randint(0, 256, (batch, 6, 3, size[1], size[0]), dtype=torch.uint8, generator=g)
    K = torch.tensor(K, dtype=torch.float32)[None].expand(batch, -1, -1, -1)
    T = torch.tensor(T, dtype=torch.float32)[None].expand(batch, -1, -1, -1)
    return images, K, T


GRID = Grid(-32.0, 32.0, -32.0, 32.0, 32, 32)  # 2 m cells


@pytest.mark.slow
def test_encoder_forward_shape_and_counts():
    torch.manual_seed(0)
    enc = CameraEncoder("resnet18", GRID, channels=16, depth_bins=24).eval()
    images, K, T = _inputs()
    with torch.no_grad():
        out = enc(images, K, T)
        depth, context = enc.image_features(images)
    assert out.shape == (1, 16, 32, 32) and out.dtype == torch.float32
    assert torch.isfinite(out).all()
    assert depth.shape == (1, 6, 24, 8, 22) and context.shape == (1, 6, 64, 8, 22)
    torch.testing.assert_close(depth.sum(2), torch.ones(1, 6, 8, 22))
    counts = parameter_counts(enc)
    assert counts["backbone"] == 11_176_512
    assert sum(counts.values()) == sum(p.numel() for p in enc.parameters())
    with torch.no_grad(), torch.autocast("cpu", dtype=torch.bfloat16):
        low = enc(images, K, T)
    assert low.dtype == torch.float32 and torch.isfinite(low).all()
    with pytest.raises(ValueError, match="multiples of 32"):
        enc(images[..., :120, :], K, T)


@pytest.mark.slow
def test_encoder_trains():
    torch.manual_seed(0)
    enc = CameraEncoder("resnet18", GRID, channels=8, depth_bins=16, context_channels=16)
    images, K, T = _inputs(size=(192, 64), batch=2)
    target = torch.randn(2, 8, 32, 32, generator=torch.Generator().manual_seed(1))
    opt = torch.optim.Adam(enc.parameters(), lr=1e-3)
    losses = []
    for _ in range(6):
        loss = torch.nn.functional.mse_loss(enc(images, K, T), target)
        opt.zero_grad()
        loss.backward()
        opt.step()
        losses.append(loss.item())
    assert all(np.isfinite(losses))
    assert losses[-1] < 0.9 * losses[0], losses
