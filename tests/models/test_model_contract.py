"""The model contract (toolkit.models.Model) as the trainer and renderers use it, for every preset."""

from __future__ import annotations

import pytest
import torch
from torch.nn import functional as F

from toolkit.models import MODEL_PRESETS, Model, RadianceFieldModel, SampledModel, VoxelModel, build_model
from toolkit.rays import RayBundle

TINY = {
    "vanilla": {"model": "vanilla", "width": 16, "depth": 2, "skips": [], "num_samples": 8},
    "hierarchical": {"model": "hierarchical", "width": 16, "depth": 2, "skips": [], "num_samples": 8, "num_fine_samples": 8},
    "fast": {"model": "fast", "resolution": 16, "occupancy_resolution": 8, "num_samples": 32},
}


def _rays(n=48, seed=0):
    g = torch.Generator().manual_seed(seed)
    d = F.normalize(torch.randn(n, 3, generator=g) * 0.15 + torch.tensor([0.0, 0.0, 1.0]), dim=-1)
    return RayBundle.from_tensors(torch.tensor([0.0, 0.0, -4.0]).expand(n, 3), d, 2.0, 6.0)


def _stiff_voxel_model(mean=-6.0, **renderer):
    torch.manual_seed(0)
    model = build_model(dict(TINY["fast"], sh_degree=1)).eval()
    with torch.no_grad():
        model.field.density_grid.table.normal_(mean, 3.0)
        model.field.color_grid.table.normal_(0.0, 1.0)
    for k, v in renderer.items():
        setattr(model.renderer, k, v)
    return model


def test_every_preset_is_a_model():
    assert set(TINY) <= set(MODEL_PRESETS)
    for name, cfg in TINY.items():
        assert isinstance(build_model(cfg), Model), name


@pytest.mark.parametrize("name", sorted(TINY))
def test_loss_dict_names_each_term(name):
    model = build_model(TINY[name]).train()
    target = torch.rand(48, 3)
    out = model(_rays(), outputs=("rgb",))
    losses = model.loss_dict(out, target)
    expected = {"vanilla": {"rgb"}, "hierarchical": {"rgb", "coarse"}, "fast": {"rgb", "sparsity"}}[name]
    assert set(losses) == expected
    torch.testing.assert_close(losses["rgb"], F.mse_loss(out["rgb"], target))
    if name == "hierarchical":
        torch.testing.assert_close(losses["coarse"], F.mse_loss(out["coarse"]["rgb"], target))
    if name == "fast":  # the regulariser is the weighted mean opacity of the evaluated samples
        assert 0 < float(losses["sparsity"].detach()) <= model.sparsity_weight
    sum(losses.values()).backward()
    assert any(p.grad is not None and float(p.grad.abs().sum()) > 0 for p in model.parameters())


def test_regulariser_is_a_training_term_only():
    model = build_model(TINY["fast"]).eval()
    out = model(_rays(), outputs=("rgb",))
    assert "sparsity" not in out and set(model.loss_dict(out, torch.zeros(48, 3))) == {"rgb"}


def test_density_is_the_final_pass_field():
    model = build_model(TINY["hierarchical"])
    x = torch.rand(20, 3)
    torch.testing.assert_close(model.density(x), model.fine_field.density(x))
    assert not torch.allclose(model.density(x), model.field.density(x))


@pytest.mark.parametrize("name", sorted(TINY))
def test_render_rays_in_chunks_equals_one_pass(name):
    model = build_model(TINY[name]).eval()
    rays = _rays(30).reshape(5, 6)
    whole = model.render_rays(rays, ("rgb", "depth", "opacity"), chunk=10_000)
    chunked = model.render_rays(rays, ("rgb", "depth", "opacity"), chunk=7)
    for k in whole:
        assert whole[k].shape[:2] == (5, 6)
        torch.testing.assert_close(whole[k], chunked[k], atol=1e-6, rtol=1e-5)


def test_voxel_path_without_rgb_renders_depth_and_opacity():
    model = _stiff_voxel_model()
    full = model(_rays(), outputs=("rgb", "depth", "opacity"))
    geometry = model(_rays(), outputs=("depth", "opacity"))
    assert set(geometry) == {"depth", "opacity"}
    torch.testing.assert_close(geometry["depth"], full["depth"])
    torch.testing.assert_close(geometry["opacity"], full["opacity"])


@pytest.mark.parametrize("options", [{"depth_normalize": True}, {"acc_thresh": 0.5}, {"depth_normalize": True, "acc_thresh": 0.5}])
def test_voxel_path_honours_the_depth_options(options):
    """The fused voxel path and the generic sampler -> filter -> field -> renderer path give the same depth."""
    model = _stiff_voxel_model(**options)
    rays = _rays(64).flatten()
    fused = model(rays, outputs=("depth", "opacity"))
    samples = model.sampler(rays)
    clipped, samples = model.sample_filter(rays, samples, density_fn=model.field.density)
    generic = model.render_pass(model.field, clipped, samples, ("depth", "opacity"), None)
    torch.testing.assert_close(fused["depth"], generic["depth"], atol=1e-4, rtol=1e-4)
    opacity = fused["opacity"]
    assert bool(((opacity > 0.05) & (opacity < 0.95)).any()), "the scene should have half-transparent rays"
    if "acc_thresh" in options:
        assert bool((fused["depth"][opacity < 0.5] == 0).all())


def test_voxel_model_needs_a_voxel_field():
    model = build_model(TINY["fast"])
    with pytest.raises(TypeError, match="VoxelField"):
        VoxelModel(build_model(TINY["vanilla"]).field, model.sample_filter)
    # it composes the radiance-field parts (sampler, filter, renderer, background); it is not an MLP model
    assert isinstance(model, SampledModel) and not isinstance(model, RadianceFieldModel)
