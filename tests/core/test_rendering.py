r"""Volume rendering against closed forms, and the renderer's outputs / options.

Scenes (rays along +z from the origin, [near, far] = [2, 6], density as a function of t):

* slab: sigma = s on [a, b], 0 elsewhere. Opacity ``1 - e^{-sL}`` (L = b - a); expected depth
  (unnormalised, sum w t) ``a (1 - e^{-sL}) + (1 - e^{-sL}) / s - L e^{-sL}``.
* Gaussian blob: sigma(t) = A exp(-(t - mu)^2 / (2 r^2)). Optical depth from n to t is
  ``tau(t) = A r sqrt(pi/2) [erf((t - mu)/(r sqrt2)) - erf((n - mu)/(r sqrt2))]`` (closed form via
  math.erf), opacity ``1 - exp(-tau(f))``; the expected depth integral ``int t sigma T dt`` has no
  closed form, but integrating by parts gives ``f (1 - T(f)) - int_n^f (1 - T(t)) dt`` with the
  closed-form T: a 1e6-point float64 composite-Simpson integral of a smooth function (error ~1e-15).

The toolkit's quadrature (StratifiedSampler in eval mode, density at interval midpoints,
volume_weights, render_*) must converge to these as S grows.
"""

from __future__ import annotations

import math

import pytest
import torch

import toolkit.rendering as rendering
from toolkit.rays import RayBundle
from toolkit.rendering import VolumeRenderer, render_depth, render_opacity, render_rgb, volume_weights
from toolkit.samplers import StratifiedSampler

D64 = torch.float64
NEAR, FAR = 2.0, 6.0
SLAB = dict(a=3.3, b=4.1, s=2.0)
BLOB = dict(A=3.0, mu=4.0, r=0.3)


def slab_sigma(t, a=SLAB["a"], b=SLAB["b"], s=SLAB["s"]):
    return torch.where((t >= a) & (t <= b), torch.full_like(t, s), torch.zeros_like(t))


def slab_truth(a=SLAB["a"], b=SLAB["b"], s=SLAB["s"]):
    L = b - a
    e = math.exp(-s * L)
    return 1 - e, a * (1 - e) + (1 - e) / s - L * e


def blob_sigma(t, A=BLOB["A"], mu=BLOB["mu"], r=BLOB["r"]):
    return A * torch.exp(-((t - mu) ** 2) / (2 * r * r))


def blob_tau(t, A=BLOB["A"], mu=BLOB["mu"], r=BLOB["r"], n=NEAR):
    k = A * r * math.sqrt(math.pi / 2)
    return k * (torch.erf((t - mu) / (r * math.sqrt(2))) - math.erf((n - mu) / (r * math.sqrt(2))))


def blob_truth(m=1_000_000):
    k = BLOB["A"] * BLOB["r"] * math.sqrt(math.pi / 2)
    s2 = BLOB["r"] * math.sqrt(2)
    opacity = 1 - math.exp(-k * (math.erf((FAR - BLOB["mu"]) / s2) - math.erf((NEAR - BLOB["mu"]) / s2)))
    t = torch.linspace(NEAR, FAR, m + 1, dtype=D64)  # m even: composite Simpson
    g = 1 - torch.exp(-blob_tau(t))
    h = (FAR - NEAR) / m
    integral = h / 3 * (g[0] + g[-1] + 4 * g[1:-1:2].sum() + 2 * g[2:-1:2].sum())
    depth = FAR * opacity - float(integral)
    return opacity, depth


def _rays(n=1, dtype=D64):
    return RayBundle.from_tensors(
        torch.zeros(n, 3, dtype=dtype), torch.tensor([[0.0, 0.0, 1.0]], dtype=dtype).expand(n, 3), NEAR, FAR
    )


def render_scene(sigma_fn, S, dtype=D64):
    samples = StratifiedSampler(S).eval()(_rays(1, dtype))
    w = volume_weights(sigma_fn(samples.t_mids), samples.deltas)
    return float(render_opacity(w)), float(render_depth(w, samples.t_mids)), samples, w


SIZES = [8, 16, 32, 64, 128, 256, 512, 1024]


