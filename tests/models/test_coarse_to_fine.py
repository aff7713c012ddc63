"""Coarse-to-fine voxel grids: resampling keeps the field, the box shrinks onto what is occupied,
Adam's moments follow the tables, and a resampled model checkpoints and resumes exactly."""

from __future__ import annotations

import pytest
import torch
from torch.nn import functional as F

from toolkit.data import load_npz
from toolkit.data.demo_scene import make_demo_dataset
from toolkit.fields import VoxelField
from toolkit.models import build_model
from toolkit.models.voxel import resolution_for
from toolkit.pipelines.train_nerf import train_nerf
from toolkit.rays import RayBundle

TINY = {"model": "fast", "resolution": 16, "occupancy_resolution": 8, "num_samples": 32, "upsample_fractions": []}


def _rays(n=256, seed=0):
    g = torch.Generator().manual_seed(seed)
    d = F.normalize(torch.randn(n, 3, generator=g) * 0.15 + torch.tensor([0.0, 0.0, 1.0]), dim=-1)
    return RayBundle.from_tensors(torch.tensor([0.0, 0.0, -4.0]).expand(n, 3), d, 2.0, 6.0)


def test_resample_keeps_a_trilinear_field_and_remaps_any_table():
    """A field linear in x, y, z is represented exactly by any grid: resampling must not change it."""
    field = VoxelField([-1, -1, -1, 1, 1, 1], resolution=9, sh_degree=0)
    g = torch.Generator().manual_seed(0)
    verts = torch.stack(torch.meshgrid(*[torch.linspace(-1, 1, 9)] * 3, indexing="ij"), -1).reshape(-1, 3)
    with torch.no_grad():
        field.density_grid.table.copy_((verts @ torch.tensor([[0.7], [-0.4], [0.2]])) - 1.0)
        field.color_grid.table.copy_(verts @ torch.randn(3, 3, generator=g))
    x = torch.rand(500, 3, generator=g) * 1.2 - 0.6
    held = field(x)  # a graph through the tables that was never back-propagated
    with pytest.raises(RuntimeError, match="still held"):
        field.resample(None, 12)
    del held
    with torch.no_grad():
        before = field(x)
    moments = torch.randn(9 ** 3, 3, generator=g)
    remap = field.resample([-0.6, -0.7, -0.6, 0.6, 0.7, 0.65], (13, 17, 11))
    with torch.no_grad():
        after = field(x)
    assert field.density_grid.table.shape == (13 * 17 * 11, 1) and field.resolution == (13, 17, 11)
    assert field.grid_resolution.tolist() == [13, 17, 11]
    assert torch.allclose(after.density, before.density, rtol=1e-4, atol=1e-6)
    assert torch.allclose(after.rgb, before.rgb, atol=1e-5)
    assert remap(moments).shape == (13 * 17 * 11, 3)
    with pytest.raises(ValueError, match="remap takes"):
        remap(torch.zeros(5, 3))


def test_resolution_for_keeps_the_vertex_budget_with_cubic_voxels():
    res = resolution_for(96 ** 3, torch.tensor([-0.7, -1.2, -0.5, 0.7, 1.2, 1.0]))
    assert abs(res[0] * res[1] * res[2] / 96 ** 3 - 1) < 0.05
    sides = torch.tensor([1.4, 2.4, 1.5])
    voxel = sides / torch.tensor(res, dtype=torch.float32)
    assert float(voxel.max() / voxel.min()) < 1.05


def test_shrink_box_finds_an_occupied_cube_and_keeps_the_vertices():
    model = build_model(dict(TINY, shrink_margin=1))
    occ = model.sample_filter
    occ.density.fill_(0.01)  # faint haze everywhere: stays out of the box
    occ.density[2:5, 3:6, 1:7] = 1e3
    new = model.shrink_box()
    cell = 3.0 / 8
    assert new == pytest.approx([-1.5 + 1 * cell, -1.5 + 2 * cell, -1.5 + 0 * cell, -1.5 + 6 * cell, -1.5 + 7 * cell, -1.5 + 8 * cell])
    assert torch.equal(model.field.aabb, torch.tensor(new)) and torch.equal(occ.aabb, model.field.aabb)
    n = model.field.resolution[0] * model.field.resolution[1] * model.field.resolution[2]
    assert abs(n / 16 ** 3 - 1) < 0.1
    assert occ.occupied_fraction == 1.0 and bool((occ.density < 0).all())  # re-evaluated at the next update
    occ.density.fill_(1e3)  # everything occupied now: no shrink of less than 10 %
    assert model.shrink_box() is None


