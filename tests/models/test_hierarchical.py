"""The hierarchical preset's coarse pass as a proposal: its own network size, and a fine pass over the PDF samples alone."""

from __future__ import annotations

import pytest
import torch

from toolkit.checkpoints import save_checkpoint
from toolkit.models import RadianceFieldModel, build_model, model_config
from toolkit.pipelines.render import model_from_checkpoint

from test_mlp_occupancy import TINY, Ball, _ball_opacity, _rays


def _widths(field):
    return [layer.out_features for layer in field.trunk.layers]


def test_coarse_width_and_depth_size_only_the_coarse_network():
    model = build_model({"model": "hierarchical", **TINY, "coarse_width": 4, "coarse_depth": 3})
    assert _widths(model.field) == [4, 4, 4] and _widths(model.fine_field) == [16, 16]
    half = build_model({"model": "hierarchical", **TINY})  # null: half the fine network's width and depth
    assert _widths(half.field) == [8] and _widths(half.fine_field) == [16, 16]
    preset = build_model({"model": "hierarchical"})
    assert _widths(preset.field) == [128] * 4 and _widths(preset.fine_field) == [256] * 8
    assert preset.pdf_sampler.num_samples == 8 and not preset.pdf_sampler.include_coarse


def test_checkpoints_from_before_the_coarse_size_load_as_two_equal_networks_over_merged_samples(tmp_path):
    cfg = model_config("hierarchical", **TINY, num_fine_samples=8)
    old = {k: v for k, v in cfg.items() if k not in ("coarse_width", "coarse_depth", "merge_coarse_samples")}
    reference = build_model(dict(old, coarse_width=16, coarse_depth=2, merge_coarse_samples=True))
    scene = {"near": 2.0, "far": 6.0, "height": 4, "width": 4, "K": torch.tensor([[5.0, 0, 2], [0, 5, 2], [0, 0, 1]]),
             "train_c2ws": torch.eye(4)[None]}
    path = save_checkpoint(tmp_path / "c.pt", {"config": old, "model": reference.state_dict(), "scene": scene})
    model, _ = model_from_checkpoint(path)
    assert _widths(model.field) == [16, 16] and model.pdf_sampler.include_coarse
    rays = _rays(8)
    torch.testing.assert_close(model.render_rays(rays)["rgb"], reference.eval().render_rays(rays)["rgb"])


@pytest.mark.parametrize("merge", [True, False])
def test_fine_pass_over_the_pdf_samples_alone_renders_the_exact_opacity(merge):
    """Without the coarse samples the fine pass evaluates num_fine_samples a ray, placed by the coarse
    weights, and its opacity is closer to the ball's exact 1 - exp(-sigma * chord) than 64 stratified
    samples' (the hard edge of the ball is what a midpoint quadrature gets wrong)."""
    rays = _rays(64)
    sigma = 3.0
    exact = _ball_opacity(rays, sigma=sigma)
    fine = Ball(sigma=sigma)
    model = RadianceFieldModel(Ball(sigma=sigma), num_samples=64, fine_field=fine, num_fine_samples=48,
                               merge_coarse_samples=merge).eval()
    stratified = RadianceFieldModel(Ball(sigma=sigma), num_samples=64).eval()
    with torch.no_grad():
        err = (model(rays, outputs=("rgb", "opacity"))["opacity"][:, 0] - exact).abs()
        err_stratified = (stratified(rays, outputs=("rgb", "opacity"))["opacity"][:, 0] - exact).abs()
    assert fine.counts["nograd"] == 64 * (48 + (64 if merge else 0))
    assert float(err.mean()) < 0.005 and float(err.mean()) < 0.8 * float(err_stratified.mean())
    assert float(err.max()) < 0.05


def test_density_is_zero_where_the_grid_lets_no_sample_through():
    """The model's density (what mesh export reads) is what it renders: the fine field's in occupied
    cells, 0 in the empty ones, which the fine field, seeing only the PDF samples, never learnt."""
    model = build_model({"model": "hierarchical", **TINY, "occupancy_resolution": 4, "aabb": [-1, -1, -1, 1, 1, 1]})
    grid = model.sample_filter
    grid.occupied.zero_()
    grid.occupied.view(-1)[0] = True  # the cell at the (-1, -1, -1) corner
    p = torch.tensor([[-0.9, -0.9, -0.9], [0.5, 0.5, 0.5], [3.0, 0.0, 0.0]])
    with torch.no_grad():
        got, field = model.density(p), model.fine_field.density(p)
    assert float(field.abs().min()) > 0  # the untrained field has density everywhere
    torch.testing.assert_close(got, torch.stack([field[0], torch.zeros(()), torch.zeros(())]))
