"""Training budgets: the learning rate follows a time budget, checkpoints come on a wall-clock interval."""

from __future__ import annotations

import math

import pytest
import torch

import toolkit.pipelines.train_state as train_module
from toolkit.cameras import Cameras, orbit_poses
from toolkit.data import SceneDataset, Split
from toolkit.pipelines.train_nerf import budget_fraction, lr_at, train_nerf

# the reference path: a 64^3 occupancy refresh would cost this tiny model more than its steps do
TINY = {"model": "vanilla", "width": 8, "depth": 2, "skips": [], "num_samples": 4, "batch_rays": 16,
        "lr": 1e-2, "lr_final": 1e-4, "occupancy": False}


def _dataset():
    cams = Cameras.from_focal(5.0, orbit_poses(3, 4.0), 6, 6)
    g = torch.Generator().manual_seed(0)
    return SceneDataset(train=Split(cams, torch.rand(3, 6, 6, 3, generator=g)))


def _decayed(lr: float) -> float:
    """How far along the log-linear schedule from lr 1e-2 to 1e-4 an lr is (0 at the start, 1 at the end)."""
    return math.log(1e-2 / lr) / math.log(1e-2 / 1e-4)


def test_a_time_budget_ends_at_lr_final(tmp_path):
    result = train_nerf(_dataset(), TINY, tmp_path, steps=None, minutes=0.03, log_every=1, progress=False)
    lrs = [r["lr"] for r in result.history]
    assert result.step > 20 and lrs == sorted(lrs, reverse=True)
    assert _decayed(lrs[-1]) > 0.9, f"after the whole time budget the lr is {lrs[-1]:.3g}, not near lr_final 1e-4"
    assert _decayed(lrs[len(lrs) // 2]) == pytest.approx(result.history[len(lrs) // 2]["seconds"] / 1.8, abs=0.1)


def test_a_step_budget_decays_over_its_steps(tmp_path):
    result = train_nerf(_dataset(), TINY, tmp_path, steps=40, log_every=1, progress=False)
    assert [round(_decayed(r["lr"]), 6) for r in result.history][::13] == [round(s / 40, 6) for s in (1, 14, 27, 40)]


def test_budget_fraction_takes_the_budget_that_ends_first():
    assert budget_fraction(10, 30.0, 100, 1.0) == 0.5
    assert budget_fraction(80, 30.0, 100, 1.0) == 0.8
    assert budget_fraction(500, 300.0, 100, 1.0) == 1.0
    assert lr_at({"lr": 1.0, "lr_final": 0.01}, 0.5) == pytest.approx(0.1)


def test_checkpoints_on_a_wall_clock_interval(tmp_path, monkeypatch):
    saved = []
    real = train_module.save_checkpoint
    monkeypatch.setattr(train_module, "save_checkpoint",
                        lambda path, obj, **kw: (saved.append(obj["step"]), real(path, obj, **kw))[1])
    train_nerf(_dataset(), TINY, tmp_path / "a", steps=6, val_every=1000, checkpoint_every=1000,
               checkpoint_minutes=1e-9, progress=False)
    assert saved == [1, 2, 3, 4, 5, 6, 6]  # every step (the interval has always passed), then the final one
    saved.clear()
    train_nerf(_dataset(), TINY, tmp_path / "b", steps=6, val_every=1000, checkpoint_every=1000, progress=False)
    assert saved == [6]  # the default 5-minute interval never came: only the final checkpoint
    with pytest.raises(ValueError, match="checkpoint_minutes"):
        train_nerf(_dataset(), TINY, tmp_path / "c", steps=1, checkpoint_minutes=0, progress=False)


def test_the_dataset_box_travels_into_the_model_unless_set(tmp_path):
    ds = _dataset()
    ds.aabb = (-0.5, -0.4, -0.3, 0.5, 0.4, 0.3)
    fast = {"model": "fast", "resolution": 8, "occupancy_resolution": 4, "num_samples": 16, "batch_rays": 16}
    r = train_nerf(ds, fast, tmp_path / "a", steps=1, progress=False)
    assert r.model.field.aabb.tolist() == pytest.approx(list(ds.aabb))
    assert torch.load(tmp_path / "a" / "checkpoint.pt", weights_only=True)["scene"]["aabb"] == pytest.approx(list(ds.aabb))
    r = train_nerf(ds, dict(fast, aabb=[-1, -1, -1, 1, 1, 1]), tmp_path / "b", steps=1, progress=False)
    assert r.model.field.aabb.tolist() == [-1, -1, -1, 1, 1, 1]


def test_lr_decay_minutes_keeps_one_schedule_across_a_stop_and_resume(tmp_path):
    # 0.01 then 0.02 minutes of a 0.04-minute schedule: the lr follows seconds / 2.4 throughout, no restart
    first = train_nerf(_dataset(), TINY, tmp_path, steps=None, minutes=0.01, lr_decay_minutes=0.04, log_every=1,
                       progress=False)
    assert _decayed(first.history[-1]["lr"]) == pytest.approx(first.history[-2]["seconds"] / 2.4, abs=0.02)
    second = train_nerf(_dataset(), TINY, tmp_path, steps=None, minutes=0.02, lr_decay_minutes=0.04, log_every=1,
                        resume=True, progress=False)
    rows = second.history
    assert [r["lr"] for r in rows] == sorted((r["lr"] for r in rows), reverse=True)  # no jump back up at the resume
    assert _decayed(rows[-1]["lr"]) == pytest.approx(rows[-2]["seconds"] / 2.4, abs=0.02)
    assert 0.35 < _decayed(rows[-1]["lr"]) < 0.55


def test_an_interrupt_inside_a_step_checkpoints_the_last_applied_step(tmp_path):
    """Ctrl-C in the middle of step k saves step k - 1 with its weights, so --resume redoes step k."""
    from toolkit.checkpoints import load_checkpoint
    from toolkit.models.mlp import RadianceFieldModel

    cams = Cameras.from_focal(5.0, orbit_poses(3, 4.0), 4, 4)
    ds = SceneDataset(train=Split(cams, torch.rand(3, 4, 4, 3)), val=Split(cams[:1], torch.rand(1, 4, 4, 3)))
    cfg = {"model": "vanilla", "width": 8, "depth": 2, "skips": [], "num_samples": 4, "batch_rays": 16, "occupancy": False}
    calls = {"n": 0}
    original = RadianceFieldModel.loss_dict

    def interrupt_on_third(self, outputs, target):
        calls["n"] += 1
        if calls["n"] == 3:
            raise KeyboardInterrupt
        return original(self, outputs, target)

    RadianceFieldModel.loss_dict = interrupt_on_third
    try:
        r = train_nerf(ds, cfg, tmp_path / "run", steps=10, val_every=100, progress=False)
    finally:
        RadianceFieldModel.loss_dict = original
    assert r.interrupted and r.step == 2
    assert load_checkpoint(tmp_path / "run" / "checkpoint.pt")["step"] == 2
