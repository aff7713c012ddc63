"""Fields: the MLP's wiring against a hand-written forward pass, NeRFField's shapes and options, and
a 2D neural field fitting a real photograph (scikit-image's astronaut) above a measured PSNR bar."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from torch import nn
from torch.nn import functional as F

from toolkit.fields import MLP, FieldOutputs, NeRFField, NeuralField2D, get_density_activation


def _unit(x):
    return F.normalize(x, dim=-1)


# ---------------------------------------------------------------------------------------------
# MLP


def test_mlp_skip_wiring_against_hand_forward():
    torch.manual_seed(0)
    in_dim, width, depth, skips, out_dim = 5, 16, 6, (2, 4), 3
    mlp = MLP(in_dim, width, depth, out_dim=out_dim, skips=skips)
    # layer input sizes: in_dim, then width, plus in_dim at each skip
    assert [l.in_features for l in mlp.layers] == [5, 16, 21, 16, 21, 16]
    assert all(l.out_features == width for l in mlp.layers)
    assert mlp.out.in_features == width and mlp.out.out_features == out_dim and mlp.out_dim == out_dim
    x = torch.randn(7, in_dim)
    h = x
    for i, l in enumerate(mlp.layers):
        if i in skips:
            h = torch.cat([h, x], dim=-1)  # documented order: [h, x]
        h = torch.clamp(h @ l.weight.T + l.bias, min=0.0)
    ref = h @ mlp.out.weight.T + mlp.out.bias
    torch.testing.assert_close(mlp(x), ref)


def test_mlp_skip_carries_the_input():
    """Zero the layer before the skip: the output still depends on x, only through the skip."""
    torch.manual_seed(1)
    mlp = MLP(4, 8, 3, out_dim=2, skips=(2,))
    with torch.no_grad():
        mlp.layers[1].weight.zero_()
        mlp.layers[1].bias.zero_()
    a, b = torch.randn(10, 4), torch.randn(10, 4)
    assert not torch.allclose(mlp(a), mlp(b))
    mlp_noskip = MLP(4, 8, 3, out_dim=2)
    with torch.no_grad():
        mlp_noskip.layers[1].weight.zero_()
        mlp_noskip.layers[1].bias.zero_()
    torch.testing.assert_close(mlp_noskip(a), mlp_noskip(b))  # nothing gets through


def test_mlp_without_out_layer_and_bad_skips():
    mlp = MLP(3, 8, 2)
    assert mlp.out is None and mlp.out_dim == 8
    assert bool((mlp(torch.randn(4, 3)) >= 0).all())  # ends in a ReLU
    for bad in [(0,), (3,), (-1,)]:
        with pytest.raises(ValueError, match="skip"):
            MLP(3, 8, 3, skips=bad)


# ---------------------------------------------------------------------------------------------
# NeRFField


def test_nerf_field_defaults_shapes():
    field = NeRFField()
    assert field.position_encoding.out_dim == 63 and field.direction_encoding.out_dim == 27
    assert len(field.trunk.layers) == 8 and field.trunk.layers[4].in_features == 256 + 63
    pos = torch.rand(2, 5, 3)
    out = field(pos, _unit(torch.randn(2, 5, 3)))
    assert isinstance(out, FieldOutputs)
    assert out.density.shape == (2, 5) and out.rgb.shape == (2, 5, 3)
    assert bool(((out.rgb > 0) & (out.rgb < 1)).all())
    # one direction per ray broadcast over its samples
    out2 = field(pos, _unit(torch.randn(2, 1, 3)))
    assert out2.rgb.shape == (2, 5, 3)


def test_density_equals_forward_density():
    torch.manual_seed(2)
    field = NeRFField(width=32, depth=4, skips=(2,))
    pos = torch.randn(6, 7, 3)
    out = field(pos, _unit(torch.randn(6, 7, 3)))
    torch.testing.assert_close(field.density(pos), out.density, rtol=0, atol=0)


def test_view_dependence():
    torch.manual_seed(3)
    pos = torch.randn(50, 3)
    d1, d2 = _unit(torch.randn(50, 3)), _unit(torch.randn(50, 3))
    f = NeRFField(width=32, depth=3, skips=(), view_dependent=False)
    assert f.direction_encoding is None
    a, b = f(pos, d1), f(pos, d2)
    torch.testing.assert_close(a.rgb, b.rgb, rtol=0, atol=0)
    torch.testing.assert_close(a.density, b.density, rtol=0, atol=0)
    torch.testing.assert_close(f(pos).rgb, a.rgb, rtol=0, atol=0)  # directions may be omitted
    # a view-dependent field's colour does change with direction, its density does not
    g = NeRFField(width=32, depth=3, skips=(), view_dependent=True)
    a, b = g(pos, d1), g(pos, d2)
    assert (a.rgb - b.rgb).abs().max() > 1e-4
    torch.testing.assert_close(a.density, b.density, rtol=0, atol=0)
    with pytest.raises(ValueError, match="directions"):
        g(pos)


@pytest.mark.parametrize("act", ["relu", "softplus"])
def test_density_activation_non_negative(act):
    torch.manual_seed(4)
    field = NeRFField(width=32, depth=3, skips=(), density_activation=act)
    with torch.no_grad():
        field.density_head.weight.mul_(20.0)  # spread the pre-activations over both signs
        field.density_head.bias.zero_()
    pos = torch.randn(2000, 3) * 3
    sigma = field.density(pos)
    assert bool((sigma >= 0).all())
    h = field.trunk(field.position_encoding(pos))
    pre = (h @ field.density_head.weight.T + field.density_head.bias)[:, 0]
    assert bool((pre < 0).any()) and bool((pre > 0).any())
    ref = torch.clamp(pre, min=0) if act == "relu" else torch.log1p(torch.exp(pre))
    torch.testing.assert_close(sigma, ref, atol=1e-6, rtol=1e-5)
    if act == "softplus":
        assert bool((sigma > 0).all())


def test_get_density_activation_rejects_unknown():
    with pytest.raises(ValueError, match="density activation"):
        get_density_activation("exp")


def test_nerf_field_backward_reaches_all_parameters():
    torch.manual_seed(5)
    field = NeRFField(width=16, depth=4, skips=(2,))
    with torch.no_grad():
        field.density_head.bias.fill_(1.0)  # keep the ReLU density active
    out = field(torch.rand(64, 3), _unit(torch.randn(64, 3)))
    (out.density.sum() + out.rgb.sum()).backward()
    for name, p in field.named_parameters():
        assert p.grad is not None and bool(torch.isfinite(p.grad).all()), name
        assert float(p.grad.abs().sum()) > 0, name


# ---------------------------------------------------------------------------------------------
# NeuralField2D


def test_neural_field_2d_structure():
    f = NeuralField2D(num_frequencies=10, width=64, num_layers=4)
    assert f.encoding.out_dim == 42
    assert sum(isinstance(m, nn.Linear) for m in f.modules()) == 4
    y = f(torch.rand(3, 5, 2))
    assert y.shape == (3, 5, 3) and bool(((y > 0) & (y < 1)).all())
    with pytest.raises(ValueError, match="num_layers"):
        NeuralField2D(num_layers=1)


# Measured on this machine (torch 2.13 CPU, seed 0): 31.45 dB after 300 Adam steps
# (lr 1e-2, batches of 1024 random pixels) on the 64x64 astronaut, width 128, PE L=10. The bar is
# 1.45 dB below that. (The mean colour alone gives 10.9 dB.) Runs in ~1-3 s on an idle machine.
PSNR_BAR_DB = 30.0


def test_neural_field_2d_fits_a_photograph():
    skdata = pytest.importorskip("skimage.data")
    sktrans = pytest.importorskip("skimage.transform")
    img = sktrans.resize(skdata.astronaut(), (64, 64), anti_aliasing=True).astype(np.float32)
    img = torch.from_numpy(img)
    H, W, _ = img.shape
    v, u = torch.meshgrid((torch.arange(H) + 0.5) / H, (torch.arange(W) + 0.5) / W, indexing="ij")
    uv = torch.stack([u, v], -1).reshape(-1, 2)
    rgb = img.reshape(-1, 3)
    # one intra-op thread: the result is then independent of the core count, and on a shared,
    # loaded 2-core machine it is 3x faster than two contending threads (4 s vs 12 s measured)
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        psnr = _fit_astronaut(uv, rgb, H, W)
    finally:
        torch.set_num_threads(threads)
    assert psnr > PSNR_BAR_DB, f"2D field reached {psnr:.2f} dB, bar {PSNR_BAR_DB} dB"


def _fit_astronaut(uv, rgb, H, W):
    torch.manual_seed(0)
    field = NeuralField2D(num_frequencies=10, width=128)
    opt = torch.optim.Adam(field.parameters(), lr=1e-2)
    g = torch.Generator().manual_seed(0)
    for _ in range(300):
        idx = torch.randint(0, H * W, (1024,), generator=g)
        loss = ((field(uv[idx]) - rgb[idx]) ** 2).mean()
        opt.zero_grad()
        loss.backward()
        opt.step()
    with torch.no_grad():
        mse = float(((field(uv) - rgb) ** 2).mean())
    return -10 * math.log10(mse)  # images in [0, 1]
