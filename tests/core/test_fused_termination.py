"""The fused early-termination kernel (toolkit.kernels_termination) against toolkit.rendering's reference.

The optical depth in front of each sample is summed in torch.cumsum's order and accumulator, so
the keep mask is compared exactly; the weights and the densities' gradient to float tolerance (the
exponentials are the C library's, not torch's). Packed samples include rays of one sample, empty
rays between others, opaque, negative, NaN and infinite densities, zero and negative intervals,
and runs long enough to cross the kernel's parallel chunks.
"""

from __future__ import annotations

import pytest
import torch

from toolkit import kernels_termination as KT
from toolkit import rendering


def _packed(N, dtype, seed, max_per_ray=40, special=True):
    """``(sigma, delta, ray_idx, N)``: each ray 0..max_per_ray samples (some rays none), front to back."""
    g = torch.Generator().manual_seed(seed)
    counts = torch.randint(0, max_per_ray + 1, (N,), generator=g)
    counts[::9] = 1
    counts[::7] = 0
    ray_idx = torch.repeat_interleave(torch.arange(N), counts)
    M = ray_idx.numel()
    sigma = (torch.randn(M, generator=g, dtype=dtype) * 3.0).exp() * 0.5  # 0.005 .. 5000
    delta = torch.rand(M, generator=g, dtype=dtype) * 0.05
    if special:
        sigma[::17] = -1.0
        sigma[::31] = 0.0
        sigma[::53] = float("inf")
        sigma[::61] = float("nan")
        sigma[::23] = 1e6  # opaque: what lies behind is dropped
        delta[::29] = 0.0
        delta[::37] = -0.01
    return sigma, delta, ray_idx, N


def _grad_pass(fn, sigma, delta, ray_idx, N, eps):
    s = sigma.clone().requires_grad_()
    w, keep = fn(s, delta, eps, ray_idx, N)
    # a weighting that differs from sample to sample, kept samples only (as the model's selection does)
    coef = torch.linspace(-1.0, 2.0, w.numel(), dtype=w.dtype)
    (w * coef * keep).sum().backward()
    return w.detach(), keep, s.grad


def _reference(s, delta, eps, ray_idx, N):
    return rendering.weights_and_termination(s, delta, eps, ray_idx, N, fused=False)


def _fused(s, delta, eps, ray_idx, N):
    out = KT.weights_and_termination(s, delta, eps, ray_idx)
    assert out is not None
    return out


def _close(a, b, rtol, atol=1e-12):
    assert a.shape == b.shape and a.dtype == b.dtype
    if b.numel():
        err, scale = float((a - b).abs().max()), float(b.abs().max())
        assert err <= rtol * scale + atol, f"max error {err:.3g} against a scale {scale:.3g}"


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
@pytest.mark.parametrize("eps", [1e-4, 0.5])
@pytest.mark.parametrize("special", [False, True])
def test_fused_termination_equals_the_reference(ext, dtype, eps, special):
    sigma, delta, ray_idx, N = _packed(700, dtype, seed=3, special=special)
    got = _grad_pass(_fused, sigma, delta, ray_idx, N, eps)
    ref = _grad_pass(_reference, sigma, delta, ray_idx, N, eps)
    assert torch.equal(got[1], ref[1])  # the same samples kept
    assert 0 < int(ref[1].sum()) < ref[1].numel()
    rtol = 1e-6 if dtype == torch.float32 else 1e-14
    _close(got[0], ref[0], rtol)
    _close(got[2], ref[2], 10 * rtol)
    assert bool(torch.isfinite(got[2]).all())


def test_long_rays_across_chunks_and_any_thread_count(ext):
    # 20 rays of up to 3000 samples: the kernel's chunks of 8192 samples start inside rays
    sigma, delta, ray_idx, N = _packed(20, torch.float32, seed=4, max_per_ray=3000, special=False)
    delta = delta * 0.01  # thin enough that many samples stay visible
    ref = _grad_pass(_reference, sigma, delta, ray_idx, N, 1e-4)
    threads = torch.get_num_threads()
    try:
        for t in (1, 3):
            torch.set_num_threads(t)
            got = _grad_pass(_fused, sigma, delta, ray_idx, N, 1e-4)
            assert torch.equal(got[1], ref[1])
            _close(got[0], ref[0], 1e-6)
            _close(got[2], ref[2], 1e-5)
    finally:
        torch.set_num_threads(threads)


def test_no_samples_no_gradient_and_where_it_does_not_run(ext, monkeypatch):
    empty = torch.zeros(0)
    w, keep = KT.weights_and_termination(empty, empty, 1e-4, torch.zeros(0, dtype=torch.int64))
    assert w.shape == keep.shape == (0,)
    sigma, delta, ray_idx, N = _packed(50, torch.float32, seed=5)
    with torch.no_grad():
        w, keep = KT.weights_and_termination(sigma, delta, 1e-4, ray_idx)
    ref_w, ref_keep = _reference(sigma, delta, 1e-4, ray_idx, N)
    assert torch.equal(keep, ref_keep) and not w.requires_grad
    _close(w, ref_w, 1e-6)
    # intervals with a gradient (pose refinement), another dtype, or the fused path off: the reference's turn
    assert KT.weights_and_termination(sigma, delta.clone().requires_grad_(), 1e-4, ray_idx) is None
    assert KT.weights_and_termination(sigma, delta.double(), 1e-4, ray_idx) is None
    assert KT.weights_and_termination(sigma, delta, 1e-4, ray_idx.int()) is None
    monkeypatch.setenv("TOOLKIT_FUSED_KERNELS", "0")
    assert KT.weights_and_termination(sigma, delta, 1e-4, ray_idx) is None
    with pytest.raises(ValueError, match="eps"):
        KT.weights_and_termination(sigma, delta, 1.0, ray_idx)


def test_the_rendering_function_takes_the_kernel_where_it_runs(ext, monkeypatch):
    # toolkit.rendering.weights_and_termination dispatches packed samples to the kernel (what the voxel model calls)
    sigma, delta, ray_idx, N = _packed(80, torch.float32, seed=6)
    s = sigma.clone().requires_grad_()
    w, keep = rendering.weights_and_termination(s, delta, 1e-4, ray_idx, N)
    kw, kkeep = KT.weights_and_termination(sigma, delta, 1e-4, ray_idx)
    assert torch.equal(w.detach(), kw) and torch.equal(keep, kkeep) and w.grad_fn is not None
    assert "Termination" in type(w.grad_fn).__name__  # the kernel's backward, not the reference's cumsum
    monkeypatch.setenv("TOOLKIT_FUSED_KERNELS", "0")  # the switch sends it back to the reference
    w0, keep0 = rendering.weights_and_termination(s, delta, 1e-4, ray_idx, N)
    assert "Termination" not in type(w0.grad_fn).__name__ and torch.equal(keep0, kkeep)
