"""Small building blocks shared by the modules: convolution blocks, a residual mixer block, an MLP,
and the fixed input scaling of states and poses."""

from __future__ import annotations

import math

import torch
from torch import Tensor, nn


def group_norm(channels: int) -> nn.GroupNorm:
    """GroupNorm with up to 8 groups (batch-size independent, no running statistics)."""
    return nn.GroupNorm(math.gcd(8, channels), channels)


class ConvBlock(nn.Sequential):
    """3x3 convolution, GroupNorm, GELU: (N, c_in, H, W) -> (N, c_out, H / stride, W / stride)."""

    def __init__(self, c_in: int, c_out: int, stride: int = 1) -> None:
        super().__init__(
            nn.Conv2d(c_in, c_out, 3, stride=stride, padding=1, bias=False),
            group_norm(c_out),
            nn.GELU(),
        )


class ResidualBlock(nn.Module):
    """ConvNeXt-style residual block: depthwise 7x7, norm, pointwise MLP; (N, C, H, W) -> same."""

    def __init__(self, channels: int, expansion: int = 2) -> None:
        super().__init__()
        self.spatial = nn.Conv2d(channels, channels, 7, padding=3, groups=channels)
        self.norm = group_norm(channels)
        self.mlp = nn.Sequential(
            nn.Conv2d(channels, expansion * channels, 1),
            nn.GELU(),
            nn.Conv2d(expansion * channels, channels, 1),
        )

    def forward(self, x: Tensor) -> Tensor:
        return x + self.mlp(self.norm(self.spatial(_depthwise_layout(x)))).contiguous()


def _depthwise_layout(x: Tensor) -> Tensor:
    """The memory layout of a depthwise convolution's input: channels-last in CPU float32, where
    the backward in the default layout is ~25x the forward (3x faster channels-last: the largest
    single cost of a tiny model's training step); the default layout under CPU bf16 autocast
    (channels-last is ~3x slower there) and on other devices."""
    if x.device.type == "cpu" and not torch.is_autocast_enabled("cpu"):
        return x.contiguous(memory_format=torch.channels_last)
    return x


def mlp(d_in: int, d_hidden: int, d_out: int) -> nn.Sequential:
    """Linear, GELU, Linear over the last axis."""
    return nn.Sequential(nn.Linear(d_in, d_hidden), nn.GELU(), nn.Linear(d_hidden, d_out))


STATE_SCALE = {
    "x": 1 / 32,
    "y": 1 / 32,
    "vx": 1 / 10,
    "vy": 1 / 10,
    "length": 1 / 5,
    "width": 1 / 5,
}
"""Fixed input scaling of state features to O(1): positions per 32 m, speeds per 10 m/s, sizes per
5 m; headings (cos, sin) and one-hot groups stay as they are."""


def state_scale(names: tuple[str, ...]) -> Tensor:
    """Per-feature input scale (F,) for features named as in ``riskprep.schema`` (1 where
    unlisted)."""
    return torch.tensor([STATE_SCALE.get(n, 1.0) for n in names])


def pose_features(poses: Tensor) -> Tensor:
    """Candidate poses (..., 3) as (x, y, heading) -> scaled features (..., 4): x, y, cos, sin."""
    xy = poses[..., :2] * STATE_SCALE["x"]
    return torch.cat([xy, torch.cos(poses[..., 2:3]), torch.sin(poses[..., 2:3])], dim=-1)
