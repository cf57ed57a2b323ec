"""The one warp convention and the metric grid helpers of riskworld_model.grid / evolution."""

from __future__ import annotations

import math

import pytest
import torch

from riskworld_model.evolution import backward_warp
from riskworld_model.grid import Footprint, Grid, query_patch, sample_points

RISK = Grid(-32.0, 32.0, -24.0, 40.0, 128, 128)  # the paper's risk grid, 0.5 m
ODD = Grid(-5.0, 5.0, -4.0, 8.0, 8, 20)  # non-square cells: 0.5 m across, 1.5 m along y


def test_metres_to_normalized_hand_values():
    pts = torch.tensor([[-32.0, 40.0], [32.0, -24.0], [0.0, 8.0], [-31.75, 39.75], [16.0, 24.0]])
    expected = torch.tensor(
        [[-1.0, -1.0], [1.0, 1.0], [0.0, 0.0], [-1 + 1 / 128, -1 + 1 / 128], [0.5, -0.5]]
    )
    torch.testing.assert_close(RISK.normalize(pts), expected, rtol=0, atol=1e-7)
    # a displacement of one cell: +x is +1/64 in u, +y (forward) is -1/64 in v (rows run rearward)
    torch.testing.assert_close(
        RISK.normalize_displacement(torch.tensor([0.5, 0.5])), torch.tensor([1 / 64, -1 / 64])
    )
    torch.testing.assert_close(
        ODD.normalize_displacement(torch.tensor([0.5, 1.5])), torch.tensor([0.1, -0.25])
    )


def test_normalized_centres_are_the_metric_centres():
    centres = ODD.centres()
    assert centres[0, 0].tolist() == [-4.75, 7.25]  # row 0 is the far-forward edge
    assert centres[-1, -1].tolist() == [4.75, -3.25]
    torch.testing.assert_close(ODD.normalize(centres), ODD.normalized_centres(), rtol=0, atol=1e-6)


@pytest.mark.parametrize("grid", [RISK, ODD])
def test_zero_flow_is_identity(grid):
    x = torch.rand(2, 3, grid.height, grid.width, generator=torch.Generator().manual_seed(0))
    out = backward_warp(x, torch.zeros(2, 2, grid.height, grid.width), grid)
    torch.testing.assert_close(out, x, rtol=0, atol=1e-6)


def _impulse(grid: Grid, i: int, j: int) -> torch.Tensor:
    x = torch.zeros(1, 1, grid.height, grid.width)
    x[0, 0, i, j] = 1.0
    return x


def _flow(grid: Grid, dx: float, dy: float) -> torch.Tensor:
    return torch.tensor([dx, dy]).view(1, 2, 1, 1).expand(1, 2, grid.height, grid.width)


@pytest.mark.parametrize(
    ("cells_x", "cells_y", "di", "dj"),
    [(1, 0, 0, 1), (-1, 0, 0, -1), (0, 1, -1, 0), (0, -1, 1, 0), (1, 1, -1, 1)],
)
@pytest.mark.parametrize("grid", [RISK, ODD])
def test_one_cell_flow_moves_content_one_cell(grid, cells_x, cells_y, di, dj):
    """F = (res_x, 0) moves content one column right (+x); F = (0, res_y) one row up (forward,
    +y)."""
    i, j = 4, 7
    out = backward_warp(
        _impulse(grid, i, j), _flow(grid, cells_x * grid.res_x, cells_y * grid.res_y), grid
    )
    torch.testing.assert_close(out, _impulse(grid, i + di, j + dj), rtol=0, atol=1e-5)


def test_warp_samples_at_x_minus_flow():
    """Warping the coordinate fields x and y by a constant F gives x - dx and y - dy (interior
    cells)."""
    centres = ODD.centres().permute(2, 0, 1)[None]  # (1, 2, H, W): the metric x and y of each cell
    dx, dy = 0.3, -0.9
    out = backward_warp(centres, _flow(ODD, dx, dy), ODD)
    interior = (slice(None), slice(None), slice(1, -1), slice(1, -1))
    torch.testing.assert_close(
        out[interior],
        (centres - torch.tensor([dx, dy]).view(1, 2, 1, 1))[interior],
        rtol=0,
        atol=1e-5,
    )


def test_half_cell_flow_is_bilinear_and_outside_is_empty():
    x = torch.rand(1, 1, ODD.height, ODD.width, generator=torch.Generator().manual_seed(1))
    out = backward_warp(x, _flow(ODD, ODD.res_x / 2, 0.0), ODD)
    torch.testing.assert_close(out[..., 1:], 0.5 * (x[..., 1:] + x[..., :-1]), rtol=0, atol=1e-6)
    # half from outside (zero)
    torch.testing.assert_close(out[..., 0], 0.5 * x[..., 0], rtol=0, atol=1e-6)


def test_sample_points_reads_metric_locations():
    centres = RISK.centres().permute(2, 0, 1)[None]
    pts = torch.tensor([[[1.3, 2.7], [-10.0, 30.25], [5.5, -20.0]]])
    torch.testing.assert_close(sample_points(centres, RISK, pts), pts, rtol=0, atol=1e-5)
    # outside reads zero
    assert sample_points(centres, RISK, torch.tensor([[[100.0, 0.0]]])).abs().max() == 0


def test_footprint_lattice_and_mask_hand_values():
    fp = Footprint(4.084, 1.85, 0.5)
    # heading +y (straight ahead in the planning frame)
    ahead = torch.tensor([0.0, 0.0, math.pi / 2])
    lattice = fp.lattice(ahead, 3, 3)  # rear to front, then right to left
    u = 0.5 + 4.084 * torch.tensor([-1 / 3, 0.0, 1 / 3])
    v = 1.85 * torch.tensor([-1 / 3, 0.0, 1 / 3])
    expected = torch.stack([(-v)[None].expand(3, 3), u[:, None].expand(3, 3)], -1).reshape(9, 2)
    torch.testing.assert_close(lattice, expected, rtol=0, atol=1e-5)
    assert fp.centres(ahead).tolist() == pytest.approx([0.0, 0.5], abs=1e-6)
    # heading +x: footprint centre (0.5, 0), spans x in [-1.542, 2.542]
    east = torch.tensor([0.0, 0.0, 0.0])
    pts = torch.tensor([[2.5, 0.0], [2.6, 0.0], [0.5, 0.9], [0.5, 0.95], [-1.5, -0.9]])
    assert fp.contains(pts, east).tolist() == [True, False, True, False, True]


def test_query_patch_is_a_raster_aligned_with_the_ego_frame():
    pts = query_patch(torch.tensor([10.0, 20.0]), 3, 1.0)
    assert pts.tolist() == [
        [9.0, 21.0],
        [10.0, 21.0],
        [11.0, 21.0],
        [9.0, 20.0],
        [10.0, 20.0],
        [11.0, 20.0],
        [9.0, 19.0],
        [10.0, 19.0],
        [11.0, 19.0],
    ]
