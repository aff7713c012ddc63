"""The fast field and model: preset, shapes, stability (stiff densities, bfloat16), hooks, checkpoints."""

from __future__ import annotations

import json

import pytest
import torch
from torch.nn import functional as F

from toolkit.encodings import spherical_harmonics
from toolkit.fields import VoxelField
from toolkit.models import VOXEL_DEFAULTS, build_voxel_model
from toolkit.models import MODEL_PRESETS, build_model, model_config
from toolkit.rays import RayBundle

TINY = {"model": "fast", "resolution": 16, "occupancy_resolution": 8, "num_samples": 32}


def _rays(n=64, seed=0):
    g = torch.Generator().manual_seed(seed)
    d = F.normalize(torch.randn(n, 3, generator=g) * 0.1 + torch.tensor([0.0, 0.0, 1.0]), dim=-1)
    o = torch.tensor([0.0, 0.0, -4.0]).expand(n, 3)
    return RayBundle.from_tensors(o, d, 2.0, 6.0)


def test_preset_is_registered_with_json_training_keys():
    cfg = model_config("fast")
    assert "fast" in MODEL_PRESETS
    for key in ("batch_rays", "lr", "lr_final", "num_samples", "background", "aabb", "resolution"):
        assert key in cfg
    assert cfg["background"] is None
    json.dumps(VOXEL_DEFAULTS)
    with pytest.raises(ValueError, match="resolution"):
        build_model(dict(TINY, resolution=1))
    with pytest.raises(ValueError, match="aabb"):
        build_model(dict(TINY, aabb=[0, 0, 0, 0, 0, 0]))


@pytest.mark.parametrize("sh_degree", [0, 1, 2])
def test_model_outputs_and_shapes(sh_degree):
    model = build_model(dict(TINY, sh_degree=sh_degree))
    out = model(_rays(), outputs=("rgb", "depth", "opacity", "weights"))
    assert out["rgb"].shape == (64, 3) and out["depth"].shape == (64, 1) and out["opacity"].shape == (64, 1)
    assert out["weights"].shape == (64, 32)
    assert bool((out["rgb"] >= 0).all() and (out["rgb"] <= 1).all())
    assert torch.allclose(out["weights"].sum(-1, keepdim=True), out["opacity"], atol=1e-5)


def test_matches_the_generic_path():
    """The fused forward renders what sampler -> occupancy filter -> query_field -> renderer renders."""
    torch.manual_seed(0)
    model = build_model(dict(TINY, sh_degree=1)).eval()
    with torch.no_grad():
        model.field.density_grid.table.normal_(0.0, 3.0)
        model.field.color_grid.table.normal_(0.0, 1.0)
    rays = _rays(32)
    fused = model(rays, outputs=("rgb", "depth", "opacity"))
    flat = rays.flatten()
    samples = model.sampler(flat)
    clipped, samples = model.sample_filter(flat, samples, density_fn=model.field.density)
    generic = model.render_pass(model.field, clipped, samples, ("rgb", "depth", "opacity"), None)
    for k in ("rgb", "depth", "opacity"):
        torch.testing.assert_close(fused[k], generic[k], atol=1e-5, rtol=1e-4)


@pytest.mark.parametrize("raw", [-2.0, 0.0])  # early termination drops 3 % / 81 % of the samples
def test_matches_the_generic_path_whether_few_or_many_samples_terminate(raw):
    """Colour is read for the samples early termination keeps: the same render, and the sparsity term over them."""
    model = build_model(dict(TINY, sh_degree=1))
    with torch.no_grad():
        model.field.density_grid.table.fill_(raw).add_(torch.randn_like(model.field.density_grid.table) * 0.1)
        model.field.color_grid.table.normal_(0.0, 1.0)
    rays = _rays(32)
    outputs = ("rgb", "depth", "opacity", "weights")
    model.eval()
    fused = model(rays, outputs=outputs)
    samples = model.sampler(rays)
    clipped, samples = model.sample_filter(rays, samples, density_fn=model.field.density)
    generic = model.render_pass(model.field, clipped, samples, outputs, None)
    for k in outputs:
        torch.testing.assert_close(fused[k], generic[k], atol=1e-5, rtol=1e-4)
    # the sparsity term: the mean opacity of the samples early termination keeps
    model.train()
    model.sampler.jitter = False
    out = model(rays, outputs=("rgb",))
    tau = model.field.density(clipped.origins[:, None] + clipped.directions[:, None] * samples.t_mids[..., None]) * samples.deltas
    alpha = -torch.expm1(-tau)[samples.mask]
    torch.testing.assert_close(out["sparsity"], alpha.mean(), atol=1e-6, rtol=1e-5)


