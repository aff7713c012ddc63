"""The hierarchical preset's coarse pass as a proposal: its own network size, and a fine pass over the PDF samples alone."""

from __future__ import annotations

import pytest
import torch

from toolkit.models import RadianceFieldModel, build_model

from test_mlp_occupancy import TINY, Ball, _ball_opacity, _rays


def test_coarse_width_and_depth_size_only_the_coarse_network():
    model = build_model({"model": "hierarchical", **TINY, "num_fine_samples": 8, "coarse_width": 8, "coarse_depth": 1})
    coarse, fine = model.field.trunk.layers, model.fine_field.trunk.layers
    assert [layer.out_features for layer in coarse] == [8]
    assert [layer.out_features for layer in fine] == [16, 16]
    same = build_model({"model": "hierarchical", **TINY, "num_fine_samples": 8})  # null: the fine network's size
    assert [layer.out_features for layer in same.field.trunk.layers] == [16, 16]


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
