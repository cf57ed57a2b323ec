"""BEV grid geometry in torch: metres <-> normalized grid coordinates, sampling, the ego footprint.

The torch counterpart of `riskprep.raster.grid` (the Frames section of docs/cache.md). A field
``[..., H, W]`` covers ``x in [x_min, x_max)`` and ``y in [y_min, y_max)`` of the planning frame
(x right, y forward, metres); row 0 is the far-forward edge and cell (i, j) has its centre at
``x = x_min + (j + 0.5) * res_x``, ``y = y_max - (i + 0.5) * res_y``.

``torch.nn.functional.grid_sample`` with ``align_corners=False`` addresses the same cells: the
normalized coordinate u is -1 at the left edge of column 0 and +1 at the right edge of column W-1,
v is -1 at the top edge of row 0 and +1 at the bottom edge of row H-1. Hence

    u = 2 (x - x_min) / (x_max - x_min) - 1,        v = 2 (y_max - y) / (y_max - y_min) - 1,

and a displacement (dx, dy) in metres is (2 dx / (x_max - x_min), -2 dy / (y_max - y_min)) in
normalized units. Every sampler of the model goes through `Grid.normalize`. Sampling is bilinear,
reads zero outside the grid and always runs in float32 (metric coordinates in bfloat16 would be
off by up to a quarter metre).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import Tensor


@dataclass(frozen=True)
class Grid:
    """A BEV grid in the planning frame.

    Attributes:
        x_min: left edge, metres.
        x_max: right edge (exclusive), metres.
        y_min: rear edge, metres.
        y_max: forward edge (exclusive), metres.
        height: H rows (row 0 at y_max).
        width: W columns (column 0 at x_min).
    """

    x_min: float
    x_max: float
    y_min: float
    y_max: float
    height: int
    width: int

    @property
    def res_x(self) -> float:
        """Cell width in metres."""
        return (self.x_max - self.x_min) / self.width

    @property
    def res_y(self) -> float:
        """Cell height in metres."""
        return (self.y_max - self.y_min) / self.height

    def strided(self, stride: int) -> Grid:
        """The same extent with ``stride`` times fewer rows and columns."""
        return Grid(
            self.x_min,
            self.x_max,
            self.y_min,
            self.y_max,
            self.height // stride,
            self.width // stride,
        )

    def normalize(self, xy: Tensor) -> Tensor:
        """Metric points (..., 2) as (x, y) -> grid_sample coordinates (..., 2) as (u, v)."""
        u = 2.0 * (xy[..., 0] - self.x_min) / (self.x_max - self.x_min) - 1.0
        v = 2.0 * (self.y_max - xy[..., 1]) / (self.y_max - self.y_min) - 1.0
        return torch.stack([u, v], dim=-1)

    def normalize_displacement(self, dxy: Tensor) -> Tensor:
        """Metric displacements (..., 2) as (dx, dy) -> normalized displacements (..., 2) as
        (du, dv)."""
        du = 2.0 * dxy[..., 0] / (self.x_max - self.x_min)
        dv = -2.0 * dxy[..., 1] / (self.y_max - self.y_min)
        return torch.stack([du, dv], dim=-1)

    def normalized_centres(self, device: torch.device | None = None) -> Tensor:
        """Cell centres in normalized coordinates, (H, W, 2) float32 as (u, v)."""
        u = (
            2.0 * torch.arange(self.width, device=device, dtype=torch.float32) + 1.0
        ) / self.width - 1.0
        v = (
            2.0 * torch.arange(self.height, device=device, dtype=torch.float32) + 1.0
        ) / self.height - 1.0
        return torch.stack(torch.meshgrid(u, v, indexing="xy"), dim=-1)

    def centres(self, device: torch.device | None = None) -> Tensor:
        """Cell centres in metres, (H, W, 2) float32 as (x, y)."""
        x = (
            self.x_min
            + (torch.arange(self.width, device=device, dtype=torch.float32) + 0.5) * self.res_x
        )
        y = (
            self.y_max
            - (torch.arange(self.height, device=device, dtype=torch.float32) + 0.5) * self.res_y
        )
        return torch.stack(torch.meshgrid(x, y, indexing="xy"), dim=-1)

    def contains(self, xy: Tensor) -> Tensor:
        """Whether metric points (..., 2) lie inside the grid's extent: bool (...)."""
        x, y = xy[..., 0], xy[..., 1]
        return (x >= self.x_min) & (x < self.x_max) & (y >= self.y_min) & (y < self.y_max)


def sample_normalized(x: Tensor, uv: Tensor) -> Tensor:
    """Bilinear samples of fields at normalized points, zero outside, computed in float32.

    Args:
        x: (N, C, H, W) fields.
        uv: (N, H_out, W_out, 2) grid_sample coordinates (u, v).

    Returns:
        (N, C, H_out, W_out) in the dtype of ``x``.
    """
    out = F.grid_sample(
        x.float(), uv.float(), mode="bilinear", padding_mode="zeros", align_corners=False
    )
    return out.to(x.dtype)


