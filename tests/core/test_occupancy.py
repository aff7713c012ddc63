"""Occupancy grid: box clipping, masks, updates, checkpoint buffers, and skipping that never drops a ray."""

from __future__ import annotations

import pytest
import torch
from torch.nn import functional as F

from toolkit.data import load_npz
from toolkit.data.demo_scene import make_demo_dataset
from toolkit.models import build_model
from toolkit.occupancy import OccupancyGrid
from toolkit.data import PixelRaySampler
from toolkit.rays import RayBundle, camera_rays
from toolkit.samplers import StratifiedSampler


def _rays(origins, dirs, near=2.0, far=6.0):
    return RayBundle.from_tensors(torch.tensor(origins), F.normalize(torch.tensor(dirs), dim=-1), near, far)


def test_clip_moves_samples_into_the_box_and_masks_misses():
    grid = OccupancyGrid([-1, -1, -1, 1, 1, 1], resolution=4)
    rays = _rays([[0.0, 0, -4], [5.0, 5, -4]], [[0.0, 0, 1], [0.0, 0, 1]])
    samples = StratifiedSampler(32).train()(rays, generator=torch.Generator().manual_seed(0))
    clipped, s = grid(rays, samples)
    assert clipped.near[0].item() == pytest.approx(3.0) and clipped.far[0].item() == pytest.approx(5.0)
    assert s.t_starts[0].min() >= 3.0 - 1e-6 and s.t_ends[0].max() <= 5.0 + 1e-6
    assert s.num_samples == 32 and bool((s.deltas >= 0).all())
    assert s.mask[0].all() and not s.mask[1].any()



def test_moved_samples_keep_their_relative_place_and_masks_match_a_world_lookup():
    """The cell-unit test of the samples of clipped rays agrees with :meth:`lookup` on their world positions."""
    gen = torch.Generator().manual_seed(3)
    grid = OccupancyGrid([-1.0, -0.5, -1.5, 1.0, 1.5, 0.5], resolution=16)
    grid.occupied.copy_(torch.rand(16, 16, 16, generator=gen) < 0.3)
    N = 512
    origins = F.normalize(torch.randn(N, 3, generator=gen), dim=-1) * 4.0
    dirs = F.normalize(-origins + 1.5 * torch.randn(N, 3, generator=gen), dim=-1)
    rays = RayBundle.from_tensors(origins, dirs, 2.0, 6.0)
    samples = StratifiedSampler(64).train()(rays, generator=gen)
    clipped, s = grid(rays, samples)
    hit = (clipped.far > clipped.near)[:, 0]
    assert 100 < int(hit.sum()) < N  # some rays miss the box
    # relative placement: (t' - near') / (far' - near') == (t - near) / (far - near) on every hit ray
    u_old = (samples.edges - rays.near) / (rays.far - rays.near)
    u_new = (s.edges - clipped.near) / (clipped.far - clipped.near).clamp_min(1e-12)
    assert torch.allclose(u_new[hit], u_old[hit], atol=1e-4)
    expected = grid.lookup(s.positions) & hit[:, None] & (s.deltas > 0)
    assert int(expected.sum()) > 1000
    assert torch.equal(s.mask, expected)

def test_update_marks_a_cube_and_decays_slowly():
    grid = OccupancyGrid([-1, -1, -1, 1, 1, 1], resolution=8, update_every=4)
    cube = lambda x: 100.0 * (x.abs().amax(dim=-1) < 0.5).float()
    assert not grid.update(3, cube)
    assert grid.update(4, cube)
    assert grid.occupied_fraction == pytest.approx(0.125)
    assert grid.lookup(torch.tensor([[0.0, 0, 0], [0.9, 0.9, 0.9]])).tolist() == [True, False]
    grid.update(8, lambda x: torch.zeros(x.shape[0]))   # the moving maximum keeps the cube a while
    assert grid.occupied_fraction == pytest.approx(0.125)
    state = grid.state_dict()
    assert {"aabb", "density", "occupied"} <= set(state)


def test_early_termination_drops_only_samples_behind_an_opaque_wall():
    grid = OccupancyGrid([-1, -1, -1, 1, 1, 1], resolution=4, early_stop_eps=1e-4)
    rays = _rays([[0.0, 0, -4]], [[0.0, 0, 1]])
    samples = StratifiedSampler(40, jitter=False)(rays)
    wall = lambda x: torch.where(x[:, 2] > 0.0, torch.full_like(x[:, 0], 1e4), torch.zeros_like(x[:, 0]))
    _, s = grid(rays, samples, density_fn=wall)
    z = (s.t_mids[0] - 4.0)
    kept = s.mask[0]
    assert kept[z < 0].all()                  # everything in front of the wall
    assert kept[z > 0].sum() == 1             # the first sample in the wall, nothing behind it
    with pytest.raises(ValueError, match="aabb"):
        OccupancyGrid([1, 1, 1, 0, 0, 0])
    with pytest.raises(ValueError, match="early_stop_eps"):
        OccupancyGrid([-1, -1, -1, 1, 1, 1], early_stop_eps=2.0)


def _psnr(a, b):
    return -10 * torch.log10(F.mse_loss(a, b)).item()


def test_skipping_never_drops_a_ray_the_dense_field_colours(tmp_path):
    """Train a tiny fast model without skipping; its occupancy grid must not change the render (< 0.1 dB)."""
    torch.manual_seed(0)
    ds = load_npz(make_demo_dataset(tmp_path / "demo.npz", size=24, n_train=10, n_val=1, n_test=1))
    cfg = {"model": "fast", "aabb": [-1.2, -1.2, -1.2, 1.2, 1.2, 1.2], "resolution": 32, "occupancy_resolution": 16,
           "num_samples": 64, "warmup_samples": 0, "occupancy_warmup_steps": 0}   # default thresholds
    model = build_model(cfg)
    occ = model.sample_filter
    occ.skip_empty, occ.early_stop_eps = False, 0.0       # the dense field: every sample in the box
    opt = torch.optim.Adam(model.param_groups(0.1), lr=0.1)
    tr = ds.split("train")
    sampler = PixelRaySampler(tr.images, tr.cameras, ds.near, ds.far, torch.Generator().manual_seed(0))
    for step in range(1, 151):
        rays, rgb = sampler.sample(512)
        out = model(rays)
        loss = sum(model.loss_dict(out, rgb).values())
        opt.zero_grad()
        loss.backward()
        opt.step()
    for k in range(1, 11):                              # as in training: an update every 16 steps
        occ.update(16 * k, model.field.density)
    assert 0.0 < occ.occupied_fraction < 0.8          # the grid did find empty space
    model.eval()
    val = ds.split("val")
    rays = camera_rays(val.cameras, 0, ds.near, ds.far)
    gt = val.images[0].reshape(-1, 3)
    with torch.no_grad():
        dense = model(rays)["rgb"]
        occ.skip_empty, occ.early_stop_eps = True, 1e-4
        fast = model(rays)["rgb"]
    assert _psnr(dense, gt) > 18                        # it did learn the scene
    assert abs(_psnr(fast, gt) - _psnr(dense, gt)) < 0.1
    assert (fast - dense).abs().max() < 0.05