def test_truths_sanity():
    """The closed forms agree with each other in limits (guards the references themselves)."""
    # slab: a very dense slab is opaque and its depth tends to a
    op, dep = slab_truth(s=1e6)
    assert op == pytest.approx(1.0) and dep == pytest.approx(SLAB["a"], abs=1e-5)
    # a faint slab: opacity ~ s L, depth ~ s L (a + b) / 2
    # (first order in s L; s not tiny, the closed form cancels catastrophically as s -> 0)
    op, dep = slab_truth(s=1e-3)
    L = SLAB["b"] - SLAB["a"]
    assert op == pytest.approx(1e-3 * L, rel=1e-3) and dep == pytest.approx(1e-3 * L * (SLAB["a"] + SLAB["b"]) / 2, rel=1e-3)
    # blob: opacity ~ 1 - exp(-A r sqrt(2 pi)) (the Gaussian lies well inside [2, 6])
    op, dep = blob_truth(m=20000)
    assert op == pytest.approx(1 - math.exp(-BLOB["A"] * BLOB["r"] * math.sqrt(2 * math.pi)), rel=1e-9)
    assert NEAR * op < dep < BLOB["mu"] * op  # the front half is weighted more


@pytest.mark.parametrize("scene", ["slab", "blob"])
def test_quadrature_converges_to_closed_form(scene):
    if scene == "slab":
        sigma_fn, (op_true, dep_true) = slab_sigma, slab_truth()
    else:
        sigma_fn, (op_true, dep_true) = blob_sigma, blob_truth()
    err_op, err_dep = [], []
    for S in SIZES:
        op, dep, samples, w = render_scene(sigma_fn, S)
        assert samples.num_samples == S
        err_op.append(abs(op - op_true))
        err_dep.append(abs(dep - dep_true))
    # converges: at 1024 samples at least 10x better than at 16
    assert err_op[-1] < err_op[1] / 10, err_op
    assert err_dep[-1] < err_dep[1] / 10, err_dep
    # monotone trend: over each factor 4 in S the error drops (the slab's O(1/S) boundary error
    # oscillates with where a, b fall inside a bin, so consecutive doublings may not)
    for errs in (err_op, err_dep):
        for i in range(len(SIZES) - 2):
            assert errs[i + 2] < errs[i] * 1.01 or errs[i + 2] < 1e-9, errs
    # and the final accuracy is good in absolute terms
    assert err_op[-1] < 2e-3 and err_dep[-1] < 1e-2
    if scene == "blob":  # smooth density: midpoint quadrature is second order
        assert err_op[-1] < 1e-5 and err_dep[-1] < 1e-4


def test_uniform_medium_matches_closed_form_exactly():
    """Constant density over all of [near, far]: the quadrature is exact for any S."""
    s = 0.7
    L = FAR - NEAR
    op_true = 1 - math.exp(-s * L)
    dep_true = NEAR * op_true + op_true / s - L * math.exp(-s * L)
    for S in (1, 3, 8):
        samples = StratifiedSampler(S).eval()(_rays())
        w = volume_weights(torch.full((1, S), s, dtype=D64), samples.deltas)
        assert float(render_opacity(w)) == pytest.approx(op_true, abs=1e-14)
        # weights are exact per interval; the depth uses the interval midpoints (midpoint rule)
        exact_w = torch.tensor([math.exp(-s * (NEAR + i * L / S - NEAR)) * (1 - math.exp(-s * L / S)) for i in range(S)], dtype=D64)
        torch.testing.assert_close(w[0], exact_w, atol=1e-14, rtol=0)
    w = volume_weights(torch.full((1, 4096), s, dtype=D64), StratifiedSampler(4096).eval()(_rays()).deltas)
    t = StratifiedSampler(4096).eval()(_rays()).t_mids
    assert float(render_depth(w, t)) == pytest.approx(dep_true, abs=1e-6)


def test_volume_weights_by_hand():
    sig = torch.tensor([[0.5, 0.0, 2.0, 1.0]], dtype=D64)
    dl = torch.tensor([[1.0, 3.0, 0.25, 2.0]], dtype=D64)
    tau = [0.5, 0.0, 0.5, 2.0]
    T, ref = 1.0, []
    for x in tau:
        ref.append(T * (1 - math.exp(-x)))
        T *= math.exp(-x)
    torch.testing.assert_close(volume_weights(sig, dl), torch.tensor([ref], dtype=D64), atol=1e-15, rtol=0)
    # negative densities count as zero
    torch.testing.assert_close(volume_weights(-sig, dl), torch.zeros(1, 4, dtype=D64))
    # leading shapes
    assert volume_weights(torch.rand(2, 3, 5), torch.rand(2, 3, 5)).shape == (2, 3, 5)


