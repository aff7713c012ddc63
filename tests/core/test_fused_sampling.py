"""The fused corner and candidate kernels (toolkit.kernels_sampling) against the PyTorch reference.

The kernels run the reference's arithmetic operation for operation (a fused multiply-add exactly
where ``torch.addcmul`` uses one), so indices, masks and the kept samples are compared exactly and
the floats to float tolerance (in practice they are bitwise equal). Then a VoxelModel forward and
backward, train and eval mode, with the fused kernels and with ``TOOLKIT_FUSED_KERNELS=0``.
"""

from __future__ import annotations

import pytest
import torch

from toolkit import kernels
from toolkit import kernels_sampling as KS
from toolkit.encodings import grid_corners
from toolkit.fields import VoxelField
from toolkit.models.voxel import VOXEL_DEFAULTS, build_voxel_model
from toolkit.occupancy import OccupancyGrid, intersect_aabb
from toolkit.rays import RayBundle
from toolkit.samplers import StratifiedSampler

BOX = [-1.0, -1.2, -0.8, 1.0, 1.2, 0.8]


@pytest.fixture
def reference(monkeypatch):
    """A function that runs ``fn`` with the fused kernels off (``TOOLKIT_FUSED_KERNELS=0``)."""
    monkeypatch.delenv("TOOLKIT_FUSED_KERNELS", raising=False)

    def run(fn, *args, **kw):
        monkeypatch.setenv("TOOLKIT_FUSED_KERNELS", "0")
        try:
            return fn(*args, **kw)
        finally:
            monkeypatch.delenv("TOOLKIT_FUSED_KERNELS")

    return run


def _close(a, b, rtol):
    assert a.shape == b.shape and a.dtype == b.dtype
    if b.numel():
        err, scale = float((a - b).abs().max()), float(b.abs().max())
        assert err <= rtol * scale + 1e-12, f"max error {err:.3g} against a scale {scale:.3g}"


def _rtol(dtype):
    return 1e-6 if dtype == torch.float32 else 1e-14


def _points(res, dtype, seed=0):
    """Random points, points on cell boundaries, on the box faces and outside [0, 1]."""
    g = torch.Generator().manual_seed(seed)
    rand = torch.rand(2000, 3, generator=g, dtype=dtype)
    steps = torch.tensor([r - 1 for r in res], dtype=dtype)
    on_vertices = torch.randint(0, 64, (500, 3), generator=g).to(dtype) % (steps + 1) / steps
    faces = rand[:300].clone()
    faces[:100, 0], faces[100:200, 1], faces[200:, 2] = 0.0, 1.0, 1.0
    outside = torch.rand(300, 3, generator=g, dtype=dtype) * 3.0 - 1.0
    return torch.cat([rand, on_vertices, faces, outside, torch.tensor([[0.0, 0, 0], [1.0, 1, 1]], dtype=dtype)])


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
@pytest.mark.parametrize("res", [(5, 7, 3), (2, 2, 2), (16, 16, 16)])
def test_grid_corners_fused_equals_reference(ext, reference, dtype, res):
    x = _points(res, dtype)
    idx, w = grid_corners(x, res)
    ref_idx, ref_w = reference(grid_corners, x, res)
    assert idx.dtype == torch.int64 and torch.equal(idx, ref_idx)
    _close(w, ref_w, _rtol(dtype))
    assert KS.grid_corners3(x, res) is not None  # the fused kernel ran above


def test_grid_corners_no_points_and_the_gradient_rule(ext, reference):
    idx, w = grid_corners(torch.zeros(0, 3), (5, 7, 3))
    assert idx.shape == (0, 8) and w.shape == (0, 8) and w.dtype == torch.float32
    x = torch.rand(10, 3, requires_grad=True)  # a gradient to x is needed: the reference runs
    assert KS.grid_corners3(x, (5, 7, 3)) is None
    _, w = grid_corners(x, (5, 7, 3))
    assert w.grad_fn is not None
    w.sum().backward()
    assert x.grad is not None
    with torch.no_grad():
        assert KS.grid_corners3(x, (5, 7, 3)) is not None
    assert KS.grid_corners3(torch.rand(6, 3)[::2], (5, 7, 3)) is None  # not contiguous


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_voxel_lookup_fused_equals_reference(ext, reference, dtype):
    field = VoxelField(BOX, resolution=(9, 12, 5)).to(dtype)
    g = torch.Generator().manual_seed(1)
    pos = (torch.rand(5000, 3, generator=g, dtype=dtype) * 2.6 - 1.3) * torch.tensor([1.0, 1.2, 0.8], dtype=dtype)
    got, ref = field.lookup(pos), reference(field.lookup, pos)
    assert torch.equal(got[0], ref[0]) and torch.equal(got[2], ref[2]) and not bool(got[2].all())
    _close(got[1], ref[1], _rtol(dtype))


