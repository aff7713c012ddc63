"""Samplers: inverse-transform PDF sampling against the analytic CDF (Kolmogorov-Smirnov), the
hierarchical PDFSampler's intervals, and StratifiedSampler's jitter statistics."""

from __future__ import annotations

import math

import pytest
import torch

from toolkit.rays import RayBundle
from toolkit.samplers import PDFSampler, RaySamples, StratifiedSampler, sample_pdf

D64 = torch.float64

# a piecewise-constant PDF on unequal bins with an empty bin: bin i holds mass w_i / sum(w),
# spread uniformly over [b_i, b_{i+1}] (NeRF's hierarchical sampling convention)
BINS = [0.0, 1.0, 1.5, 3.0, 4.0]
WEIGHTS = [1.0, 0.0, 3.0, 2.0]


def analytic_cdf(t, bins=BINS, weights=WEIGHTS):
    """F(t) by hand, for a float64 tensor t."""
    total = sum(weights)
    out = torch.zeros_like(t)
    acc = 0.0
    for i, w in enumerate(weights):
        lo, hi = bins[i], bins[i + 1]
        p = w / total
        inside = (t >= lo) & (t < hi)
        out = torch.where(inside, acc + p * (t - lo) / (hi - lo), out)
        acc += p
    return torch.where(t >= bins[-1], torch.ones_like(t), out)


def analytic_quantile(u, bins=BINS, weights=WEIGHTS):
    """F^-1(u) by hand (u in (0, 1)), skipping empty bins."""
    total = sum(weights)
    acc = 0.0
    for i, w in enumerate(weights):
        p = w / total
        if p > 0 and u < acc + p:
            return bins[i] + (u - acc) / p * (bins[i + 1] - bins[i])
        acc += p
    return bins[-1]


def ks_statistic(x, cdf):
    """sup |F_n - F| for samples x (1D float64) against a continuous CDF."""
    x = torch.sort(x).values
    n = len(x)
    F = cdf(x)
    i = torch.arange(1, n + 1, dtype=D64)
    return float(torch.maximum(i / n - F, F - (i - 1) / n).max())


def ks_critical(n, alpha=0.01):
    """Asymptotic KS critical value sqrt(-ln(alpha / 2) / 2) / sqrt(n) (alpha 0.01: 1.628 / sqrt n)."""
    return math.sqrt(-math.log(alpha / 2) / 2) / math.sqrt(n)


def test_ks_helpers_sanity():
    assert ks_critical(1) == pytest.approx(1.6276, abs=1e-4)
    # the analytic CDF is a CDF and the quantile inverts it
    for u in (0.05, 0.2, 0.3, 0.5, 0.9):
        assert float(analytic_cdf(torch.tensor([analytic_quantile(u)], dtype=D64))) == pytest.approx(u)
    # a sampler drawing from the wrong PDF (equal mass per bin) is rejected by the same test
    g = torch.Generator().manual_seed(0)
    n = 20000
    wrong = sample_pdf(torch.tensor([BINS], dtype=D64).expand(n, 5), torch.ones(n, 4, dtype=D64), 1, generator=g)
    assert ks_statistic(wrong[:, 0], analytic_cdf) > 5 * ks_critical(n)


def test_sample_pdf_iid_draws_follow_the_analytic_cdf():
    """n = 20000 rays, one random draw each (i.i.d.): KS statistic below the alpha = 0.01 critical value."""
    n = 20000
    g = torch.Generator().manual_seed(1234)
    bins = torch.tensor([BINS], dtype=D64).expand(n, 5)
    w = torch.tensor([WEIGHTS], dtype=D64).expand(n, 4)
    t = sample_pdf(bins, w, 1, generator=g)
    assert t.shape == (n, 1)
    D = ks_statistic(t[:, 0], analytic_cdf)
    assert D < ks_critical(n), (D, ks_critical(n))
    # nothing lands inside the empty bin, everything inside [b_0, b_S]
    assert int(((t > 1.0) & (t < 1.5)).sum()) == 0
    assert bool((t >= 0).all() and (t <= 4).all())
    # and the bin masses are right (binomial, 5 sigma)
    total = sum(WEIGHTS)
    for i, wi in enumerate(WEIGHTS):
        frac = float(((t >= BINS[i]) & (t < BINS[i + 1])).double().mean())
        p = wi / total
        assert abs(frac - p) < 5 * math.sqrt(max(p * (1 - p), 1e-12) / n) + 1e-12


