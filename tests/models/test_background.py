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


def test_the_direction_map_has_finite_gradients_at_its_poles():
    """Straight up and down, azimuth and elevation are singular; the map's gradients to the
    directions (which pose refinement follows) stay finite there."""
    sky = DirectionalBackground((4, 8))
    with torch.no_grad():
        sky.grid.table.normal_()
    poles = torch.tensor([[0.0, 0.0, 1.0], [0.0, 0.0, -1.0], [1e-9, 0.0, 1.0], [0.6, 0.0, 0.8]], requires_grad=True)
    sky(poles).sum().backward()
    assert torch.isfinite(poles.grad).all(), poles.grad
    # the map's pole rows hold a colour per azimuth; a pole reads the one of azimuth 0
    near = F.normalize(torch.tensor([[1e-4, 0.0, 1.0], [1e-4, 0.0, -1.0]]), dim=-1)
    torch.testing.assert_close(sky(near), sky(poles[:2].detach()), atol=1e-3, rtol=0)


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


def _glossy_floor_views(cams):
    """Rays of every camera and their colours over a glossy floor: a texture whose look changes
    with the view by a highlight around one mirrored direction (a lamp reflected in varnish)."""
    from toolkit.fields import GroundBackground

    lamp = F.normalize(torch.tensor([0.4, 0.2, 1.0]), dim=0)
    floor = GroundBackground([-1, -1, 0, 1, 1, 1])
    rays, colours = [], []
    for i in range(len(cams)):
        r = camera_rays(cams, i, 0.1, 10.0)
        d, o = r.directions.reshape(-1, 3), r.origins.reshape(-1, 3)
        hit, xy = floor.hits_floor(d, o)
        mirrored = d * torch.tensor([1.0, 1.0, -1.0])
        sheen = 2.0 * torch.exp(-(1.0 - mirrored @ lamp) / 0.05)
        colour = torch.sigmoid(torch.logit(floor_colour(xy)) + sheen[:, None])
        rays.append((d[hit], o[hit]))
        colours.append(colour[hit])
    return rays, colours


def test_a_glossy_floor_is_predicted_from_new_places_only_with_its_reflection():
    """The floor's reflection term (one map by the mirrored direction, shared by the whole floor)
    carries a sheen seen from the training cameras to cameras between them; a matte floor holds
    only its mean look there."""
    from toolkit.fields import GroundBackground
    from toolkit.metrics import psnr

    torch.manual_seed(0)
    cams = Cameras.from_focal(24.0, orbit_poses(24, 3.0, elevation_deg=65.0), 24, 24)
    train_idx, val_idx = list(range(0, 24, 2)), list(range(1, 24, 4))
    rays, colours = _glossy_floor_views(cams)
    d_tr = torch.cat([rays[i][0] for i in train_idx]); o_tr = torch.cat([rays[i][1] for i in train_idx])
    c_tr = torch.cat([colours[i] for i in train_idx])
    scores = {}
    for reflection in (0, 16):
        bg = GroundBackground([-1, -1, 0, 1, 1, 1], resolution=64, sky_resolution=(4, 8), reflection_resolution=reflection)
        opt = torch.optim.Adam(bg.parameters(), lr=0.1)
        for _ in range(300):
            opt.zero_grad()
            F.mse_loss(bg(d_tr, o_tr), c_tr).backward()
            opt.step()
        with torch.no_grad():
            scores[reflection] = float(psnr(torch.cat([bg(*rays[i]) for i in val_idx]), torch.cat([colours[i] for i in val_idx])))
    # measured: matte 20.4 dB, reflecting 40.3 dB on the held-out cameras
    assert scores[16] > 34.0, scores
    assert scores[16] > scores[0] + 12.0, scores


