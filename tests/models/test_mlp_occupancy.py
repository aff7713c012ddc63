"""The MLP presets' occupancy filter: what it skips, what it must not change, what it costs in memory."""

from __future__ import annotations

import math

import pytest
import torch
from torch import nn
from torch.nn import functional as F

from toolkit.checkpoints import save_checkpoint
from toolkit.fields import FieldOutputs, NeRFField
from toolkit.models import RadianceFieldModel, build_model, model_config, stored_config
from toolkit.occupancy import OccupancyGrid
from toolkit.pipelines.render import model_from_checkpoint
from toolkit.rays import RayBundle

TINY = {"width": 16, "depth": 2, "skips": [], "num_samples": 16}


class Ball(nn.Module):
    """Density ``sigma`` inside a ball of radius ``r`` at the origin, 0 outside; colour (0.2, 0.5, 0.8).

    Counts the points each call evaluates, by whether autograd records them.
    """

    def __init__(self, sigma=40.0, r=0.5):
        super().__init__()
        self.sigma, self.r = sigma, r
        self.scale = nn.Parameter(torch.ones(()))  # something for a gradient to reach
        self.counts = {"grad": 0, "nograd": 0}

    def _count(self, p):
        self.counts["grad" if torch.is_grad_enabled() else "nograd"] += p.reshape(-1, 3).shape[0]

    def density(self, p):
        self._count(p)
        return self.scale * self.sigma * (p.norm(dim=-1) < self.r).to(p.dtype)

    def forward(self, p, d=None):
        self._count(p)
        rgb = torch.tensor([0.2, 0.5, 0.8]).expand(*p.shape[:-1], 3)
        return FieldOutputs(self.scale * self.sigma * (p.norm(dim=-1) < self.r).to(p.dtype), rgb * self.scale)


def _rays(n=64, seed=0):
    g = torch.Generator().manual_seed(seed)
    d = F.normalize(torch.randn(n, 3, generator=g) * 0.12 + torch.tensor([0.0, 0.0, 1.0]), dim=-1)
    return RayBundle.from_tensors(torch.tensor([0.0, 0.0, -4.0]).expand(n, 3), d, 2.0, 6.0)


def _ball_opacity(rays, sigma=40.0, r=0.5):
    """The exact opacity ``1 - exp(-sigma * chord)`` of each ray through the ball."""
    o, d = rays.origins, rays.directions
    b = (o * d).sum(-1)
    disc = (b ** 2 - (o * o).sum(-1) + r * r).clamp_min(0.0)
    return 1.0 - torch.exp(-sigma * 2.0 * disc.sqrt())


def test_presets_filter_by_default_and_occupancy_false_is_the_reference_path():
    for name in ("vanilla", "hierarchical"):
        cfg = dict(TINY, num_fine_samples=8) if name == "hierarchical" else dict(TINY)
        on, off = build_model({"model": name, **cfg}), build_model({"model": name, **cfg, "occupancy": False})
        assert isinstance(on.sample_filter, OccupancyGrid) and on.early_termination
        assert on.grad_chunk == (131072 if name == "hierarchical" else 0)  # hierarchical's memory bound
        assert off.sample_filter is None and not off.early_termination and off.grad_chunk == 0
    # the reference path is the one RadianceFieldModel always ran: same samples, same colours, same gradients
    torch.manual_seed(0)
    off = build_model({"model": "vanilla", **TINY, "occupancy": False}).train()
    ref = RadianceFieldModel(NeRFField(width=16, depth=2, skips=()), num_samples=16).train()
    ref.load_state_dict(off.state_dict())
    rays, target = _rays(), torch.rand(64, 3, generator=torch.Generator().manual_seed(1))
    outs = []
    for m in (off, ref):
        out = m(rays, outputs=("rgb", "depth"), generator=torch.Generator().manual_seed(2))
        F.mse_loss(out["rgb"], target).backward()
        outs.append((out["rgb"], out["depth"], [p.grad for p in m.parameters()]))
    torch.testing.assert_close(outs[0][0], outs[1][0], rtol=0, atol=0)
    torch.testing.assert_close(outs[0][1], outs[1][1], rtol=0, atol=0)
    for a, b in zip(outs[0][2], outs[1][2]):
        torch.testing.assert_close(a, b, rtol=0, atol=0)