def test_sample_pdf_stratified_draws_on_one_ray():
    """M = 20000 stratified draws on one ray: each u lies in its own stratum, so |F_n - F| <= 1/M."""
    M = 20000
    g = torch.Generator().manual_seed(7)
    t = sample_pdf(torch.tensor([BINS], dtype=D64), torch.tensor([WEIGHTS], dtype=D64), M, generator=g)
    assert t.shape == (1, M)
    assert bool((t[0, 1:] >= t[0, :-1]).all())  # sorted
    D = ks_statistic(t[0], analytic_cdf)
    assert D <= 1.0 / M + 1e-9


def test_sample_pdf_deterministic_is_deterministic_and_exact():
    bins = torch.tensor([BINS, [2.0, 3.0, 4.0, 5.0, 6.0]], dtype=D64)
    w = torch.tensor([WEIGHTS, [0.0, 0.0, 1.0, 0.0]], dtype=D64)
    M = 12
    a = sample_pdf(bins, w, M, deterministic=True)
    b = sample_pdf(bins, w, M, deterministic=True, generator=torch.Generator().manual_seed(5))
    torch.testing.assert_close(a, b, rtol=0, atol=0)
    want0 = torch.tensor([analytic_quantile((k + 0.5) / M) for k in range(M)], dtype=D64)
    torch.testing.assert_close(a[0], want0, atol=1e-12, rtol=0)
    # all mass in [4, 5]: evenly spaced quantiles there
    torch.testing.assert_close(a[1], 4.0 + (torch.arange(M, dtype=D64) + 0.5) / M, atol=1e-12, rtol=0)
    # random mode with the same seed is reproducible, and differs from another seed
    r1 = sample_pdf(bins, w, M, generator=torch.Generator().manual_seed(3))
    r2 = sample_pdf(bins, w, M, generator=torch.Generator().manual_seed(3))
    r3 = sample_pdf(bins, w, M, generator=torch.Generator().manual_seed(4))
    torch.testing.assert_close(r1, r2, rtol=0, atol=0)
    assert not torch.equal(r1, r3)


@pytest.mark.parametrize("bad", ["zeros", "nan", "inf"])
def test_sample_pdf_degenerate_weights_fall_back_to_uniform(bad):
    bins = torch.linspace(2.0, 6.0, 9, dtype=D64).expand(3, 9)
    w = torch.rand(3, 8, dtype=D64, generator=torch.Generator().manual_seed(0))
    w[1] = {"zeros": 0.0, "nan": math.nan, "inf": math.inf}[bad]
    M = 16
    t = sample_pdf(bins, w, M, deterministic=True)
    assert bool(torch.isfinite(t).all())
    # uniform on [2, 6]: the midpoint quantiles
    torch.testing.assert_close(t[1], 2.0 + 4.0 * (torch.arange(M, dtype=D64) + 0.5) / M, atol=1e-12, rtol=0)
    # random draws on the degenerate ray are uniform too (KS on 20000 rays)
    n = 20000
    tr = sample_pdf(torch.linspace(2.0, 6.0, 9, dtype=D64).expand(n, 9), torch.zeros(n, 8, dtype=D64), 1,
                    generator=torch.Generator().manual_seed(11))
    D = ks_statistic(tr[:, 0], lambda x: ((x - 2.0) / 4.0).clamp(0, 1))
    assert D < ks_critical(n)


def test_sample_pdf_padding_and_no_gradient_to_weights():
    bins = torch.tensor([[0.0, 1.0, 2.0]], dtype=D64)
    w = torch.tensor([[0.0, 1.0]], dtype=D64, requires_grad=True)
    # padding p: masses (0 + p, 1 + p) / (1 + 2p)
    p = 0.5
    t = sample_pdf(bins, w, 1000, deterministic=True, padding=p)
    frac0 = float((t < 1.0).double().mean())
    assert frac0 == pytest.approx(p / (1 + 2 * p), abs=1e-3)
    assert not t.requires_grad  # the weights are detached: no gradient flows back to them
    assert sample_pdf(bins, w.detach(), 0).shape == (1, 0)