def _rays(N, dtype, seed):
    """Rays through, beside and from inside the box, axis-parallel ones and zero-length ones."""
    g = torch.Generator().manual_seed(seed)
    o = torch.rand(N, 3, generator=g, dtype=dtype) * 6.0 - 3.0
    o[::5] = torch.rand(o[::5].shape, generator=g, dtype=dtype) * 1.6 - 0.8  # start inside the box
    d = torch.nn.functional.normalize(torch.randn(N, 3, generator=g, dtype=dtype), dim=-1)
    d[::7, 0] = 0.0
    d[::11, 1:] = 0.0
    near = torch.rand(N, 1, generator=g, dtype=dtype) * 0.5
    far = near + torch.rand(N, 1, generator=g, dtype=dtype) * 6.0
    far[::13] = near[::13]  # zero length
    return RayBundle.from_tensors(o, d, near, far)


def _grid(R, dtype, skip_empty=True, seed=2):
    occ = OccupancyGrid(BOX, resolution=R).to(dtype)
    occ.occupied.copy_(torch.rand(R, R, R, generator=torch.Generator().manual_seed(seed)) < 0.3)
    occ.skip_empty = skip_empty
    return occ


def _reference_chain(rays, occ, S, jitter, seed):
    """VoxelModel's reference candidate pass: the crossing rays, the sampler, the filter, the kept samples."""
    gen = torch.Generator().manual_seed(seed)
    hit = intersect_aabb(rays, occ.aabb)[1][:, 0]
    sub = rays[hit.nonzero().squeeze(1)]
    samples = StratifiedSampler(S).train(jitter)(sub, generator=gen)
    _, samples = occ(sub, samples)
    flat = samples.mask.reshape(-1).nonzero().squeeze(1)
    edges, row = samples.edges.reshape(-1), flat.div(S, rounding_mode="floor")
    return sub, gen, flat, edges[flat + row], edges[flat + row + 1]


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
@pytest.mark.parametrize("S", [1, 7, 192])
@pytest.mark.parametrize("jitter", [False, True])
@pytest.mark.parametrize("skip_empty", [True, False])
def test_candidates_equal_the_reference_chain(ext, dtype, S, jitter, skip_empty):
    rays, occ = _rays(3000, dtype, seed=S), _grid(16, dtype, skip_empty)
    sub, gen, flat, t0, t1 = _reference_chain(rays, occ, S, jitter, seed=5)
    assert 0 < flat.numel() <= sub.shape[0] * S
    gen2 = torch.Generator().manual_seed(5)
    r = torch.rand(sub.shape[0], S + 1, dtype=dtype, generator=gen2) if jitter else None
    got = KS.sample_candidates(sub.origins, sub.directions, sub.near, sub.far, occ.aabb, occ.occupied, S, r, skip_empty)
    assert torch.equal(got[0], flat)  # the same samples, in the same order
    _close(got[1], t0, _rtol(dtype))
    _close(got[2], t1, _rtol(dtype))
    assert torch.equal(gen.get_state(), gen2.get_state())  # the same random draws
    # packed: the ray and sample indices, midpoints, lengths and positions VoxelModel reads
    ray, k, mid, delta, pos = KS.sample_candidates(sub.origins, sub.directions, sub.near, sub.far, occ.aabb,
                                                   occ.occupied, S, r, skip_empty, packed=True)
    assert torch.equal(ray * S + k, flat) and bool((k < S).all())
    _close(mid, 0.5 * (t0 + t1), _rtol(dtype))
    _close(delta, t1 - t0, _rtol(dtype))
    _close(pos, torch.addcmul(sub.origins[ray], sub.directions[ray], mid[:, None]), _rtol(dtype))