@pytest.mark.parametrize("train", [False, True])
def test_skipping_and_early_termination_keep_the_colour_and_evaluate_a_fraction(train):
    """A ball of density 40: the filtered render equals the exact one; only samples in or near the ball run."""
    rays = _rays(256)
    field = Ball()
    grid = OccupancyGrid([-1.5, -1.5, -1.5, 1.5, 1.5, 1.5], resolution=32, step_size=3 * math.sqrt(3) / 256,
                         early_stop_eps=1e-4)
    torch.manual_seed(0)
    for step in range(1, 9):  # one random point a cell misses slivers of the ball: the moving maximum of 8 does not
        grid.update(step, field.density, force=True)
    model = RadianceFieldModel(field, num_samples=256, sample_filter=grid, early_termination=True).train(train)
    field.counts.update(grad=0, nograd=0)
    with torch.set_grad_enabled(train):
        out = model(rays, outputs=("rgb", "opacity"), generator=torch.Generator().manual_seed(0))
    exact = _ball_opacity(rays)
    assert 0.3 < float((exact > 0.5).float().mean()) < 0.9  # the bundle has rays through the ball and beside it
    # against the exact opacity, up to quadrature (grazing rays cross the ball in a few samples)
    assert float((out["opacity"][:, 0].detach() - exact).abs().mean()) < 0.01
    # against the same samples with nothing skipped (box clipping only): the same colours, to early
    # termination's bound (a dropped sample's weight is below early_stop_eps), but for a cell the
    # ball only clips, which 8 random points may miss (measured: one ray of 256, by 0.005)
    grid.skip_empty = False
    box_only = RadianceFieldModel(Ball(), num_samples=256, sample_filter=grid).train(train)
    with torch.set_grad_enabled(train):
        ref = box_only(rays, outputs=("rgb", "opacity"), generator=torch.Generator().manual_seed(0))
    grid.skip_empty = True
    assert float((ref["opacity"][:, 0].detach() - exact).abs().mean()) < 0.01
    diff = (out["opacity"] - ref["opacity"]).detach().abs()
    assert float(diff.max()) < 0.01 and float(diff.mean()) < 1e-4 and int((diff > 2e-4).sum()) <= 2, diff.max()
    assert float((out["rgb"] - ref["rgb"]).detach().abs().max()) < 0.01
    # what ran: the ball's cells only (it fills 0.5% of the box), and behind its front surface only
    # while training (early termination: density 40 is opaque after 0.23 units, the ball is 1 deep)
    evaluated = field.counts["grad" if train else "nograd"] / rays.numel()
    assert evaluated < 0.35 * 256, field.counts
    if train:
        assert field.counts["nograd"] > field.counts["grad"]  # the pre-pass saw samples that were then dropped
        chords = 2 * (0.25 - (1 - rays.directions[:, 2] ** 2) * 16).clamp_min(0).sqrt()
        per_unit = 256 / 3.0  # samples per unit near the axis, roughly (the box chord is about 3 units)
        assert evaluated < 0.7 * float(chords.mean()) * per_unit + 8, (evaluated, float(chords.mean()) * per_unit)
    else:
        assert field.counts["grad"] == 0


def test_before_step_refreshes_the_grid_from_the_coarse_field():
    model = build_model({"model": "hierarchical", **TINY, "num_fine_samples": 8, "occupancy_resolution": 8,
                         "occupancy_update_every": 4, "occupancy_warmup_steps": 0})
    grid = model.sample_filter
    calls = []
    real = model.field.density
    model.field.density = lambda x: (calls.append(x.shape[0]), real(x))[1]
    model.before_step(3)
    assert calls == [] and bool((grid.density < 0).all())
    model.before_step(4)
    assert sum(calls) == 8 ** 3 and bool((grid.density >= 0).all())  # the first refresh sees every cell
    assert model.step == 4


def test_a_partial_update_sees_every_occupied_cell_and_a_share_of_the_empty_ones():
    torch.manual_seed(0)
    grid = OccupancyGrid([-1, -1, -1, 1, 1, 1], resolution=8, update_every=1, decay=0.5, update_fraction=0.125)
    cube = lambda x: 100.0 * (x.abs().amax(dim=-1) < 0.5).float()  # the central 4^3 = 64 cells of 512
    seen = []
    counted = lambda f: (lambda x: (seen.append(x.clone()), f(x))[1])
    grid.update(1, counted(cube))
    assert len(seen[0]) == 512 and grid.occupied_fraction == pytest.approx(64 / 512)
    seen.clear()
    before = grid.density.clone()
    grid.update(2, counted(lambda x: torch.zeros(x.shape[0])))  # the field empties
    pts = torch.cat(seen)
    idx, _ = grid.cell_indices(pts)
    occupied_before = (before.reshape(-1) > 1.0).nonzero().squeeze(1)
    assert set(occupied_before.tolist()) <= set(idx.tolist())  # every occupied cell was evaluated
    drawn_empty = len(pts) - 64
    assert 20 <= drawn_empty <= 100  # Binomial(448, 1/8): mean 56, sd 7
    flat = grid.density.reshape(-1)
    untouched = torch.ones(512, dtype=torch.bool)
    untouched[idx] = False
    assert torch.equal(flat[untouched], before.reshape(-1)[untouched])  # cells not drawn keep their density
    torch.testing.assert_close(flat[occupied_before], before.reshape(-1)[occupied_before] * 0.5)  # the moving maximum
    with pytest.raises(ValueError, match="update_fraction"):
        OccupancyGrid([-1, -1, -1, 1, 1, 1], update_fraction=0.0)


