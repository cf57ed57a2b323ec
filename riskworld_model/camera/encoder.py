"""The camera BEV encoder: six surround images -> BEV features on the planning grid.

::

    images (B, N, 3, H, W) uint8
      -> ImageNet normalization -> ResNet (B*N images)     strides 8, 16, 32
      -> LiteFPN                                          stride 16, neck_channels
      -> depth head: D depth logits (softmax) + C context channels per feature pixel
      -> lift_splat (cameras, pixels, depth bins -> grid cells, summed)
      -> BEV conv (3x3, BN, ReLU, 1x1)                    (B, channels, grid.height, grid.width)

H and W must be multiples of 32 (704 x 256, the loaders' usual size, is), so that stride-16
feature pixel (i, j) is exactly image point ((j + 0.5) 16, (i + 0.5) 16).
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from riskprep.errors import InputError
from riskworld_model.camera.backbone import BACKBONES
from riskworld_model.camera.lift import depth_centres, lift_splat
from riskworld_model.grid import Grid

__all__ = ["CameraEncoder", "LiteFPN", "parameter_counts", "IMAGENET_MEAN", "IMAGENET_STD"]

IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)
STRIDE = 16
"""Stride of the feature map the view transform lifts."""


def _conv_bn_relu(c_in: int, c_out: int) -> nn.Sequential:
    return nn.Sequential(
        nn.Conv2d(c_in, c_out, 3, padding=1, bias=False), nn.BatchNorm2d(c_out), nn.ReLU(True)
    )


class LiteFPN(nn.Module):
    """A light FPN neck: 1x1 lateral convolutions of the stride-8, -16, -32 maps to ``channels``,
    top-down nearest upsampling and addition down to stride 8, a 2x2 average pool to stride 16
    (its cells centred on the stride-16 pixel centres) and one 3x3 convolution, BN, ReLU.

    (N, c8, h8, w8), (N, c16, ..), (N, c32, ..) -> (N, channels, h8 / 2, w8 / 2)."""

    def __init__(self, in_channels: tuple[int, int, int], channels: int) -> None:
        super().__init__()
        self.lateral = nn.ModuleList(nn.Conv2d(c, channels, 1) for c in in_channels)
        self.out = _conv_bn_relu(channels, channels)

    def forward(self, features: tuple[Tensor, Tensor, Tensor]) -> Tensor:
        c8, c16, c32 = features
        p = self.lateral[2](c32)
        p = self.lateral[1](c16) + F.interpolate(p, size=c16.shape[-2:], mode="nearest")
        p = self.lateral[0](c8) + F.interpolate(p, size=c8.shape[-2:], mode="nearest")
        return self.out(F.avg_pool2d(p, 2))


class CameraEncoder(nn.Module):
    """Surround camera images -> BEV features (see the module docstring).

    Args:
        backbone: a `BACKBONES` name ("resnet18", "resnet50"); randomly initialized, load
            ImageNet weights with ``load_backbone_weights(encoder.backbone, path)``.
        grid: the BEV grid of the output (planning frame).
        channels: output channels.
        depth_bins: D, depth bins of the view transform.
        depth_range: (near, far) metres, the first and last bin centre (uniform spacing).
        neck_channels: channels of the FPN neck.
        context_channels: C, lifted context channels.
        z_range: planning-frame heights the view transform keeps, metres (the ground is ~1.84 m
            below the LIDAR_TOP origin).
    """

    def __init__(
        self,
        backbone: str,
        grid: Grid,
        channels: int,
        depth_bins: int = 48,
        depth_range: tuple[float, float] = (1.0, 60.0),
        neck_channels: int = 64,
        context_channels: int = 64,
        z_range: tuple[float, float] = (-3.0, 2.0),
    ) -> None:
        super().__init__()
        if backbone not in BACKBONES:
            raise InputError(f"unknown backbone {backbone!r}; choose one of {sorted(BACKBONES)}")
        self.grid = grid
        self.depth_bins = depth_bins
        self.context_channels = context_channels
        self.z_range = (float(z_range[0]), float(z_range[1]))
        self.backbone = BACKBONES[backbone]()
        self.neck = LiteFPN(self.backbone.out_channels, neck_channels)
        self.depth_head = nn.Sequential(
            _conv_bn_relu(neck_channels, neck_channels),
            nn.Conv2d(neck_channels, depth_bins + context_channels, 1),
        )
        self.bev = nn.Sequential(
            _conv_bn_relu(context_channels, context_channels),
            nn.Conv2d(context_channels, channels, 1),
        )
        self.register_buffer("depths", depth_centres(depth_bins, depth_range), persistent=False)
        self.register_buffer("mean", torch.tensor(IMAGENET_MEAN).view(1, 3, 1, 1), persistent=False)
        self.register_buffer("std", torch.tensor(IMAGENET_STD).view(1, 3, 1, 1), persistent=False)

    def image_features(self, images: Tensor) -> tuple[Tensor, Tensor]:
        """Depth probabilities (B, N, D, h, w) float32 and context (B, N, C, h, w) of
        (B, N, 3, H, W) uint8 images, h = H / 16, w = W / 16."""
        B, N = images.shape[:2]
        x = (images.flatten(0, 1).float() / 255.0 - self.mean) / self.std
        head = self.depth_head(self.neck(self.backbone(x)))
        head = head.unflatten(0, (B, N))
        depth = head[:, :, : self.depth_bins].float().softmax(dim=2)
        return depth, head[:, :, self.depth_bins :]

    def forward(self, images: Tensor, intrinsic: Tensor, cam_to_plan: Tensor) -> Tensor:
        """BEV features (B, channels, grid.height, grid.width) float32.

        Args:
            images: (B, N, 3, H, W) uint8, H and W multiples of 32.
            intrinsic: (B, N, 3, 3) pinhole matrices at (W, H).
            cam_to_plan: (B, N, 4, 4) camera (x right, y down, z forward) -> planning frame.
        """
        if images.ndim != 5 or images.shape[2] != 3 or images.dtype != torch.uint8:
            raise InputError(
                f"images must be uint8 (B, N, 3, H, W), got {images.dtype} {tuple(images.shape)}"
            )
        H, W = images.shape[-2:]
        if H % 32 or W % 32:
            raise InputError(f"image height and width must be multiples of 32, got {W}x{H}")
        depth, context = self.image_features(images)
        bev = lift_splat(
            depth, context, intrinsic, cam_to_plan, self.depths, STRIDE, self.grid, self.z_range
        )
        return self.bev(bev).float()


def parameter_counts(encoder: CameraEncoder) -> dict[str, int]:
    """Parameters per part of ``encoder``: backbone, neck, depth_head, bev (they sum to the
    total)."""
    return {
        name: sum(p.numel() for p in getattr(encoder, name).parameters())
        for name in ("backbone", "neck", "depth_head", "bev")
    }