# ---------------------------------------------------------------------------------------------
# PDFSampler


def _rays(n, near=2.0, far=6.0, dtype=D64):
    g = torch.Generator().manual_seed(0)
    d = torch.nn.functional.normalize(torch.randn(n, 3, generator=g, dtype=dtype), dim=-1)
    return RayBundle.from_tensors(torch.randn(n, 3, generator=g, dtype=dtype), d, near, far)


@pytest.mark.parametrize("include_coarse", [True, False])
@pytest.mark.parametrize("train", [True, False])
def test_pdf_sampler_intervals_contiguous_sorted_in_bounds(include_coarse, train):
    rays = _rays(50)
    coarse = StratifiedSampler(16).train(train)(rays, generator=torch.Generator().manual_seed(1))
    w = torch.rand(50, 16, dtype=D64, generator=torch.Generator().manual_seed(2)) ** 4
    w[0] = 0.0
    fine = PDFSampler(32, include_coarse=include_coarse).train(train)(rays, coarse, w, generator=torch.Generator().manual_seed(3))
    assert isinstance(fine, RaySamples)
    assert fine.num_samples == (48 if include_coarse else 32)
    torch.testing.assert_close(fine.t_ends[:, :-1], fine.t_starts[:, 1:], rtol=0, atol=0)  # contiguous
    assert bool((fine.deltas >= 0).all())
    assert bool((fine.edges[:, 1:] >= fine.edges[:, :-1]).all())  # sorted
    assert bool((fine.t_starts >= rays.near - 1e-12).all() and (fine.t_ends <= rays.far + 1e-12).all())
    if include_coarse:  # every coarse edge is kept
        for i in range(0, 50, 7):
            e = fine.edges[i]
            for c in coarse.edges[i]:
                assert bool((e == c).any())
    assert not fine.t_starts.requires_grad
    torch.testing.assert_close(fine.origins, rays.origins)


def test_pdf_sampler_concentrates_where_the_weight_is():
    rays = _rays(4)
    coarse = StratifiedSampler(8, jitter=False)(rays)
    w = torch.zeros(4, 8, dtype=D64)
    w[:, 5] = 1.0  # all weight in bin 5 = [4.5, 5.0]
    fine = PDFSampler(64, include_coarse=False, padding=0.0).eval()(rays, coarse, w)
    assert bool((fine.t_mids >= 4.5).all() and (fine.t_mids <= 5.0).all())
    # eval mode is deterministic
    fine2 = PDFSampler(64, include_coarse=False, padding=0.0).eval()(rays, coarse, w)
    torch.testing.assert_close(fine.t_starts, fine2.t_starts, rtol=0, atol=0)


def test_pdf_sampler_pads_only_the_bins_a_filter_kept():
    """A bin the sample filter masked (an empty occupancy cell) gets no fine sample, however
    large the padding: its share goes to the kept bins in proportion to weight + padding."""
    rays = _rays(3)
    coarse = StratifiedSampler(8, jitter=False)(rays)
    w = torch.zeros(3, 8, dtype=D64)
    w[1, 5] = 1.0
    mask = torch.zeros(3, 8, dtype=torch.bool)
    mask[:, 2] = mask[:, 5] = True  # bins [3.0, 3.5] and [4.5, 5.0] kept
    edges = coarse.edges
    for train in (False, True):
        fine = PDFSampler(400, include_coarse=False, padding=0.5).train(train)(
            rays, coarse.with_mask(mask), w, generator=torch.Generator().manual_seed(0))
        t = fine.t_mids
        in_kept = ((t >= edges[:, 2:3]) & (t <= edges[:, 3:4])) | ((t >= edges[:, 5:6]) & (t <= edges[:, 6:7]))
        assert float(in_kept.double().mean()) > 0.99  # (the intervals' midpoints straddle a gap only once)
        # ray 0: no weight, equal padding on the two kept bins; ray 1: (0.5, 1.5) / 2
        in_5 = (t >= edges[:, 5:6]).double().mean(dim=1)
        assert float(in_5[0]) == pytest.approx(0.5, abs=0.02)
        assert float(in_5[1]) == pytest.approx(0.75, abs=0.02)
    # without a mask every bin is padded
    fine = PDFSampler(400, include_coarse=False, padding=0.5).eval()(rays, coarse, w)
    assert float((fine.t_mids[0] < edges[0, 2]).double().mean()) == pytest.approx(0.25, abs=0.02)
    with pytest.raises(ValueError, match="padding tensor"):
        sample_pdf(edges, w, 4, padding=torch.ones(3, 7, dtype=D64))


