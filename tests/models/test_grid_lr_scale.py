"""The fast model's ``grid_lr_scale``: what a capture's npz asks for reaches the fast model (only), scales every table's lr, and an explicit setting wins."""

import numpy as np
import pytest
import torch

from toolkit.cameras import orbit_poses
from toolkit.data import load_npz, save_npz
from toolkit.models import build_model
from toolkit.pipelines.train_nerf import train_nerf

SMALL = {"model": "fast", "resolution": 8, "occupancy_resolution": 4, "num_samples": 8, "batch_rays": 16}


def _lrs(model, lr=0.1):
    return sorted(g["lr"] for g in model.param_groups(lr))


def test_grid_lr_scale_scales_every_group():
    plain, scaled = build_model(dict(SMALL)), build_model(dict(SMALL, grid_lr_scale=0.3))
    assert np.allclose(_lrs(scaled), [0.3 * v for v in _lrs(plain)])
    assert len(_lrs(plain)) >= 2  # the density table (x density_lr_scale) and the colour table at least
    for key in ("grid_lr_scale", "density_lr_scale", "view_lr_scale"):
        for bad in (0.0, -1.0, float("nan"), float("inf"), "fast"):
            with pytest.raises(ValueError, match=f"{key} must be a number > 0"):
                build_model(dict(SMALL, **{key: bad}))


def test_a_capture_asks_for_it_and_only_the_fast_model_takes_it(tmp_path):
    poses = orbit_poses(2, 4.0).numpy()
    images = np.random.default_rng(0).integers(0, 255, (2, 4, 4, 3), dtype=np.uint8)
    capture = load_npz(save_npz(tmp_path / "c.npz", images, poses, 4.0, grid_lr_scale=0.3))
    assert capture.grid_lr_scale == pytest.approx(0.3) and capture.scene_config()["grid_lr_scale"] == pytest.approx(0.3)
    fast = train_nerf(capture, dict(SMALL), tmp_path / "a", steps=1, progress=False).model
    assert fast.grid_lr_scale == pytest.approx(0.3)
    told = train_nerf(capture, dict(SMALL, grid_lr_scale=1.0), tmp_path / "b", steps=1, progress=False).model
    assert told.grid_lr_scale == 1.0
    vanilla = {"model": "vanilla", "width": 8, "depth": 2, "skips": [], "num_samples": 4, "batch_rays": 16}
    r = train_nerf(capture, vanilla, tmp_path / "v", steps=1, progress=False)
    ck = torch.load(tmp_path / "v" / "checkpoint.pt", weights_only=False)
    assert "grid_lr_scale" not in ck["config"] and r.step == 1
    plain = load_npz(save_npz(tmp_path / "p.npz", images, poses, 4.0))
    assert plain.grid_lr_scale is None and "grid_lr_scale" not in plain.scene_config()
    np.savez(tmp_path / "bad.npz", **dict(np.load(tmp_path / "p.npz"), grid_lr_scale=np.float32(-1)))
    with pytest.raises(Exception, match="grid_lr_scale must be a number > 0"):
        load_npz(tmp_path / "bad.npz")
    with pytest.raises(ValueError, match="grid_lr_scale"):
        save_npz(tmp_path / "x.npz", images, poses, 4.0, grid_lr_scale=0)
