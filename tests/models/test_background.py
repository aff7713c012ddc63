"""Learned backgrounds: what lies outside the box is a colour by view direction, and a capture asks for it."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from torch.nn import functional as F

from toolkit.cameras import Cameras, orbit_poses
from toolkit.data import SceneDataset, Split, load_npz, save_npz
from toolkit.fields import DirectionalBackground
from toolkit.metrics import psnr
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