def test_upsample_schedule_is_geometric_and_restarts_adam_on_the_tables():
    model = build_model(dict(TINY, coarse_resolution=8, upsample_steps=[3, 6]))
    assert model.field.resolution == (8, 8, 8)
    assert [model.vertices_after(k) for k in range(3)] == [512, round(512 * 8 ** 0.5), 4096]
    opt = model.make_optimizer(0.1)
    rays = _rays()
    target = torch.rand(256, 3)
    model.train()
    for step in range(1, 8):
        model.before_step(step, opt)
        table = model.field.color_grid.table
        if step in (3, 6):  # the moments of the old tables are gone, the step count starts again
            assert table not in opt.state or not opt.state[table]
        out = model(rays)
        loss = sum(model.loss_dict(out, target).values())
        opt.zero_grad()
        loss.backward()
        opt.step()
        for p in (model.field.density_grid.table, model.field.color_grid.table):
            assert opt.state[p]["exp_avg"].shape == p.shape and opt.state[p]["exp_avg_sq"].shape == p.shape
    assert model.field.resolution == (16, 16, 16)
    assert bool(torch.isfinite(model.field.color_grid.table).all())
    with pytest.raises(ValueError, match="upsample_steps"):
        build_model(dict(TINY, coarse_resolution=8, upsample_steps=[]))


def test_an_upsample_by_share_of_the_budget_comes_when_that_share_is_spent_and_only_once():
    model = build_model(dict(TINY, coarse_resolution=8, upsample_steps=[2], upsample_fractions=[0.5]))
    mid = round(512 * 8 ** 0.5)
    seen = []
    for step, fraction in [(1, 0.1), (2, 0.2), (3, 0.49), (4, 0.5), (5, 0.9), (6, None)]:
        model.before_step(step, None, fraction)
        seen.append(model.field.resolution[0] ** 3)
    assert [abs(n / v - 1) < 0.1 for n, v in zip(seen, [512, mid, mid, 4096, 4096, 4096])] == [True] * 6
    # a share reached before the step: the first event to come takes the first growth
    early = build_model(dict(TINY, coarse_resolution=8, upsample_steps=[50], upsample_fractions=[0.25]))
    early.before_step(3, None, 0.3)
    assert abs(early.field.resolution[0] ** 3 / mid - 1) < 0.1
    early.before_step(50, None, 0.4)
    assert early.field.resolution == (16, 16, 16)
    # a loop that passes no share never reaches it
    none = build_model(dict(TINY, coarse_resolution=8, upsample_steps=[1], upsample_fractions=[0.5]))
    for step in range(1, 5):
        none.before_step(step)
    assert abs(none.field.resolution[0] ** 3 / mid - 1) < 0.1
    with pytest.raises(ValueError, match="upsample_fractions"):
        build_model(dict(TINY, coarse_resolution=8, upsample_fractions=[0.5, 0.5]))
    grows_by_share = build_model(dict(TINY, coarse_resolution=8, upsample_steps=[], upsample_fractions=[0.5]))
    assert grows_by_share.upsample_events == 1


def test_a_model_growing_by_share_resumes_exactly_without_growing_twice(tmp_path):
    """Shares 0.3 and 0.6 of 6 steps: one growth before the checkpoint at step 3, one after it."""
    ds = load_npz(make_demo_dataset(tmp_path / "demo.npz", size=16, n_train=6, n_val=1, n_test=1))
    cfg = dict(TINY, coarse_resolution=10, upsample_steps=[], upsample_fractions=[0.3, 0.6],
               occupancy_warmup_steps=0, batch_rays=128)
    run = dict(val_every=100, progress=False, lr_decay_steps=6)
    whole = train_nerf(ds, cfg, tmp_path / "whole", steps=6, **run)
    part = train_nerf(ds, cfg, tmp_path / "parts", steps=3, **run)
    assert 10 < part.model.field.resolution[0] < 16
    resumed = train_nerf(ds, cfg, tmp_path / "parts", steps=6, resume=True, **run)
    assert whole.model.field.resolution == (16, 16, 16)
    a, b = whole.model.state_dict(), resumed.model.state_dict()
    for k in a:
        assert torch.equal(a[k], b[k]), k