def test_matches_the_generic_path_when_some_rays_miss_the_box():
    """Rays that miss the box are left out of sampling: the others render (weights included) as the generic path does."""
    torch.manual_seed(1)
    model = build_model(dict(TINY, aabb=[-0.6, -0.6, -0.6, 0.6, 0.6, 0.6])).eval()
    with torch.no_grad():
        model.field.density_grid.table.normal_(0.0, 3.0)
        model.field.color_grid.table.normal_(0.0, 1.0)
    g = torch.Generator().manual_seed(3)
    d = F.normalize(torch.randn(48, 3, generator=g) * 0.25 + torch.tensor([0.0, 0.0, 1.0]), dim=-1)
    rays = RayBundle.from_tensors(torch.tensor([0.0, 0.0, -4.0]).expand(48, 3), d, 2.0, 6.0)
    from toolkit.occupancy import intersect_aabb
    hit = intersect_aabb(rays, model.sample_filter.aabb)[1][:, 0]
    assert 5 < int(hit.sum()) < 43  # a real mixture
    outputs = ("rgb", "depth", "opacity", "weights")
    fused = model(rays, outputs=outputs, background=torch.tensor([0.2, 0.4, 0.6]))
    samples = model.sampler(rays)
    clipped, samples = model.sample_filter(rays, samples, density_fn=model.field.density)
    generic = model.render_pass(model.field, clipped, samples, outputs, torch.tensor([0.2, 0.4, 0.6]))
    for k in outputs:
        torch.testing.assert_close(fused[k], generic[k], atol=1e-5, rtol=1e-4)
    assert torch.allclose(fused["rgb"][~hit], torch.tensor([0.2, 0.4, 0.6]))


@pytest.mark.parametrize("raw", [-1e4, 0.0, 60.0, 1e4, 1e30])
def test_stiff_densities_give_finite_outputs_and_gradients(raw):
    model = build_model(TINY)
    with torch.no_grad():
        model.field.density_grid.table.fill_(raw)
    out = model(_rays(), outputs=("rgb", "depth"))
    assert torch.isfinite(out["rgb"]).all() and torch.isfinite(out["depth"]).all()
    (out["rgb"].sum() + out["depth"].sum()).backward()
    for p in model.parameters():
        assert p.grad is None or torch.isfinite(p.grad).all()


def test_bfloat16_autocast_forward_and_backward():
    model = build_model(dict(TINY, sh_degree=1))
    with torch.autocast("cpu", dtype=torch.bfloat16):
        out = model(_rays(), outputs=("rgb",))
        dens = model.field.density(torch.rand(10, 3))
    assert torch.isfinite(out["rgb"].float()).all() and torch.isfinite(dens.float()).all()
    out["rgb"].float().sum().backward()
    assert torch.isfinite(model.field.color_grid.table.grad).all()


def test_field_density_is_zero_outside_the_box_and_sh_basis():
    field = VoxelField([-1, -1, -1, 1, 1, 1], resolution=8)
    assert float(field.density(torch.tensor([[0.0, 0.0, 5.0]])).detach()) == 0.0
    basis = spherical_harmonics(F.normalize(torch.randn(100, 3), dim=-1), 2)
    assert basis.shape == (100, 9) and torch.allclose(basis[:, 0], torch.full((100,), 0.28209479))
    with pytest.raises(ValueError, match="degree"):
        spherical_harmonics(torch.zeros(1, 3), 3)
    with pytest.raises(ValueError, match="positions"):
        field.density(torch.zeros(4, 2))


def test_hooks_train_a_step_and_checkpoint_roundtrip():
    model = build_model(TINY)
    opt = torch.optim.Adam(model.param_groups(0.1), lr=0.1)
    assert opt.param_groups[0]["fused"] is True  # float32 tables on the CPU take the fused Adam
    before = model.field.density_grid.table.detach().clone()
    for step in (1, 2, 3, 4):
        model.before_step(step)
        loss = F.mse_loss(model(_rays())["rgb"], torch.zeros(64, 3))
        opt.zero_grad()
        loss.backward()
        opt.step()
    assert not torch.equal(before, model.field.density_grid.table)
    state = model.state_dict()
    assert "sample_filter.occupied" in state and "sample_filter.density" in state
    clone = build_model(TINY)
    clone.load_state_dict(state)
    model.eval(), clone.eval()
    with torch.no_grad():
        torch.testing.assert_close(model(_rays())["rgb"], clone(_rays())["rgb"])


def test_rays_that_miss_the_box_cost_nothing_and_stay_black():
    model = build_voxel_model(dict(TINY, aabb=[-0.5, -0.5, -0.5, 0.5, 0.5, 0.5]))
    rays = RayBundle.from_tensors(torch.tensor([[3.0, 3.0, -4.0]]).expand(8, 3), torch.tensor([[0.0, 0, 1]]).expand(8, 3), 2.0, 6.0)
    out = {k: v.detach() for k, v in model(rays, outputs=("rgb", "opacity", "weights")).items()}
    assert float(out["opacity"].abs().max()) == 0.0 and float(out["rgb"].abs().max()) == 0.0


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs CUDA")
def test_runs_on_cuda_unchanged():
    model = build_model(TINY).cuda()
    rays = _rays().to("cuda")
    model.before_step(16)
    out = model(rays, outputs=("rgb", "depth"))
    out["rgb"].sum().backward()
    assert out["rgb"].is_cuda and torch.isfinite(out["rgb"]).all()