def test_grad_chunk_bounds_saved_activations_with_the_same_gradients():
    torch.manual_seed(0)
    cfg = {"model": "vanilla", "width": 64, "depth": 4, "skips": [2], "num_samples": 32}
    a, b = build_model(dict(cfg, grad_chunk=0)).train(), build_model(dict(cfg, grad_chunk=256)).train()
    b.load_state_dict(a.state_dict())
    rays, target = _rays(128), torch.rand(128, 3, generator=torch.Generator().manual_seed(1))
    saved, grads = [], []
    for m in (a, b):
        total = [0]

        def pack(t, total=total):
            total[0] += t.numel() * t.element_size()
            return t

        with torch.autograd.graph.saved_tensors_hooks(pack, lambda t: t):
            out = m(rays, generator=torch.Generator().manual_seed(2))
            loss = F.mse_loss(out["rgb"], target)
        loss.backward()
        saved.append(total[0])
        grads.append([p.grad.clone() for p in m.parameters()])
    assert (b.sample_filter.occupied.all() and b.grad_chunk < 128 * 32)  # all samples evaluated, in chunks
    for x, y in zip(*grads):
        torch.testing.assert_close(x, y, rtol=1e-4, atol=1e-6)
    # measured: the chunked pass keeps a small share of the activations the plain pass keeps
    assert saved[1] < 0.25 * saved[0], saved


def test_checkpoints_from_before_the_filter_load_as_the_reference_path(tmp_path):
    cfg = model_config("vanilla", **TINY)
    old = {k: v for k, v in cfg.items() if not k.startswith("occupancy") and k not in ("grad_chunk", "early_stop_eps", "aabb")}
    reference = build_model(dict(old, occupancy=False))
    scene = {"near": 2.0, "far": 6.0, "height": 4, "width": 4, "K": torch.tensor([[5.0, 0, 2], [0, 5, 2], [0, 0, 1]]), "train_c2ws": torch.eye(4)[None]}
    path = save_checkpoint(tmp_path / "c.pt", {"config": old, "model": reference.state_dict(), "scene": scene})
    model, _ = model_from_checkpoint(path)
    assert model.sample_filter is None
    assert stored_config(old)["occupancy"] is False and stored_config(cfg)["occupancy"] is True
    rays = _rays(8)
    torch.testing.assert_close(model.render_rays(rays)["rgb"], reference.eval().render_rays(rays)["rgb"])


def test_early_termination_pre_pass_is_skipped_while_it_does_not_pay():
    from toolkit.models.mlp import EARLY_STOP_RETRY

    field = Ball(sigma=0.01, r=1.4)  # nearly transparent: nothing to terminate
    grid = OccupancyGrid([-1.5, -1.5, -1.5, 1.5, 1.5, 1.5], resolution=4, early_stop_eps=1e-4, update_every=1000)  # all occupied
    model = RadianceFieldModel(field, num_samples=64, sample_filter=grid, early_termination=True,
                               early_stop_min_drop=0.35).train()
    rays = _rays(32)

    def prepass_points(step):
        model.before_step(step)
        field.counts.update(grad=0, nograd=0)
        model(rays)
        return field.counts["nograd"]

    assert prepass_points(1) == field.counts["grad"] and model.early_stop_drop["coarse"] == 0.0
    assert prepass_points(2) == 0 and prepass_points(EARLY_STOP_RETRY) == 0  # skipped for EARLY_STOP_RETRY steps
    field.sigma = 1e3  # now opaque at the ball's surface: most samples behind it are dropped
    assert prepass_points(1 + EARLY_STOP_RETRY) > 0 and model.early_stop_drop["coarse"] > 0.5
    assert prepass_points(2 + EARLY_STOP_RETRY) > 0  # it pays: it keeps running
    model.eval()
    field.counts.update(grad=0, nograd=0)
    with torch.no_grad():
        model(rays)
    assert field.counts["nograd"] == 32 * 64  # no pre-pass without gradients: one evaluation per sample