def test_a_resampled_model_checkpoints_and_resumes_exactly(tmp_path):
    """Upsample at steps 2 and 5: 3 steps + resume for 3 more == 6 steps in one run, bit for bit."""
    ds = load_npz(make_demo_dataset(tmp_path / "demo.npz", size=16, n_train=6, n_val=1, n_test=1))
    cfg = dict(TINY, coarse_resolution=10, upsample_steps=[2, 5], occupancy_warmup_steps=0, batch_rays=128)
    run = dict(val_every=100, progress=False, lr_decay_steps=6)  # one lr schedule for both
    whole = train_nerf(ds, cfg, tmp_path / "whole", steps=6, **run)
    train_nerf(ds, cfg, tmp_path / "parts", steps=3, **run)
    resumed = train_nerf(ds, cfg, tmp_path / "parts", steps=6, resume=True, **run)
    assert whole.model.field.resolution == (16, 16, 16)
    a, b = whole.model.state_dict(), resumed.model.state_dict()
    assert a.keys() == b.keys()
    for k in a:
        assert torch.equal(a[k], b[k]), k


def test_a_shrunk_model_loads_into_a_fresh_build_with_its_optimizer():
    """What render, eval and resume do: build from the config, load the state (box, resolution, threshold)."""
    cfg = dict(TINY, coarse_resolution=8, upsample_steps=[1])
    model = build_model(cfg)
    opt = model.make_optimizer(0.1)
    occ = model.sample_filter
    occ.density.fill_(0.0)
    occ.density[1:6, 2:7, 3:5] = 1e3
    assert model.shrink_box(opt) is not None
    model.upsample(1, opt)
    model.train()
    loss = sum(model.loss_dict(model(_rays()), torch.rand(256, 3)).values())
    loss.backward()
    opt.step()
    fresh = build_model(cfg)
    fresh.load_state_dict(model.state_dict())
    assert fresh.field.resolution == model.field.resolution != (16, 16, 16)
    assert torch.equal(fresh.field.aabb, model.field.aabb) and torch.equal(fresh.sample_filter.aabb, model.field.aabb)
    assert fresh.sample_filter.density_threshold == pytest.approx(occ.density_threshold)
    fresh_opt = fresh.make_optimizer(0.1)
    fresh_opt.load_state_dict(opt.state_dict())
    p = fresh.field.color_grid.table
    assert fresh_opt.state[p]["exp_avg"].shape == p.shape
    rays = _rays(64)
    with torch.no_grad():
        assert torch.equal(fresh.eval()(rays)["rgb"], model.eval()(rays)["rgb"])


def test_the_preset_starts_coarse_unless_its_resolution_is_already_coarse():
    model = build_model({"model": "fast"})
    assert model.field.resolution == (85, 85, 85) and model.upsample_steps == [150] and model.upsample_fractions == [0.35]
    assert model.final_vertices == 192 ** 3 and abs(model.vertices_after(1) / 128 ** 3 - 1) < 0.01
    small = build_model(dict(TINY, upsample_fractions=[0.35]))  # 16^3 is below the 85^3 start: no coarse stage
    assert small.field.resolution == (16, 16, 16) and small.upsample_steps == [] and small.upsample_fractions == []
    groups = small.param_groups(0.1)
    assert groups[0]["params"][0] is small.field.density_grid.table and groups[0]["lr"] == pytest.approx(0.3)


def test_the_command_line_rejects_a_coarse_start_that_never_grows():
    """`--set upsample_steps=[] upsample_fractions=[]` with a coarse start below the final grid is a clear error;
    without one, or with either kind of upsample left, it is fine."""
    from toolkit.errors import ToolkitError
    from toolkit.models import model_config
    from toolkit.models.voxel import starts_coarse
    from toolkit.pipelines.commands import validate_config

    with pytest.raises(ToolkitError, match="coarse_resolution=0"):
        validate_config(model_config("fast", upsample_steps=[], upsample_fractions=[]))
    validate_config(model_config("fast", upsample_steps=[]))  # it grows at 0.35 of the budget alone
    for ok in ({"coarse_resolution": 0}, {"coarse_resolution": 192}, {"resolution": 64}):
        cfg = model_config("fast", upsample_steps=[], upsample_fractions=[], **ok)
        assert not starts_coarse(cfg)
        validate_config(cfg)
    assert starts_coarse(model_config("fast"))
