"""Gradients reach what a user differentiates: grid coordinates, sample positions, camera paths (float64 gradcheck)."""

from __future__ import annotations

import torch
from torch.nn import functional as F

from toolkit.cameras import interpolate_poses, look_at
from toolkit.encodings import DenseGrid, grid_corners, grid_interpolate
from toolkit.fields import VoxelField


def test_grid_interpolation_gradients_in_table_and_weights():
    table = torch.randn(12, 3, dtype=torch.float64, requires_grad=True)
    idx = torch.randint(0, 12, (5, 4))
    w = torch.rand(5, 4, dtype=torch.float64, requires_grad=True)
    assert torch.autograd.gradcheck(grid_interpolate, (table, idx, w))


def test_dense_grid_gradient_reaches_the_coordinates():
    grid = DenseGrid((5, 6, 7), channels=2, init_std=1.0).double()
    x = (torch.rand(8, 3, dtype=torch.float64) * 0.9 + 0.05).requires_grad_()
    assert torch.autograd.gradcheck(grid, (x,))
    idx, w = grid_corners(x, (5, 6, 7))
    assert w.requires_grad and w.dtype == torch.float64


def test_voxel_field_gradient_reaches_positions_and_directions():
    torch.manual_seed(0)
    field = VoxelField([-1, -1, -1, 1, 1, 1], resolution=6, sh_degree=1).double()
    with torch.no_grad():
        field.density_grid.table.normal_()
        field.color_grid.table.normal_()
    x = (torch.rand(6, 3, dtype=torch.float64) * 1.6 - 0.8).requires_grad_()
    d = F.normalize(torch.randn(6, 3, dtype=torch.float64), dim=-1).requires_grad_()
    assert torch.autograd.gradcheck(field.density, (x,))
    assert torch.autograd.gradcheck(lambda x, d: field(x, d).rgb, (x, d))


def test_training_positions_pay_no_coordinate_gradient():
    """Without requires_grad on the positions, only the tables get gradients (no extra gather in backward)."""
    field = VoxelField([-1, -1, -1, 1, 1, 1], resolution=6)
    x = torch.rand(10, 3) * 2 - 1
    field.density(x).sum().backward()
    assert x.grad is None and field.density_grid.table.grad is not None


def test_pose_interpolation_is_differentiable():
    a = look_at(torch.tensor([4.0, 0, 1]), torch.zeros(3), torch.tensor([0.0, 0, 1])).double()
    b = look_at(torch.tensor([0.0, 4, 1]), torch.zeros(3), torch.tensor([0.0, 0, 1])).double()
    ts = torch.tensor([0.2, 0.5, 0.9], dtype=torch.float64, requires_grad=True)
    assert torch.autograd.gradcheck(lambda t: interpolate_poses(a, b, t), (ts,))

    def moved_end(shift):
        b2 = b.clone()
        b2[:3, 3] = b[:3, 3] + shift
        return interpolate_poses(a, b2, torch.tensor([0.25, 0.75], dtype=torch.float64))

    assert torch.autograd.gradcheck(moved_end, (torch.zeros(3, dtype=torch.float64, requires_grad=True),))
