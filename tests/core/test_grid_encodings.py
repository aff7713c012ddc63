"""Grid encodings: interpolation against grid_sample, gradients, hashing, bad input, autocast, 2D fitting."""

from __future__ import annotations

import pytest
import torch
from torch.nn import functional as F

from toolkit.fields import NeuralField2D
from toolkit.encodings import DenseGrid, MultiResGridEncoding, grid_corners, grid_interpolate, image_grid_encoding


def test_dense_grid_matches_grid_sample_values_and_gradients():
    torch.manual_seed(0)
    grid = DenseGrid((5, 6, 7), channels=3, init_std=1.0)
    x = torch.rand(50, 3)
    out = grid(x)
    vol = grid.table.detach().clone().view(5, 6, 7, 3).permute(3, 0, 1, 2)[None].requires_grad_()
    # grid_sample's (x, y, z) index (W, H, D) = our axes (2, 1, 0)
    ref = F.grid_sample(vol, (x.flip(-1) * 2 - 1).view(1, -1, 1, 1, 3), align_corners=True).view(3, -1).T
    torch.testing.assert_close(out, ref, atol=1e-5, rtol=1e-5)
    g = torch.randn_like(out)
    (out * g).sum().backward()
    (ref * g).sum().backward()
    torch.testing.assert_close(grid.table.grad.view(5, 6, 7, 3).permute(3, 0, 1, 2), vol.grad[0], atol=1e-5, rtol=1e-5)


def test_corners_clamp_outside_and_weights_sum_to_one():
    idx, w = grid_corners(torch.tensor([[-1.0, 2.0], [1.0, 1.0], [0.3, 0.7]]), (4, 4))
    assert idx.min() >= 0 and idx.max() < 16
    torch.testing.assert_close(w.sum(-1), torch.ones(3))


def test_multires_hashed_levels_and_shapes():
    enc = MultiResGridEncoding(3, num_levels=4, features_per_level=2, base_resolution=4, max_resolution=64, log2_hashmap_size=10)
    assert enc.resolutions == [4, 10, 25, 64]
    assert enc.hashed == [False, True, True, True]
    assert enc.table.shape == (125 + 3 * 1024, 2)
    x = torch.rand(3, 5, 3)
    out = enc(x)
    assert out.shape == (3, 5, 8)
    out.square().sum().backward()
    assert torch.isfinite(enc.table.grad).all() and enc.table.grad.abs().sum() > 0


def test_bad_input_names_the_argument():
    enc = MultiResGridEncoding(2, num_levels=2, base_resolution=4, max_resolution=8)
    with pytest.raises(ValueError, match="x"):
        enc(torch.rand(4, 3))
    with pytest.raises(ValueError, match="resolution"):
        DenseGrid((1, 4), 2)
    with pytest.raises(ValueError, match="max_resolution"):
        MultiResGridEncoding(2, base_resolution=16, max_resolution=8)
    with pytest.raises(ValueError, match="height"):
        image_grid_encoding(0, 4)
    with pytest.raises(ValueError, match="idx"):
        grid_interpolate(torch.zeros(4, 2), torch.zeros(3, 2, dtype=torch.long), torch.zeros(3, 4))


def test_bfloat16_autocast_is_finite():
    enc = image_grid_encoding(32, 32)
    field = NeuralField2D(width=16, num_layers=2, encoding=enc)
    with torch.autocast("cpu", dtype=torch.bfloat16):
        out = field(torch.rand(64, 2))
    out.float().sum().backward()
    assert torch.isfinite(out.float()).all() and torch.isfinite(enc.table.grad).all()


def test_grid_field_fits_a_small_image_quickly():
    torch.manual_seed(0)
    H = W = 32
    v, u = torch.meshgrid((torch.arange(H) + 0.5) / H, (torch.arange(W) + 0.5) / W, indexing="ij")
    uv = torch.stack([u, v], -1).view(-1, 2)
    img = torch.stack([torch.sin(9 * u) * 0.5 + 0.5, (u * v), torch.cos(7 * v + 3 * u) * 0.5 + 0.5], -1).view(-1, 3)
    field = NeuralField2D(width=32, num_layers=2, encoding=image_grid_encoding(H, W))
    opt = torch.optim.Adam(field.parameters(), lr=1e-2)
    for _ in range(150):
        loss = F.mse_loss(field(uv), img)
        opt.zero_grad()
        loss.backward()
        opt.step()
    psnr = -10 * torch.log10(F.mse_loss(field(uv), img)).item()
    assert psnr > 30, psnr


def test_total_variation_matches_forward_differences():
    """DenseGrid.total_variation over all vertices is the sum of squared forward differences over vertices and channels."""
    from toolkit.encodings import DenseGrid

    g = DenseGrid((5, 6, 7), 3, init_std=1.0)
    vol = g.table.detach().view(5, 6, 7, 3)
    expected = sum(torch.diff(vol, dim=a).square().sum() for a in range(3)) / (5 * 6 * 7) / 3
    torch.testing.assert_close(g.total_variation(), expected)
    # its gradient is that of the definition
    g.total_variation().backward()
    ref = DenseGrid((5, 6, 7), 3, init_std=1.0)
    with torch.no_grad():
        ref.table.copy_(g.table)
    vol = ref.table.view(5, 6, 7, 3)
    (sum(torch.diff(vol, dim=a).square().sum() for a in range(3)) / (5 * 6 * 7) / 3).backward()
    torch.testing.assert_close(g.table.grad, ref.table.grad)
    vol = g.table.detach().view(5, 6, 7, 3)
    # a random subset estimates it without bias (mean of many draws within 3 %)
    gen = torch.Generator().manual_seed(0)
    with torch.no_grad():
        est = torch.stack([g.total_variation(64, generator=gen) for _ in range(400)]).mean()
        expected = expected.detach()
    assert abs(float(est) / float(expected) - 1) < 0.03, (float(est), float(expected))
    # and it is differentiable in the table: a constant grid has zero TV and zero gradient
    c = DenseGrid((4, 4, 4), 2, init_value=0.7)
    tv = c.total_variation()
    tv.backward()
    assert float(tv) == 0.0 and float(c.table.grad.abs().max()) == 0.0


@pytest.mark.parametrize("res", [(5,), (4, 7), (3, 5, 6)])
def test_grid_corners_match_a_corner_by_corner_reference(res):
    """Indices and weights against the definition: corner bits, first axis most significant; empty input too."""
    d = len(res)
    x = torch.rand(50, d, generator=torch.Generator().manual_seed(d), dtype=torch.float64)
    idx, w = grid_corners(x, res)
    p = x * (torch.tensor(res, dtype=torch.float64) - 1)
    i0 = torch.minimum(p.floor().long(), torch.tensor(res) - 2)
    f = p - i0
    for k in range(2 ** d):
        bits = [(k >> (d - 1 - i)) & 1 for i in range(d)]
        flat = torch.zeros(50, dtype=torch.long)
        weight = torch.ones(50, dtype=torch.float64)
        for i, b in enumerate(bits):
            flat = flat * res[i] + i0[:, i] + b
            weight = weight * (f[:, i] if b else 1 - f[:, i])
        assert torch.equal(idx[:, k], flat)
        torch.testing.assert_close(w[:, k], weight, rtol=0, atol=1e-15)
    empty_idx, empty_w = grid_corners(torch.zeros(0, d), res)
    assert empty_idx.shape == empty_w.shape == (0, 2 ** d)