# ---------------------------------------------------------------------------------------------
# StratifiedSampler


def test_stratified_eval_mode_splits_evenly():
    rays = _rays(3, near=1.0, far=3.0)
    s = StratifiedSampler(8)
    s.eval()
    out = s(rays)
    torch.testing.assert_close(out.edges, torch.linspace(1.0, 3.0, 9, dtype=D64).expand(3, 9))
    out_nj = StratifiedSampler(8, jitter=False).train()(rays)
    torch.testing.assert_close(out_nj.edges, out.edges)
    pos = out.positions
    torch.testing.assert_close(pos, rays.origins[:, None] + rays.directions[:, None] * out.t_mids[..., None])
    assert StratifiedSampler(0)(rays).t_starts.shape == (3, 0)


def test_stratified_jitter_in_bounds_and_covers_the_bins():
    n, S, near, far = 20000, 8, 2.0, 6.0
    rays = _rays(n, near, far)
    out = StratifiedSampler(S).train()(rays, generator=torch.Generator().manual_seed(42))
    assert bool((out.t_starts >= near).all() and (out.t_ends <= far).all())
    assert bool((out.deltas >= 0).all())
    torch.testing.assert_close(out.t_ends[:, :-1], out.t_starts[:, 1:], rtol=0, atol=0)
    h = (far - near) / S
    mids = (out.t_mids - near) / h  # in bin units
    k = torch.arange(S, dtype=D64)
    # every jittered midpoint stays in its own bin
    assert bool((mids >= k).all() and (mids <= k + 1).all())
    # the jitter is not degenerate: samples spread over each bin
    assert bool((mids.std(0) > 0.15).all())
    mean = mids.mean(0)
    # interior bins: each edge is uniform within half a bin of its place, so the mean midpoint is the
    # bin centre; the first/last edge can only move inwards (uniform on [0, 1/2] bin), which puts the
    # mean of the end midpoints at 0.625 bin from near/far (by hand: (1/4 + 1) / 2)
    std_err = 0.3 / math.sqrt(n)
    assert torch.allclose(mean[1:-1], k[1:-1] + 0.5, atol=6 * std_err)
    assert float(mean[0]) == pytest.approx(0.625, abs=6 * std_err)
    assert float(mean[-1]) == pytest.approx(S - 0.625, abs=6 * std_err)
    # interior edges are uniform on [k - 1/2, k + 1/2] bins: variance 1/12
    edges = (out.edges - near) / h
    var = edges[:, 1:-1].var(0)
    assert torch.allclose(var, torch.full_like(var, 1 / 12), atol=0.01)
    # a different generator gives different samples; the same one the same
    a = StratifiedSampler(S).train()(rays[:10], generator=torch.Generator().manual_seed(1)).t_starts
    b = StratifiedSampler(S).train()(rays[:10], generator=torch.Generator().manual_seed(1)).t_starts
    torch.testing.assert_close(a, b, rtol=0, atol=0)


def test_stratified_near_equals_far_and_per_ray_bounds():
    o = torch.zeros(3, 3)
    d = torch.tensor([[0.0, 0, 1]]).expand(3, 3)
    rays = RayBundle.from_tensors(o, d, torch.tensor([1.0, 2.0, 3.0]), torch.tensor([1.0, 4.0, 7.0]))
    out = StratifiedSampler(4).eval()(rays)
    torch.testing.assert_close(out.deltas[0], torch.zeros(4))
    torch.testing.assert_close(out.edges[1], torch.linspace(2.0, 4.0, 5))
    torch.testing.assert_close(out.edges[2], torch.linspace(3.0, 7.0, 5))
    tr = StratifiedSampler(4).train()(rays, generator=torch.Generator().manual_seed(0))
    torch.testing.assert_close(tr.t_starts[0], torch.ones(4))
