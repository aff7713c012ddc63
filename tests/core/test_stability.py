"""Numerical stability of the rendering path: extreme densities and interval lengths, three dtypes,
degenerate rays (no samples, zero length), degenerate PDFs; finite outputs and gradients, weights
summing to at most 1, and float64 gradchecks of the quadrature and the renderers.

Rounding tolerance on sum(w) <= 1: each w_i = T_i (1 - e^{-tau_i}) is rounded independently, so the
sum may exceed 1 by a few ulps of the compute dtype (float32 for float32/bfloat16 input, float64 for
float64). We allow 1 + 8 eps (eps of the compute dtype).
"""

from __future__ import annotations

import itertools

import pytest
import torch

from toolkit.fields import NeRFField
from toolkit.rays import RayBundle
from toolkit.rendering import VolumeRenderer, render_depth, render_opacity, render_rgb, volume_weights
from toolkit.samplers import PDFSampler, StratifiedSampler, sample_pdf

D64 = torch.float64
SIGMAS = [0.0, 1e-8, 1.0, 1e4, 1e10]
DELTAS = [0.0, 1e-10, 1e-3, 1.0, 1e10]
DTYPES = [torch.float32, torch.float64, torch.bfloat16]


def _compute_eps(dtype):
    return torch.finfo(torch.float64 if dtype == torch.float64 else torch.float32).eps


def _assert_finite(name, x):
    assert x is not None, f"{name} is None"
    assert bool(torch.isfinite(x).all()), f"{name} holds NaN/inf: {x}"


def _check_weights(w, dtype):
    assert bool((w >= 0).all()), w
    s = w.sum(-1)
    assert bool((s <= 1 + 8 * _compute_eps(dtype)).all()), float(s.max()) - 1


def _render_all(sig, dl, rgb, t_mids, bg):
    w = volume_weights(sig, dl)
    outs = {
        "weights": w,
        "rgb": render_rgb(w, rgb, bg),
        "rgb_black": render_rgb(w, rgb),
        "depth": render_depth(w, t_mids),
        "depth_norm": render_depth(w, t_mids, normalize=True),
        "depth_masked": render_depth(w, t_mids, normalize=True, acc_thresh=0.3),
        "opacity": render_opacity(w),
    }
    return w, outs


@pytest.mark.parametrize("dtype", DTYPES, ids=str)
@pytest.mark.parametrize("sigma, delta", list(itertools.product(SIGMAS, DELTAS)))
def test_extreme_sigma_delta_finite_outputs_and_gradients(dtype, sigma, delta):
    S = 6
    # ray 0: constant sigma/delta; ray 1: the value mixed with ordinary and extreme neighbours
    sig = torch.tensor([[sigma] * S, [sigma, 0.0, 1.0, sigma, 1e10, sigma]], dtype=dtype).requires_grad_()
    dl = torch.tensor([[delta] * S, [delta, 1.0, delta, 0.0, delta, 1e-3]], dtype=dtype).requires_grad_()
    rgb = torch.rand(2, S, 3, generator=torch.Generator().manual_seed(0)).to(dtype).requires_grad_()
    t_mids = (2.0 + torch.cumsum(dl.detach().to(torch.float64), -1)).to(dtype)
    bg = torch.tensor([1.0, 0.5, 0.0], dtype=dtype)
    w, outs = _render_all(sig, dl, rgb, t_mids, bg)
    for k, v in outs.items():
        _assert_finite(k, v)
    _check_weights(w, dtype)
    total = sum(v.to(torch.float32 if dtype != D64 else D64).sum() for v in outs.values())
    total.backward()
    for name, x in (("sigma", sig), ("delta", dl), ("rgb", rgb)):
        _assert_finite(f"grad {name}", x.grad)
    # physically: opacity and colours stay within their ranges
    assert bool((outs["opacity"] <= 1 + 8 * _compute_eps(dtype)).all())
    assert bool((outs["rgb"] >= -1e-6).all() and (outs["rgb"] <= 1 + 1e-5).all())


