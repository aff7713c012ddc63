"""Learned backgrounds: what lies outside the box is a colour by view direction, and a capture asks for it."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from torch.nn import functional as F

from toolkit.cameras import Cameras, orbit_poses
from toolkit.data import SceneDataset, Split, load_npz, save_npz
from toolkit.fields import DirectionalBackground
from toolkit.pipelines.train_nerf import train_nerf
from toolkit.rays import camera_rays


def sky(directions: torch.Tensor) -> torch.Tensor:
    """A smooth environment: colour by direction, no geometry at all."""
    return 0.5 + 0.35 * F.normalize(directions, dim=-1) * torch.tensor([1.0, -0.8, 0.6])


def _sky_dataset(n=12, size=16):
    cams = Cameras.from_focal(size * 0.8, orbit_poses(n, 4.0, elevation_deg=20.0), size, size)
    images = torch.stack([sky(camera_rays(cams, i, 2.0, 6.0).directions) for i in range(n)])
    return SceneDataset(train=Split(cams[:-2], images[:-2]), val=Split(cams[-2:], images[-2:]), near=2.0, far=6.0,
                        aabb=(-1, -1, -1, 1, 1, 1))


def test_background_shapes_and_frame():
    bg = DirectionalBackground((4, 8), up=(0, 1, 0))
    d = F.normalize(torch.randn(3, 5, 3), dim=-1)
    out = bg(d)
    assert out.shape == (3, 5, 3) and bool(((out > 0) & (out < 1)).all())
    torch.testing.assert_close(bg.frame @ bg.frame.T, torch.eye(3))
    with pytest.raises(ValueError, match="up"):
        DirectionalBackground((4, 8), up=(0, 0, 0))


def test_a_scene_of_pure_background_is_learned_only_with_a_background_model(tmp_path):
    ds = _sky_dataset()
    base = {"model": "fast", "resolution": 16, "occupancy_resolution": 8, "num_samples": 32, "batch_rays": 512,
            "background_resolution": [16, 32]}
    with_bg = train_nerf(ds, dict(base, background_model="directional"), tmp_path / "bg", steps=150, val_every=150,
                         progress=False)
    without = train_nerf(ds, base, tmp_path / "none", steps=150, val_every=150, progress=False)
    assert with_bg.val_psnr > 28.0, with_bg.val_psnr
    assert with_bg.val_psnr > without.val_psnr + 3.0, (with_bg.val_psnr, without.val_psnr)
    # the box stays (nearly) empty: the background explains the images
    rays = camera_rays(ds.val.cameras, 0, 2.0, 6.0)
    opacity = with_bg.model.eval().render_rays(rays, ("opacity",))["opacity"]
    assert float(opacity.mean()) < 0.2


def test_the_mlp_presets_learn_a_background_at_a_grid_lr(tmp_path):
    ds = _sky_dataset()
    base = {"model": "vanilla", "width": 32, "depth": 2, "skips": [], "num_samples": 16, "batch_rays": 512,
            "occupancy_resolution": 8, "background_resolution": [16, 32], "lr": 5e-3, "lr_final": 5e-4}
    with_bg = train_nerf(ds, dict(base, background_model="directional"), tmp_path / "bg", steps=150, val_every=150,
                         progress=False)
    without = train_nerf(ds, base, tmp_path / "none", steps=150, val_every=150, progress=False)
    groups = with_bg.model.param_groups(5e-3)
    assert len(groups) == 2 and groups[1]["lr"] == pytest.approx(0.1)  # background_lr, not the network's
    assert {id(p) for p in groups[1]["params"]} == {id(p) for p in with_bg.model.background_field.parameters()}
    assert with_bg.val_psnr > 26.0, with_bg.val_psnr  # measured 28.2 (and 9.8 without a background)
    assert with_bg.val_psnr > without.val_psnr + 3.0, (with_bg.val_psnr, without.val_psnr)
    # the box of a scene that is all background renders empty, and the run says so (once); without a
    # background field the box paints the sky and is not empty
    assert len(with_bg.warnings) == 1 and "the scene box renders empty" in with_bg.warnings[0], with_bg.warnings
    assert without.warnings == []


def test_a_dataset_asks_for_its_background_model(tmp_path):
    p = save_npz(tmp_path / "c.npz", np.zeros((2, 4, 4, 3), np.uint8), orbit_poses(2, 4.0).numpy(), 4.0,
                 aabb=[-1, -1, -1, 1, 1, 1], background_model="directional")
    ds = load_npz(p)
    assert ds.scene_config() == {"aabb": [-1.0, -1.0, -1.0, 1.0, 1.0, 1.0], "background_model": "directional"}
    r = train_nerf(ds, {"model": "fast", "resolution": 8, "occupancy_resolution": 4, "num_samples": 8, "batch_rays": 16},
                   tmp_path / "run", steps=1, progress=False)
    assert isinstance(r.model.background_field, DirectionalBackground)
    r = train_nerf(ds, {"model": "fast", "resolution": 8, "occupancy_resolution": 4, "num_samples": 8, "batch_rays": 16,
                        "background_model": "none"}, tmp_path / "run2", steps=1, progress=False)
    assert r.model.background_field is None  # an explicit setting wins


def floor_colour(xy: torch.Tensor) -> torch.Tensor:
    """A smooth floor texture on z = 0 that extends far beyond the box."""
    x, y = xy.unbind(-1)
    return torch.stack([0.5 + 0.3 * torch.sin(1.5 * x), 0.5 + 0.3 * torch.cos(1.2 * y), 0.4 + 0.2 * torch.sin(x + y)], -1)


def _floor_dataset(n=14, size=16):
    from toolkit.fields import GroundBackground

    cams = Cameras.from_focal(size * 0.7, orbit_poses(n, 3.0, elevation_deg=35.0), size, size)
    images = []
    for i in range(n):
        rays = camera_rays(cams, i, 0.1, 10.0)
        hit, xy = GroundBackground([-1, -1, 0, 1, 1, 1]).hits_floor(rays.directions, rays.origins)
        images.append(torch.where(hit[..., None], floor_colour(xy), sky(rays.directions)))
    images = torch.stack(images)
    return SceneDataset(train=Split(cams[:-2], images[:-2]), val=Split(cams[-2:], images[-2:]), near=0.1, far=10.0,
                        aabb=(-1, -1, 0.05, 1, 1, 1))


def test_a_floor_beyond_the_box_needs_the_ground_model(tmp_path):
    """Seen from many places, a floor is not a colour by direction (parallax); the ground model holds it."""
    ds = _floor_dataset()
    base = {"model": "fast", "resolution": 16, "occupancy_resolution": 8, "num_samples": 32, "batch_rays": 512,
            "background_resolution": [16, 32], "ground_resolution": 64}
    ground = train_nerf(ds, dict(base, background_model="ground"), tmp_path / "g", steps=200, val_every=200, progress=False)
    directional = train_nerf(ds, dict(base, background_model="directional"), tmp_path / "d", steps=200, val_every=200,
                             progress=False)
    # measured: ground 19.0 dB val / 29.5 dB train, directional 13.0 / 17.3 (12 views of 16x16: the
    # val views see floor the train views barely do)
    assert ground.history[-1]["train_psnr"] > 26.0, ground.history[-1]
    assert ground.val_psnr > directional.val_psnr + 4.0, (ground.val_psnr, directional.val_psnr)


def test_contraction_maps_space_into_the_cube():
    from toolkit.fields import contract

    x = torch.randn(2000, 3) * torch.logspace(-1, 4, 2000)[:, None]
    y = contract(x)
    r_in, r_out = x.abs().amax(-1), y.abs().amax(-1)
    assert bool((r_out <= 2).all())
    inside = r_in <= 1
    torch.testing.assert_close(y[inside], x[inside])  # the unit cube is untouched
    torch.testing.assert_close(r_out[~inside], 2 - 1 / r_in[~inside])  # distance r lands at 2 - 1/r
    # directions are kept, and the map is continuous at the cube's surface
    torch.testing.assert_close(F.normalize(y, dim=-1), F.normalize(x, dim=-1))
    edge = torch.tensor([[1.0, 0.3, -0.2]])
    torch.testing.assert_close(contract(edge * (1 + 1e-6)), edge, atol=1e-5, rtol=0)


def test_contracted_background_starts_behind_the_box():
    from toolkit.fields import ContractedBackground

    bg = ContractedBackground([-1, -1, -1, 1, 1, 1], resolution=8, num_samples=8)
    o = torch.tensor([[0.0, 0.0, -3.0], [0.0, 0.0, 0.0], [5.0, 0.0, -3.0]])  # through, from inside, beside
    d = torch.tensor([[0.0, 0.0, 1.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])
    assert bg.start_distance(d, o).tolist() == [4.0, 1.0, 3.0]
    out = bg.eval()(d, o)
    assert out.shape == (3, 3) and bool(torch.isfinite(out).all())
    # every ray ends on the opaque sky: the weights sum to one, so a constant colour table renders exactly
    with torch.no_grad():
        bg.field.color_grid.table.fill_(0.0)
    torch.testing.assert_close(bg(d, o), torch.full((3, 3), 0.5))
    # a wider contraction unit: the same start behind the box, the same exact constant colour
    wide = ContractedBackground([-1, -1, -1, 1, 1, 1], resolution=8, num_samples=8, contraction=4.0)
    assert wide.start_distance(d, o).tolist() == [4.0, 1.0, 3.0]
    torch.testing.assert_close(wide.unit, torch.full((3,), 4.0))
    with torch.no_grad():
        wide.field.color_grid.table.fill_(0.0)
    torch.testing.assert_close(wide(d, o), torch.full((3, 3), 0.5))
    with pytest.raises(ValueError, match="contraction"):
        ContractedBackground([-1, -1, -1, 1, 1, 1], contraction=0.5)


def wall_colour(p: torch.Tensor) -> torch.Tensor:
    """A textured room: the walls of the cube |x|_inf = 4 around a unit box, coloured by position."""
    return torch.stack([0.5 + 0.3 * torch.sin(1.7 * p[..., 0] + p[..., 2]), 0.5 + 0.3 * torch.cos(1.3 * p[..., 1]),
                        0.45 + 0.25 * torch.sin(p[..., 0] - p[..., 1] + 0.8 * p[..., 2])], -1)


def _room_dataset(n=16, size=16, wall=4.0):
    cams = Cameras.from_focal(size * 0.7, orbit_poses(n, 2.5, elevation_deg=25.0), size, size)
    images = []
    for i in range(n):
        rays = camera_rays(cams, i, 0.1, 10.0)
        o, d = rays.origins, rays.directions
        inv = 1.0 / torch.where(d.abs() < 1e-9, torch.full_like(d, 1e-9), d)
        t = torch.maximum((wall - o) * inv, (-wall - o) * inv).amin(-1)  # leaving the room's cube
        images.append(wall_colour(o + t[..., None] * d))
    images = torch.stack(images)
    idx = torch.arange(n)
    val = idx % 4 == 1
    return SceneDataset(train=Split(cams[~val], images[~val]), val=Split(cams[val], images[val]), near=0.1, far=10.0,
                        aabb=(-1, -1, -1, 1, 1, 1))


def test_walls_at_a_finite_distance_need_the_contracted_model(tmp_path):
    """A room seen from cameras that move inside it has parallax a colour by direction cannot hold."""
    ds = _room_dataset()
    base = {"model": "fast", "resolution": 16, "occupancy_resolution": 8, "num_samples": 16, "batch_rays": 512,
            "background_resolution": [16, 32], "outer_resolution": 32, "outer_samples": 24, "lr": 0.1}
    contracted = train_nerf(ds, dict(base, background_model="contracted"), tmp_path / "c", steps=200, val_every=200,
                            progress=False)
    directional = train_nerf(ds, dict(base, background_model="directional"), tmp_path / "d", steps=200, val_every=200,
                             progress=False)
    assert contracted.val_psnr > directional.val_psnr + 2.0, (contracted.val_psnr, directional.val_psnr)


def test_the_room_model_ends_downward_rays_on_the_floor():
    """background_model "room": a contracted room whose rays going down end on the floor's texture."""
    from toolkit.fields import ContractedBackground
    from toolkit.models import build_model

    bg = ContractedBackground([-1, -1, -0.01, 1, 1, 1], resolution=8, num_samples=8, floor_resolution=8)
    o = torch.tensor([[0.0, 0.0, 2.0], [3.0, 0.0, 2.0], [3.0, 0.0, 2.0]])
    d = F.normalize(torch.tensor([[0.0, 0.1, -1.0], [0.0, 0.0, -1.0], [0.0, 0.3, 1.0]]), dim=-1)
    torch.testing.assert_close(bg.floor.floor_distance(d, o)[:2], torch.tensor([2.0 / float(d[0, 2].abs()), 2.0]))
    assert bg.start_distance(d, o)[1].item() == pytest.approx(1.505)  # beside the box: from the box centre's depth
    with torch.no_grad():  # an empty room (no density), a green floor, a red sky
        bg.field.density_grid.table.fill_(-30.0)
        bg.field.color_grid.table[:, 0] = 5.0
        bg.field.color_grid.table[:, 1:] = -5.0
        bg.floor.plane.table[:, 1] = 5.0
        bg.floor.plane.table[:, [0, 2]] = -5.0
    out = bg.eval()(d, o)
    assert out[:2, 1].min() > 0.99 and out[:2, 0].max() < 0.01  # down: the floor
    assert out[2, 0] > 0.99 and out[2, 1] < 0.01  # up: the sky
    model = build_model({"model": "fast", "resolution": 8, "occupancy_resolution": 4, "background_model": "room",
                         "aabb": [-1, -1, -0.01, 1, 1, 1], "outer_resolution": 8, "ground_resolution": 8})
    assert isinstance(model.background_field, ContractedBackground) and model.background_field.floor is not None
