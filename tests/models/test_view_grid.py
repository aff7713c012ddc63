"""The fast model's view-dependent colour on a coarse grid of its own, added once per ray (deferred).

A fresh view grid renders the diffuse model exactly; where the diffuse colour and the view term do
not vary along a ray, the deferred colour is the per-sample one (the field's own forward); the
grid keeps its vertex count through an upsample, moves with the box, learns and checkpoints.
"""

from __future__ import annotations

import pytest
import torch
from torch.nn import functional as F

from toolkit.fields import VoxelField
from toolkit.models import build_model
from toolkit.rays import RayBundle

TINY = {"model": "fast", "resolution": 16, "coarse_resolution": 0, "occupancy_resolution": 8, "num_samples": 32,
        "view_sh_degree": 1, "view_resolution": 6, "upsample_fractions": []}


def _rays(n=64, seed=0):
    g = torch.Generator().manual_seed(seed)
    d = F.normalize(torch.randn(n, 3, generator=g) * 0.15 + torch.tensor([0.0, 0.0, 1.0]), dim=-1)
    return RayBundle.from_tensors(torch.tensor([0.0, 0.0, -4.0]).expand(n, 3), d, 2.0, 6.0)


def test_a_fresh_view_grid_renders_the_diffuse_model():
    torch.manual_seed(0)
    model = build_model(TINY).eval()
    with torch.no_grad():
        model.field.density_grid.table.normal_(0.0, 3.0)
        model.field.color_grid.table.normal_(0.0, 1.0)
    bg = torch.tensor([0.2, 0.5, 0.9])
    with torch.no_grad():
        view = model(_rays(), outputs=("rgb", "depth", "opacity"), background=bg)
        model.field.view_grid = None
        diffuse = model(_rays(), outputs=("rgb", "depth", "opacity"), background=bg)
    for k in ("rgb", "depth", "opacity"):
        torch.testing.assert_close(view[k], diffuse[k], atol=1e-6, rtol=1e-5)


@pytest.mark.parametrize("degree", [1, 2])
def test_deferred_colour_is_the_per_sample_colour_where_nothing_varies_along_the_ray(degree):
    """Uniform diffuse colour and a view grid constant in space: shading once a ray at its mean depth
    gives what compositing the field's per-sample colours gives, over a background, for every opacity."""
    torch.manual_seed(1)
    model = build_model(dict(TINY, view_sh_degree=degree)).eval()
    field: VoxelField = model.field
    with torch.no_grad():
        # rays from nearly transparent (x < 0) to opaque (x > 0)
        x = torch.linspace(-1.5, 1.5, 16).repeat_interleave(16 * 16)
        field.density_grid.table.copy_(torch.where(x > 0, 0.0, -9.0)[:, None] + 0.3 * torch.randn(16 ** 3, 1))
        field.color_grid.table.fill_(0.4)
        field.view_grid.table.copy_(torch.randn(1, field.view_grid.table.shape[1]).expand_as(field.view_grid.table))
    rays = _rays(48)
    bg = torch.tensor([0.1, 0.6, 0.3])
    with torch.no_grad():
        deferred = model(rays, outputs=("rgb", "opacity"), background=bg)
        flat = rays.flatten()
        samples = model.sampler(flat)
        clipped, samples = model.sample_filter(flat, samples, density_fn=field.density)
        generic = model.render_pass(field, clipped, samples, ("rgb", "opacity"), bg)
    assert float(deferred["opacity"].min()) < 0.2 and float(deferred["opacity"].max()) > 0.9
    torch.testing.assert_close(deferred["rgb"], generic["rgb"], atol=2e-5, rtol=1e-4)
    # and the view term does change the colour with the direction
    assert float((deferred["rgb"] - deferred["rgb"].mean(0)).abs().max()) > 1e-2