@pytest.mark.parametrize("dtype", DTYPES, ids=str)
def test_random_log_uniform_sweep_weights_sum_at_most_one(dtype):
    g = torch.Generator().manual_seed(1)
    N, S = 2000, 64
    sig = (10 ** (torch.rand(N, S, generator=g, dtype=D64) * 24 - 12)).to(dtype)
    dl = (10 ** (torch.rand(N, S, generator=g, dtype=D64) * 24 - 14)).to(dtype)
    sig[torch.rand(N, S, generator=g) < 0.2] = 0
    w = volume_weights(sig, dl)
    _assert_finite("weights", w)
    _check_weights(w, dtype)
    # and they agree with the product form 1 - prod(e^{-tau}) where that is representable
    tau = sig.to(D64) * dl.to(D64)
    op = 1 - torch.exp(-tau.sum(-1))
    tol = 1e-12 if dtype == D64 else 1e-5
    torch.testing.assert_close(w.sum(-1).to(D64), op, atol=tol, rtol=0)


def test_weights_sum_is_within_rounding_of_one_when_opaque():
    """An opaque ray's weights sum to 1 up to rounding (the rounding tolerance is needed and small)."""
    g = torch.Generator().manual_seed(2)
    sig = torch.rand(5000, 128, generator=g) * 50
    dl = torch.rand(5000, 128, generator=g) * 0.1
    s = volume_weights(sig, dl).sum(-1)
    assert float((s - 1).abs().max()) <= 8 * torch.finfo(torch.float32).eps


# ---------------------------------------------------------------------------------------------
# degenerate rays


def _rays(n, near, far, dtype=torch.float32):
    d = torch.tensor([[0.0, 0.0, 1.0]], dtype=dtype).expand(n, 3)
    return RayBundle.from_tensors(torch.zeros(n, 3, dtype=dtype), d, near, far)


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64], ids=str)
def test_zero_samples(dtype):
    rays = _rays(3, 2.0, 6.0, dtype)
    samples = StratifiedSampler(0)(rays)
    assert samples.t_starts.shape == (3, 0) and samples.positions.shape == (3, 0, 3)
    sig = torch.zeros(3, 0, dtype=dtype, requires_grad=True)
    rgb = torch.zeros(3, 0, 3, dtype=dtype, requires_grad=True)
    out = VolumeRenderer(background=(0.2, 0.4, 0.6))(sig, rgb, samples, outputs=("rgb", "depth", "opacity", "weights"))
    torch.testing.assert_close(out["rgb"], torch.tensor([[0.2, 0.4, 0.6]] * 3, dtype=out["rgb"].dtype))
    assert out["depth"].flatten().tolist() == [0.0] * 3 and out["opacity"].flatten().tolist() == [0.0] * 3
    assert out["weights"].shape == (3, 0)
    sum(v.sum() for v in out.values()).backward()
    assert sig.grad is None or sig.grad.shape == (3, 0)
    # normalised, masked depth too
    w = volume_weights(sig, samples.deltas)
    _assert_finite("depth_norm", render_depth(w, samples.t_mids, normalize=True, acc_thresh=0.5))
    # hierarchical sampling from no samples: every draw sits at the single bin edge
    bins = torch.full((3, 1), 2.0, dtype=dtype)
    torch.testing.assert_close(sample_pdf(bins, w.detach(), 8), torch.full((3, 8), 2.0, dtype=dtype))


def test_zero_samples_edges_have_the_documented_shape():
    """RaySamples documents ``edges`` as ``(N, S + 1)``; with S = 0 that is ``(N, 1)`` (what
    sample_pdf accepts for S = 0), so a hierarchical pass after an empty coarse pass can run."""
    samples = StratifiedSampler(0)(_rays(3, 2.0, 6.0))
    assert samples.edges.shape == (3, 1)