# ---------------------------------------------------------------------------------------------
# colour, background, outputs


def test_colour_with_background_blend_against_closed_form():
    samples = StratifiedSampler(1024).eval()(_rays(2))
    sig = slab_sigma(samples.t_mids)
    w = volume_weights(sig, samples.deltas)
    c = torch.tensor([0.9, 0.2, 0.4], dtype=D64)
    rgbs = c.expand(2, 1024, 3)
    op_true, _ = slab_truth()
    bg = torch.tensor([0.0, 1.0, 0.5], dtype=D64)
    rgb = render_rgb(w, rgbs, background=bg)
    torch.testing.assert_close(rgb, (op_true * c + (1 - op_true) * bg).expand(2, 3), atol=2e-3, rtol=0)
    # no background: black, nothing added
    torch.testing.assert_close(render_rgb(w, rgbs), (op_true * c).expand(2, 3), atol=2e-3, rtol=0)
    # per-ray backgrounds
    bgs = torch.tensor([[1.0, 1.0, 1.0], [0.0, 0.0, 0.0]], dtype=D64)
    out = render_rgb(w, rgbs, background=bgs)
    torch.testing.assert_close(out[0], op_true * c + (1 - op_true), atol=2e-3, rtol=0)
    torch.testing.assert_close(out[1], op_true * c, atol=2e-3, rtol=0)
    # a colour that varies along the ray: sum w c by hand
    rgbs2 = torch.stack([samples.t_mids / FAR, 1 - samples.t_mids / FAR, torch.zeros_like(samples.t_mids)], -1)
    ref = (w[..., None] * rgbs2).sum(-2)
    torch.testing.assert_close(render_rgb(w, rgbs2), ref)


def test_empty_ray_shows_background_and_opaque_ray_hides_it():
    samples = StratifiedSampler(16).eval()(_rays(2))
    sig = torch.stack([torch.zeros(16, dtype=D64), torch.full((16,), 1e10, dtype=D64)])
    out = VolumeRenderer(background=(0.1, 0.2, 0.3))(sig, torch.ones(2, 16, 3, dtype=D64), samples, outputs=("rgb", "opacity", "depth"))
    torch.testing.assert_close(out["rgb"][0], torch.tensor([0.1, 0.2, 0.3], dtype=D64))
    torch.testing.assert_close(out["rgb"][1], torch.ones(3, dtype=D64))
    assert out["opacity"].flatten().tolist() == [0.0, 1.0]
    # opaque from the start: depth = first midpoint
    assert float(out["depth"][1]) == pytest.approx(NEAR + 0.5 * (FAR - NEAR) / 16)
    # call-time background overrides the default
    out2 = VolumeRenderer(background=(0.1, 0.2, 0.3))(sig, torch.ones(2, 16, 3, dtype=D64), samples, background=torch.tensor([1.0, 0.0, 0.0]))
    torch.testing.assert_close(out2["rgb"][0], torch.tensor([1.0, 0.0, 0.0], dtype=D64))


def test_renderer_computes_only_requested_outputs(monkeypatch):
    samples = StratifiedSampler(8).eval()(_rays(3))
    sig = torch.rand(3, 8, dtype=D64)
    r = VolumeRenderer()

    def boom(*a, **k):
        raise AssertionError("render_rgb must not run for a depth-only render")

    monkeypatch.setattr(rendering, "render_rgb", boom)
    out = r(sig, None, samples, outputs=("depth",))
    assert set(out) == {"depth"} and out["depth"].shape == (3, 1)
    out = r(sig, None, samples, outputs=("opacity", "weights"))
    assert set(out) == {"opacity", "weights"} and out["weights"].shape == (3, 8)
    monkeypatch.undo()

    def boom_depth(*a, **k):
        raise AssertionError("render_depth must not run for an rgb-only render")

    monkeypatch.setattr(rendering, "render_depth", boom_depth)
    out = r(sig, torch.rand(3, 8, 3, dtype=D64), samples, outputs=("rgb",))
    assert set(out) == {"rgb"}
    monkeypatch.undo()
    with pytest.raises(ValueError, match="rgbs"):
        r(sig, None, samples, outputs=("rgb",))
    with pytest.raises(ValueError, match="unknown outputs"):
        r(sig, None, samples, outputs=("normals",))
    # precomputed weights are used as given
    w = torch.full((3, 8), 0.1, dtype=D64)
    out = r(sig, None, samples, outputs=("opacity",), weights=w)
    torch.testing.assert_close(out["opacity"], torch.full((3, 1), 0.8, dtype=D64))