def test_the_view_grid_keeps_its_vertices_through_an_upsample_and_moves_with_the_box():
    model = build_model(dict(TINY, resolution=12, coarse_resolution=8, upsample_steps=[1]))
    field: VoxelField = model.field
    opt = torch.optim.Adam(model.param_groups(0.1))
    with torch.no_grad():
        verts = torch.stack(torch.meshgrid(*[torch.linspace(-1.5, 1.5, 6)] * 3, indexing="ij"), -1).reshape(-1, 3)
        field.view_grid.table.copy_((verts @ torch.randn(3, field.view_grid.table.shape[1])))  # linear in x
    points = torch.rand(200, 3) * 0.8 - 0.4
    dirs = F.normalize(torch.randn(200, 3), dim=-1)
    before = field.view_logits(points, dirs).detach()
    model.before_step(1, opt)  # the upsample
    assert field.resolution == (12, 12, 12) and field.view_grid.resolution == (6, 6, 6)
    model._resample([-0.6, -0.5, -0.7, 0.6, 0.5, 0.8], (10, 9, 12), opt)
    assert field.view_grid.resolution == (6, 6, 6) and field.view_grid.table.shape == (216, 9)
    torch.testing.assert_close(field.view_logits(points, dirs).detach(), before, atol=1e-4, rtol=1e-4)


def test_the_view_grid_learns_in_its_own_group_and_checkpoints():
    model = build_model(dict(TINY, view_lr_scale=0.25))
    groups = model.param_groups(0.1)
    view = [g for g in groups if any(p is model.field.view_grid.table for p in g["params"])]
    assert len(view) == 1 and len(view[0]["params"]) == 1 and view[0]["lr"] == pytest.approx(0.025)
    opt = torch.optim.Adam(groups)
    with torch.no_grad():
        model.field.density_grid.table.fill_(2.0)
    for step in (1, 2, 3):
        model.before_step(step)
        loss = F.mse_loss(model(_rays())["rgb"], torch.full((64, 3), 0.8))
        opt.zero_grad()
        loss.backward()
        opt.step()
    assert float(model.field.view_grid.table.detach().abs().sum()) > 0
    clone = build_model(dict(TINY, view_lr_scale=0.25))
    clone.load_state_dict(model.state_dict())
    model.eval(), clone.eval()
    with torch.no_grad():
        torch.testing.assert_close(model(_rays())["rgb"], clone(_rays())["rgb"])


def test_bad_view_settings_are_refused():
    with pytest.raises(ValueError, match="view_sh_degree must be"):
        VoxelField([-1, -1, -1, 1, 1, 1], 8, sh_degree=0, view_sh_degree=3)
    with pytest.raises(ValueError, match="needs sh_degree=0"):
        VoxelField([-1, -1, -1, 1, 1, 1], 8, sh_degree=1, view_sh_degree=1)
    with pytest.raises(ValueError, match="view_lr_scale"):
        build_model(dict(TINY, view_lr_scale=0.0))


def test_a_capture_trains_diffuse_unless_told_otherwise(tmp_path):
    """A dataset with ``view_dependence = False`` (what ``toolkit capture`` writes) turns the view grid off;
    an explicit ``view_sh_degree`` still wins; a file without the key keeps the model's default."""
    import numpy as np

    from toolkit.cameras import orbit_poses
    from toolkit.data import load_npz, save_npz
    from toolkit.pipelines.train_nerf import train_nerf

    poses = orbit_poses(2, 4.0).numpy()
    small = {"model": "fast", "resolution": 8, "occupancy_resolution": 4, "num_samples": 8, "batch_rays": 16}
    capture = load_npz(save_npz(tmp_path / "c.npz", np.zeros((2, 4, 4, 3), np.uint8), poses, 4.0, view_dependence=False))
    assert capture.view_dependence is False and capture.scene_config() == {"view_sh_degree": 0}
    assert train_nerf(capture, small, tmp_path / "a", steps=1, progress=False).model.field.view_grid is None
    told = train_nerf(capture, dict(small, view_sh_degree=1), tmp_path / "b", steps=1, progress=False)
    assert told.model.field.view_grid is not None
    plain = load_npz(save_npz(tmp_path / "p.npz", np.zeros((2, 4, 4, 3), np.uint8), poses, 4.0))
    assert plain.view_dependence is None and "view_sh_degree" not in plain.scene_config()
    assert train_nerf(plain, small, tmp_path / "c", steps=1, progress=False).model.field.view_grid is not None
    bad = dict(np.load(tmp_path / "p.npz"), view_dependence=np.float32(1.0))
    np.savez(tmp_path / "bad.npz", **bad)
    with pytest.raises(Exception, match="view_dependence must be one boolean"):
        load_npz(tmp_path / "bad.npz")