def test_candidates_on_every_ray_and_edge_cases(ext):
    """Without the crossing rays picked first (eval): rays that miss keep nothing; no rays; a uint8 grid."""
    rays, occ = _rays(2000, torch.float32, seed=3), _grid(32, torch.float32)
    sub, _, flat, t0, _ = _reference_chain(rays, occ, 64, False, seed=0)
    crossing = intersect_aabb(rays, occ.aabb)[1][:, 0].nonzero().squeeze(1)
    got = KS.sample_candidates(rays.origins, rays.directions, rays.near, rays.far, occ.aabb, occ.occupied, 64)
    assert torch.equal(got[0], crossing[flat // 64] * 64 + flat % 64)
    _close(got[1], t0, 1e-6)
    as_bytes = KS.sample_candidates(rays.origins, rays.directions, rays.near, rays.far, occ.aabb,
                                    occ.occupied.to(torch.uint8), 64)
    assert torch.equal(as_bytes[0], got[0])
    none = KS.sample_candidates(rays.origins[:0], rays.directions[:0], rays.near[:0], rays.far[:0], occ.aabb, occ.occupied, 8)
    assert [t.shape for t in none] == [(0,)] * 3
    with pytest.raises(ValueError, match="num_samples"):
        KS.sample_candidates(rays.origins, rays.directions, rays.near, rays.far, occ.aabb, occ.occupied, 0)


def _model(dtype=torch.float32, **kw):
    cfg = dict(VOXEL_DEFAULTS, resolution=16, occupancy_resolution=8, num_samples=48, coarse_resolution=16,
               upsample_steps=[], sparsity_weight=0.01, **kw)
    model = build_voxel_model(cfg).to(dtype)
    g = torch.Generator().manual_seed(0)
    with torch.no_grad():
        for p in model.field.parameters():
            p.copy_(torch.randn(p.shape, generator=g, dtype=dtype) * 2.0)
        model.sample_filter.occupied.copy_(torch.rand(8, 8, 8, generator=g) < 0.5)
    return model


def _model_pass(model, rays, outputs, seed=0):
    model.zero_grad(set_to_none=True)
    out = model(rays, outputs=outputs, generator=torch.Generator().manual_seed(seed))
    loss = sum((v * torch.linspace(0.5, 1.5, v.numel(), dtype=v.dtype).view(v.shape)).sum() for v in out.values())
    loss.backward()
    grads = {n: p.grad.clone() for n, p in model.named_parameters() if p.grad is not None}
    return {k: v.detach() for k, v in out.items()}, grads, model.evaluations


@pytest.mark.parametrize("train", [True, False])
@pytest.mark.parametrize("kw", [{}, dict(sh_degree=1), dict(early_stop_eps=0.0)])
def test_voxel_model_fused_equals_reference(ext, reference, monkeypatch, train, kw):
    model = _model(**kw).train(train)
    calls = []
    real = KS.sample_candidates
    monkeypatch.setattr(KS, "sample_candidates", lambda *a, **k: calls.append(1) or real(*a, **k))
    rays = _rays(1500, torch.float32, seed=7)
    outputs = ("rgb", "depth", "opacity", "weights")
    got = _model_pass(model, rays, outputs)
    assert calls == [1]
    ref = reference(_model_pass, model, rays, outputs)
    assert calls == [1]
    assert got[2] == ref[2] > 0  # the same samples evaluated
    assert got[0].keys() == ref[0].keys() and ("sparsity" in got[0]) == train
    for name in ref[0]:
        _close(got[0][name], ref[0][name], 1e-5)
    assert got[1].keys() == ref[1].keys() and len(ref[1]) >= 2
    for name in ref[1]:
        _close(got[1][name], ref[1][name], 1e-5)


def test_voxel_model_float64_and_the_rays_gradient(ext, reference):
    model = _model(torch.float64).train()
    rays = _rays(600, torch.float64, seed=8)
    got, ref = _model_pass(model, rays, ("rgb",)), reference(_model_pass, model, rays, ("rgb",))
    for name in ref[1]:
        _close(got[1][name], ref[1][name], 1e-12)
    # rays that need a gradient (pose refinement): the reference runs and the rays get one
    o = rays.origins.clone().requires_grad_()
    out = model(RayBundle.from_tensors(o, rays.directions, rays.near, rays.far), generator=torch.Generator().manual_seed(0))
    out["rgb"].sum().backward()
    assert o.grad is not None and bool(o.grad.abs().sum() > 0)


def test_voxel_model_without_skipping_and_with_the_sampling_kernels_off(ext, reference, monkeypatch):
    model = _model().eval()
    model.sample_filter.skip_empty = False
    rays = _rays(800, torch.float32, seed=9)
    got, ref = _model_pass(model, rays, ("rgb", "depth")), reference(_model_pass, model, rays, ("rgb", "depth"))
    for name in ref[0]:
        _close(got[0][name], ref[0][name], 1e-5)
    monkeypatch.setattr(KS, "FUSED", False)  # the gather kernel alone
    assert KS.grid_corners3(torch.rand(4, 3), (3, 3, 3)) is None
    alone = _model_pass(model, rays, ("rgb", "depth"))
    for name in ref[0]:
        _close(alone[0][name], ref[0][name], 1e-5)


def test_a_failed_build_runs_the_reference(monkeypatch, reference):
    def fail():
        raise RuntimeError("Ninja is required to load C++ extensions")

    model, rays = _model().eval(), _rays(500, torch.float32, seed=10)
    kernels._reset()
    monkeypatch.setattr(kernels, "_build", fail)
    try:
        with pytest.warns(RuntimeWarning, match="could not build the fused CPU kernels"):
            got = _model_pass(model, rays, ("rgb",))
        assert KS.grid_corners3(torch.rand(4, 3), (3, 3, 3)) is None
        assert not KS.can_sample(rays.origins, rays.directions, rays.near, rays.far, model.sample_filter.occupied)
        ref = reference(_model_pass, model, rays, ("rgb",))
    finally:
        kernels._reset()
    for name in ref[0]:
        assert torch.equal(got[0][name], ref[0][name])
