"""The lift-splat view transform (Philion & Fidler, ECCV 2020): image features -> BEV cells.

Each feature pixel (i, j) of a stride-``s`` map is the image point
``(u, v) = ((j + 0.5) s, (i + 0.5) s)`` (the continuous pixel convention of
`riskprep.images`: pixel centres at +0.5). Lifted to depth bin d it is the camera-frame point
``p_cam = depths[d] * K^-1 [u, v, 1]`` (camera x right, y down, z forward, so ``depths`` are
metres along the optical axis), in the planning frame ``p_plan = cam_to_plan @ [p_cam, 1]``, and
it falls into the cell ``col = floor((x - x_min) / res_x)``, ``row = floor((y_max - y) / res_y)``
of the BEV `Grid`. Splatting sums ``depth[d] * context`` of every camera, pixel and depth bin
into its cell; points outside the grid or the kept z range are dropped, and so are points of a
camera whose transform is NaN (a missing image).

The geometry always runs in float32 (metric coordinates in bfloat16 would be off by decimetres),
and so does the pooled sum. There is no python loop over points: the kept points are gathered and
summed with ``index_add_`` (deterministic on CUDA under ``torch.use_deterministic_algorithms``),
differentiable w.r.t. ``depth`` and ``context``.
"""

from __future__ import annotations

import torch
from torch import Tensor

from riskprep.errors import InputError
from riskworld_model.grid import Grid

__all__ = ["depth_centres", "frustum_points", "lift_splat"]


def depth_centres(bins: int, depth_range: tuple[float, float] = (1.0, 60.0), device=None) -> Tensor:
    """``bins`` depth-bin centres (D,) float32 uniformly spaced over ``depth_range`` (metres,
    both ends included)."""
    lo, hi = (float(v) for v in depth_range)
    if bins < 1 or not 0.0 < lo <= hi or (bins > 1 and lo == hi):
        raise InputError(f"need bins >= 1 and 0 < near < far, got {bins} bins over {depth_range}")
    return torch.linspace(lo, hi, bins, device=device, dtype=torch.float32)


def frustum_points(
    intrinsic: Tensor, cam_to_plan: Tensor, depths: Tensor, stride: int, height: int, width: int
) -> Tensor:
    """Planning-frame points of every camera, depth bin and feature pixel.

    Args:
        intrinsic: (B, N, 3, 3) pinhole matrices at the image size the features come from.
        cam_to_plan: (B, N, 4, 4) camera -> planning frame.
        depths: (D,) metres along the camera z axis.
        stride: the feature map's stride in image pixels.
        height, width: the feature map's size h, w.

    Returns:
        (B, N, D, h, w, 3) float32 points (x, y, z).
    """
    dev = intrinsic.device
    with torch.autocast(device_type=dev.type, enabled=False):
        v = (torch.arange(height, device=dev, dtype=torch.float32) + 0.5) * stride
        u = (torch.arange(width, device=dev, dtype=torch.float32) + 0.5) * stride
        vv, uu = torch.meshgrid(v, u, indexing="ij")
        pixels = torch.stack([uu, vv, torch.ones_like(uu)], dim=-1)  # (h, w, 3)
        rays = torch.einsum("bnij,hwj->bnhwi", torch.linalg.inv(intrinsic.float()), pixels)
        rays = torch.einsum("bnij,bnhwj->bnhwi", cam_to_plan[..., :3, :3].float(), rays)
        origin = cam_to_plan[..., None, None, None, :3, 3].float()  # (B, N, 1, 1, 1, 3)
        return depths.float()[:, None, None, None] * rays[:, :, None] + origin


def lift_splat(
    depth: Tensor,
    context: Tensor,
    intrinsic: Tensor,
    cam_to_plan: Tensor,
    depths: Tensor,
    stride: int,
    grid: Grid,
    z_range: tuple[float, float] = (-3.0, 2.0),
) -> Tensor:
    """Sum-pool lifted image features into the BEV grid (see the module docstring).

    Args:
        depth: (B, N, D, h, w) depth probabilities (or any weights) per camera and pixel.
        context: (B, N, C, h, w) context features.
        intrinsic: (B, N, 3, 3) at the loaded image size.
        cam_to_plan: (B, N, 4, 4) camera -> planning frame.
        depths: (D,) bin depths, metres along the camera z axis.
        stride: feature pixel (i, j) is image point ((j + 0.5) stride, (i + 0.5) stride).
        grid: the BEV grid.
        z_range: planning-frame heights kept, ``z_min <= z < z_max`` metres.

    Returns:
        (B, C, grid.height, grid.width) float32: per cell, the sum over cameras, pixels and depth
        bins of ``depth * context`` of the points landing in it.
    """
    if depth.ndim != 5 or context.ndim != 5:
        raise InputError(
            f"depth and context must be (B, N, D, h, w) and (B, N, C, h, w), got "
            f"{tuple(depth.shape)} and {tuple(context.shape)}"
        )
    B, N, D, h, w = depth.shape
    C = context.shape[2]
    if context.shape[:2] != (B, N) or context.shape[3:] != (h, w):
        raise InputError(f"context {tuple(context.shape)} does not fit depth {tuple(depth.shape)}")
    if depths.shape != (D,):
        raise InputError(f"depths must be ({D},) like depth's bin axis, got {tuple(depths.shape)}")
    if intrinsic.shape != (B, N, 3, 3) or cam_to_plan.shape != (B, N, 4, 4):
        raise InputError(
            f"intrinsic and cam_to_plan must be ({B}, {N}, 3, 3) and ({B}, {N}, 4, 4), got "
            f"{tuple(intrinsic.shape)} and {tuple(cam_to_plan.shape)}"
        )
    H, W = grid.height, grid.width
    with torch.autocast(device_type=depth.device.type, enabled=False):
        with torch.no_grad():  # the geometry: no gradient, the cells are integers
            points = frustum_points(intrinsic, cam_to_plan, depths, stride, h, w)
            x, y, z = points.unbind(-1)
            col = torch.floor((x - grid.x_min) / grid.res_x)
            row = torch.floor((grid.y_max - y) / grid.res_y)
            valid = (col >= 0) & (col < W) & (row >= 0) & (row < H)
            valid &= (z >= z_range[0]) & (z < z_range[1])  # NaN compares False: dropped
            keep = valid.reshape(-1).nonzero().squeeze(1)  # flat (B, N, D, h, w) indices
            batch = keep // (N * D * h * w)
            cell = batch * (H * W) + row.reshape(-1)[keep].long() * W + col.reshape(-1)[keep].long()
            # the (B * N * h * w) feature pixel of each kept point
            pixel = (keep // (D * h * w)) * (h * w) + keep % (h * w)
        features = context.float().permute(0, 1, 3, 4, 2).reshape(B * N * h * w, C)
        values = depth.float().reshape(-1)[keep, None] * features[pixel]
        out = values.new_zeros(B * H * W, C).index_add_(0, cell, values)
    return out.view(B, H, W, C).permute(0, 3, 1, 2).contiguous()