def sample_points(x: Tensor, grid: Grid, points: Tensor) -> Tensor:
    """Bilinear samples of per-sample fields at metric points (zero outside the grid).

    Args:
        x: (B, C, H, W) fields on ``grid``.
        grid: the grid of ``x``.
        points: (B, *S, 2) metric points (x, y), any number of point axes S.

    Returns:
        (B, *S, C).
    """
    b, c = x.shape[:2]
    shape = points.shape[1:-1]
    uv = grid.normalize(points.reshape(b, -1, 1, 2))
    return sample_normalized(x, uv)[..., 0].transpose(1, 2).reshape(b, *shape, c)


def resample(x: Tensor, src: Grid, dst: Grid) -> tuple[Tensor, Tensor]:
    """Fields on ``src`` resampled onto ``dst`` by the frame transform (both in the planning frame).

    Each cell centre of ``dst`` is located in ``src`` in metres and sampled bilinearly; identical
    grids give the input back.

    Args:
        x: (B, C, H_src, W_src) fields on ``src``.

    Returns:
        (B, C, H_dst, W_dst) resampled fields (zero outside ``src``) and the coverage mask
        (1, 1, H_dst, W_dst) in the dtype of ``x``: 1 where the ``dst`` cell centre lies inside
        ``src``.
    """
    centres = dst.centres(x.device)
    uv = src.normalize(centres)[None].expand(x.shape[0], -1, -1, -1)
    coverage = src.contains(centres)[None, None].to(x.dtype)
    return sample_normalized(x, uv), coverage


@dataclass(frozen=True)
class Footprint:
    """The ego footprint: a rectangle rotated by the heading, centred ahead of the lidar origin.

    Poses are (x, y, heading) in the planning frame, heading in radians counter-clockwise from +x
    (the yaw convention of ``riskprep.schema.BOX_FEATURES``; straight ahead is pi/2). In the
    footprint frame u runs along the heading and v to its left.

    Attributes:
        length: along the heading, metres (4.084).
        width: across the heading, metres (1.85).
        offset: centre ahead of the lidar origin along the heading, metres (0.5).
    """

    length: float
    width: float
    offset: float

    @property
    def half_diagonal(self) -> float:
        """Distance from the footprint centre to a corner, metres."""
        return math.hypot(self.length / 2, self.width / 2)

    def centres(self, poses: Tensor) -> Tensor:
        """Footprint centres (..., 2) of lidar-origin poses (..., 3)."""
        c, s = torch.cos(poses[..., 2]), torch.sin(poses[..., 2])
        return torch.stack(
            [poses[..., 0] + self.offset * c, poses[..., 1] + self.offset * s], dim=-1
        )

    def lattice(self, poses: Tensor, n_long: int, n_lat: int) -> Tensor:
        """The regular n_long x n_lat lattice of cell centres of the footprint, in metres.

        Point (a, b) sits at ``u = offset + length * ((a + 0.5) / n_long - 0.5)``,
        ``v = width * ((b + 0.5) / n_lat - 0.5)``; points are ordered rear to front, then right
        to left.

        Args:
            poses: (..., 3) lidar-origin poses.

        Returns:
            (..., n_long * n_lat, 2) metric points (x, y).
        """
        u = self.offset + self.length * (
            (torch.arange(n_long, device=poses.device, dtype=torch.float32) + 0.5) / n_long - 0.5
        )
        v = self.width * (
            (torch.arange(n_lat, device=poses.device, dtype=torch.float32) + 0.5) / n_lat - 0.5
        )
        uu, vv = (t.reshape(-1) for t in torch.meshgrid(u, v, indexing="ij"))
        c, s = torch.cos(poses[..., 2:3]).float(), torch.sin(poses[..., 2:3]).float()
        x = poses[..., 0:1].float() + uu * c - vv * s
        y = poses[..., 1:2].float() + uu * s + vv * c
        return torch.stack([x, y], dim=-1)

    def contains(self, points: Tensor, poses: Tensor) -> Tensor:
        """Whether metric points (..., P, 2) lie inside the footprints of poses (..., 3): bool
        (..., P)."""
        centre = self.centres(poses)[..., None, :]
        c, s = torch.cos(poses[..., 2:3]), torch.sin(poses[..., 2:3])
        d = points - centre
        u = d[..., 0] * c + d[..., 1] * s
        v = -d[..., 0] * s + d[..., 1] * c
        return (u.abs() <= self.length / 2) & (v.abs() <= self.width / 2)


def query_patch(centres: Tensor, size: int, spacing: float) -> Tensor:
    """Square patches of points aligned with the current ego frame (axes x, y), centred on points.

    The points of a patch are ordered as a raster (first row forward, columns left to right), so
    ``(..., size * size)`` reshapes to a ``(size, size)`` picture with forward up.

    Args:
        centres: (..., 2) metric patch centres.
        size: points per side (odd).
        spacing: metres between neighbouring points.

    Returns:
        (..., size * size, 2) metric points.
    """
    offsets = (
        torch.arange(size, device=centres.device, dtype=torch.float32) - (size - 1) / 2
    ) * spacing
    dx, dy = torch.meshgrid(offsets, offsets.flip(0), indexing="xy")
    delta = torch.stack([dx.reshape(-1), dy.reshape(-1)], dim=-1)
    return centres[..., None, :].float() + delta