@pytest.mark.parametrize("train", [False, True])
def test_near_equals_far(train):
    rays = _rays(4, 3.0, 3.0)
    coarse = StratifiedSampler(8).train(train)(rays, generator=torch.Generator().manual_seed(0))
    torch.testing.assert_close(coarse.deltas, torch.zeros(4, 8))
    sig = torch.full((4, 8), 1e10, requires_grad=True)
    rgb = torch.rand(4, 8, 3, requires_grad=True)
    w = volume_weights(sig, coarse.deltas)
    assert float(w.abs().sum()) == 0.0  # zero length: nothing rendered
    fine = PDFSampler(16).train(train)(rays, coarse, w, generator=torch.Generator().manual_seed(1))
    torch.testing.assert_close(fine.t_starts, torch.full((4, 24), 3.0))
    out = VolumeRenderer(background=(1.0, 1.0, 1.0))(sig, rgb, coarse, outputs=("rgb", "depth", "opacity"))
    torch.testing.assert_close(out["rgb"], torch.ones(4, 3))
    sum(v.sum() for v in out.values()).backward()
    _assert_finite("grad sigma", sig.grad)
    _assert_finite("grad rgb", rgb.grad)


@pytest.mark.parametrize("deterministic", [False, True])
def test_all_zero_pdf_weights(deterministic):
    rays = _rays(5, 2.0, 6.0)
    coarse = StratifiedSampler(16, jitter=False)(rays)
    t = sample_pdf(coarse.edges, torch.zeros(5, 16), 32, deterministic=deterministic, generator=torch.Generator().manual_seed(0))
    _assert_finite("samples", t)
    assert bool((t >= 2.0).all() and (t <= 6.0).all())
    fine = PDFSampler(32, padding=0.0).train(not deterministic)(rays, coarse, torch.zeros(5, 16), generator=torch.Generator().manual_seed(0))
    _assert_finite("fine", fine.edges)
    assert bool((fine.deltas >= 0).all())


# ---------------------------------------------------------------------------------------------
# bfloat16: autocast and direct


def _field_pipeline(field, rays, S=16):
    samples = StratifiedSampler(S).eval()(rays)
    dirs = samples.directions[:, None, :].expand(-1, S, 3)
    out = field(samples.positions, dirs)
    r = VolumeRenderer(background=(1.0, 1.0, 1.0))(out.density, out.rgb, samples, outputs=("rgb", "depth", "opacity", "weights"))
    return out, r


def _bf16_scene(n=64):
    g = torch.Generator().manual_seed(3)
    d = torch.nn.functional.normalize(torch.randn(n, 3, generator=g), dim=-1)
    o = -3.0 * d + 0.1 * torch.randn(n, 3, generator=g)
    return RayBundle.from_tensors(o, d, 2.0, 4.0)


@pytest.mark.parametrize("act", ["relu", "softplus"])
def test_field_and_renderer_under_bf16_autocast(act):
    torch.manual_seed(0)
    field = NeRFField(width=32, depth=4, skips=(2,), density_activation=act)
    with torch.no_grad():
        field.density_head.bias.fill_(2.0)
    rays = _bf16_scene()
    with torch.autocast("cpu", dtype=torch.bfloat16):
        out, r = _field_pipeline(field, rays)
        loss = sum(v.float().sum() for v in r.values())
    assert out.density.dtype == torch.bfloat16  # autocast is really on
    for k, v in r.items():
        _assert_finite(k, v)
    _check_weights(r["weights"], torch.bfloat16)
    loss.backward()
    for name, p in field.named_parameters():
        _assert_finite(f"grad {name}", p.grad)
    # close to the float32 result (bf16 has ~3 significant digits)
    with torch.no_grad():
        _, r32 = _field_pipeline(field, rays)
    torch.testing.assert_close(r["opacity"].float(), r32["opacity"], atol=0.05, rtol=0)
    torch.testing.assert_close(r["rgb"].float(), r32["rgb"], atol=0.05, rtol=0)