def test_the_reflection_term_is_checked_and_finite_at_the_extremes():
    from toolkit.fields import ContractedBackground, GroundBackground

    with pytest.raises(ValueError, match="reflection_resolution"):
        GroundBackground([-1, -1, 0, 1, 1, 1], reflection_resolution=1)
    with pytest.raises(ValueError, match="reflection_lr_scale"):
        GroundBackground([-1, -1, 0, 1, 1, 1], reflection_resolution=4, reflection_lr_scale=0.0)
    with pytest.raises(ValueError, match="needs a floor"):
        ContractedBackground([-1, -1, 0, 1, 1, 1], reflection_resolution=8)
    bg = ContractedBackground([-1, -1, -0.01, 1, 1, 1], resolution=8, num_samples=8, floor_resolution=8,
                              reflection_resolution=4)
    with torch.no_grad():
        bg.floor.reflection_map.table.normal_(0.0, 30.0)  # a map far out of range saturates, never overflows
    # straight down, grazing the floor, parallel to it, straight up
    d = F.normalize(torch.tensor([[0.0, 0.0, -1.0], [1.0, 0.0, -1e-7], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]]), dim=-1)
    d.requires_grad_(True)
    o = torch.tensor([[3.0, 0.0, 2.0]]).expand(4, 3)
    out = bg(d, o)
    out.sum().backward()
    assert torch.isfinite(out).all() and ((out >= 0) & (out <= 1)).all(), out
    assert torch.isfinite(d.grad).all() and all(torch.isfinite(p.grad).all() for p in bg.parameters() if p.grad is not None)
    # a matte floor leaves the room's colour as it was
    matte = ContractedBackground([-1, -1, -0.01, 1, 1, 1], resolution=8, num_samples=8, floor_resolution=8)
    matte.load_state_dict({k: v for k, v in bg.state_dict().items() if "reflection_map" not in k and "gloss" not in k})
    with torch.no_grad():
        bg.floor.reflection_map.table.zero_()
    torch.testing.assert_close(bg.eval()(d.detach(), o), matte.eval()(d.detach(), o))


def test_the_ground_floor_adds_its_reflection_to_the_texture_logit():
    """The floor's colour is sigmoid(texture + reflection): a reflection can darken a saturated texel
    to grey (no clamp of the texture's colour before the logits are added)."""
    from toolkit.fields import GroundBackground

    bg = GroundBackground([-1, -1, 0, 1, 1, 1], resolution=4, sky_resolution=(2, 4), reflection_resolution=4)
    with torch.no_grad():
        bg.plane.table.fill_(12.0)
        bg.reflection_map.table.fill_(-12.0 / bg.reflection_lr_scale)
    d = F.normalize(torch.tensor([[0.3, 0.2, -1.0], [0.0, 0.0, -1.0]]), dim=-1)
    o = torch.tensor([[0.0, 0.0, 2.0]]).expand(2, 3)
    torch.testing.assert_close(bg(d, o), torch.full((2, 3), 0.5))
    texture, reflection = bg.floor_logits(d, bg.hits_floor(d, o)[1])
    torch.testing.assert_close(texture, torch.full((2, 3), 12.0))
    torch.testing.assert_close(reflection, torch.full((2, 3), -12.0))
    assert GroundBackground([-1, -1, 0, 1, 1, 1], resolution=4).floor_logits(d, torch.zeros(2, 2))[1] is None


def test_a_room_checkpoint_from_before_the_reflection_loads_matte():
    """Checkpoints whose config predates the floor's reflection rebuild a matte floor, weights and all."""
    from toolkit.models import build_model, model_config, stored_config

    cfg = model_config("fast", resolution=8, occupancy_resolution=4, background_model="room",
                       aabb=[-1, -1, -0.01, 1, 1, 1], outer_resolution=8, ground_resolution=8)
    assert build_model(cfg).background_field.floor.reflection_map is not None  # reflecting by default
    old = build_model(dict(cfg, reflection_resolution=0))
    old_config = {k: v for k, v in cfg.items() if not k.startswith("reflection")}
    rebuilt = build_model(stored_config(old_config))
    rebuilt.load_state_dict(old.state_dict())  # strict: the same tables, no reflection map
    assert rebuilt.background_field.floor.reflection_map is None