def test_acc_thresh_masking_and_normalised_depth():
    # three rays: a faint slab (opacity ~0.16), a medium one, a dense one
    samples = StratifiedSampler(1024).eval()(_rays(3))
    strengths = [0.22, 1.0, 50.0]
    sig = torch.stack([slab_sigma(samples.t_mids[i], s=s) for i, s in enumerate(strengths)])
    w = volume_weights(sig, samples.deltas)
    truths = [slab_truth(s=s) for s in strengths]
    op = render_opacity(w)[:, 0]
    assert float(op[0]) < 0.3 < float(op[1])
    raw = render_depth(w, samples.t_mids)[:, 0]
    norm = render_depth(w, samples.t_mids, normalize=True)[:, 0]
    for i, (o, d) in enumerate(truths):
        assert float(raw[i]) == pytest.approx(d, abs=1e-2)
        assert float(norm[i]) == pytest.approx(d / o, abs=1e-2)  # E[t | hit]
    # normalised depth of a dense slab sits at its front face
    assert float(norm[2]) == pytest.approx(SLAB["a"] + 1 / 50.0, abs=1e-2)
    masked = render_depth(w, samples.t_mids, normalize=True, acc_thresh=0.3, fill=-1.0)[:, 0]
    assert float(masked[0]) == -1.0
    torch.testing.assert_close(masked[1:], norm[1:])
    # through the renderer with its defaults
    out = VolumeRenderer(depth_normalize=True, acc_thresh=0.3)(sig, None, samples, outputs=("depth",))
    assert float(out["depth"][0]) == 0.0
    torch.testing.assert_close(out["depth"][1:, 0], norm[1:])


def test_fully_transparent_ray_normalised_depth_is_finite():
    samples = StratifiedSampler(8).eval()(_rays(1))
    w = volume_weights(torch.zeros(1, 8, dtype=D64), samples.deltas)
    d = render_depth(w, samples.t_mids, normalize=True)
    assert bool(torch.isfinite(d).all()) and float(d) == 0.0


@pytest.mark.parametrize("packed", [False, True])
def test_weights_and_termination_agree_with_the_two_kernels(packed):
    """One cumulative sum gives volume_weights and transmittance_mask; the kept weights are those of the kept samples alone."""
    g = torch.Generator().manual_seed(5)
    sig = torch.rand(6, 20, generator=g, dtype=torch.float64) * 8
    sig[2] = 0.0  # a ray that never terminates
    sig[3, 4] = 1e10  # one that stops at its 5th sample
    dl = torch.rand(6, 20, generator=g, dtype=torch.float64) * 0.3
    if packed:
        ray_idx = torch.arange(6).repeat_interleave(20)
        args = (sig.reshape(-1), dl.reshape(-1), 1e-3, ray_idx, 6)
    else:
        args = (sig, dl, 1e-3)
    w, keep = rendering.weights_and_termination(*args, **({"fused": False} if packed else {}))  # the PyTorch code
    torch.testing.assert_close(w, volume_weights(args[0], args[1], *args[3:]), rtol=0, atol=0)
    assert torch.equal(keep, rendering.transmittance_mask(*args))
    assert 0 < int(keep.sum()) < keep.numel() and bool(keep.view(6, 20)[2].all()) and int(keep.view(6, 20)[3].sum()) == 5
    for r in range(6):  # a prefix per ray, whose weights do not depend on what was dropped behind it
        k = keep.view(6, 20)[r]
        n = int(k.sum())
        assert bool(k[:n].all())
        torch.testing.assert_close(w.view(6, 20)[r, :n], volume_weights(sig[r, :n], dl[r, :n]), rtol=1e-12, atol=1e-15)