def test_bf16_tensors_passed_directly():
    torch.manual_seed(0)
    field = NeRFField(width=32, depth=3, skips=()).to(torch.bfloat16)
    rays = _bf16_scene(32)
    samples = StratifiedSampler(16).eval()(rays)
    out = field(samples.positions.to(torch.bfloat16), samples.directions[:, None].expand(-1, 16, 3).to(torch.bfloat16))
    assert out.density.dtype == torch.bfloat16
    sig = out.density.detach().requires_grad_()
    rgb = out.rgb.detach().requires_grad_()
    dl = samples.deltas.to(torch.bfloat16).requires_grad_()
    w = volume_weights(sig, dl)
    assert w.dtype == torch.float32  # promoted for the sums
    outs = [render_rgb(w, rgb, torch.ones(3, dtype=torch.bfloat16)), render_depth(w, samples.t_mids.to(torch.bfloat16)), render_opacity(w)]
    for o in outs:
        _assert_finite("out", o)
    sum(o.sum() for o in outs).backward()
    for name, x in (("sigma", sig), ("delta", dl), ("rgb", rgb)):
        _assert_finite(f"grad {name}", x.grad)
    # bf16 samplers
    r16 = RayBundle.from_tensors(rays.origins.to(torch.bfloat16), rays.directions.to(torch.bfloat16), 2.0, 4.0)
    s16 = StratifiedSampler(8).train()(r16, generator=torch.Generator().manual_seed(0))
    assert bool((s16.t_starts >= 2.0).all() and (s16.t_ends <= 4.0).all())
    _assert_finite("pdf", sample_pdf(s16.edges, torch.zeros(32, 8, dtype=torch.bfloat16), 8))


# ---------------------------------------------------------------------------------------------
# gradcheck (float64, moderate values away from the clamp at 0)


def _moderate(n, S, seed):
    g = torch.Generator().manual_seed(seed)
    sig = (0.1 + 3.0 * torch.rand(n, S, generator=g, dtype=D64)).requires_grad_()
    dl = (0.05 + 0.5 * torch.rand(n, S, generator=g, dtype=D64)).requires_grad_()
    return sig, dl, g


def test_gradcheck_volume_weights():
    sig, dl, _ = _moderate(3, 6, 0)
    assert torch.autograd.gradcheck(volume_weights, (sig, dl))
    assert torch.autograd.gradgradcheck(volume_weights, (sig, dl))


def test_gradcheck_render_rgb():
    sig, dl, g = _moderate(3, 5, 1)
    w = volume_weights(sig, dl).detach().requires_grad_()
    rgbs = torch.rand(3, 5, 3, generator=g, dtype=D64, requires_grad=True)
    bg = torch.rand(3, generator=g, dtype=D64, requires_grad=True)
    assert torch.autograd.gradcheck(lambda a, b: render_rgb(a, b), (w, rgbs))
    assert torch.autograd.gradcheck(lambda a, b, c: render_rgb(a, b, c), (w, rgbs, bg))
    # through the weights, from the densities
    assert torch.autograd.gradcheck(lambda s, d, c: render_rgb(volume_weights(s, d), c, bg.detach()), (sig, dl, rgbs))


def test_gradcheck_render_depth():
    sig, dl, g = _moderate(3, 5, 2)
    w = volume_weights(sig, dl).detach().requires_grad_()
    t = (2.0 + torch.cumsum(dl.detach(), -1)).requires_grad_()
    assert torch.autograd.gradcheck(lambda a, b: render_depth(a, b), (w, t))
    assert torch.autograd.gradcheck(lambda a, b: render_depth(a, b, normalize=True), (w, t))
    assert torch.autograd.gradcheck(lambda s, d: render_depth(volume_weights(s, d), t.detach()), (sig, dl))


def test_gradcheck_render_opacity():
    sig, dl, _ = _moderate(4, 7, 3)
    w = volume_weights(sig, dl).detach().requires_grad_()
    assert torch.autograd.gradcheck(render_opacity, (w,))
    assert torch.autograd.gradcheck(lambda s, d: render_opacity(volume_weights(s, d)), (sig, dl))


def test_opacity_gradient_matches_closed_form():
    """d opacity / d sigma_i = delta_i * exp(-sum_j tau_j) (opacity = 1 - exp(-sum tau))."""
    sig, dl, _ = _moderate(2, 5, 4)
    op = render_opacity(volume_weights(sig, dl)).sum()
    (gs,) = torch.autograd.grad(op, sig)
    ref = dl.detach() * torch.exp(-(sig.detach() * dl.detach()).sum(-1, keepdim=True))
    torch.testing.assert_close(gs, ref, atol=1e-14, rtol=1e-12)
