"""Training callbacks: the loop calls every hook in its place, a callback can stop the run, changes
the loop's rays and loss, and resuming is refused when the callbacks do not match the checkpoint."""

from __future__ import annotations

import pytest
import torch

from toolkit.cameras import Cameras, orbit_poses
from toolkit.data import SceneDataset, Split
from toolkit.errors import ToolkitError
from toolkit.pipelines.callbacks import TrainingCallback
from toolkit.pipelines.train_nerf import train_nerf

TINY = {"model": "vanilla", "width": 8, "depth": 2, "skips": [], "num_samples": 4, "batch_rays": 16, "occupancy": False}


def _dataset():
    cams = Cameras.from_focal(5.0, orbit_poses(4, 4.0), 6, 6)
    g = torch.Generator().manual_seed(0)
    return SceneDataset(train=Split(cams, torch.rand(4, 6, 6, 3, generator=g)),
                        val=Split(cams[:1], torch.rand(1, 6, 6, 3, generator=g)))


class Recorder(TrainingCallback):
    def __init__(self):
        self.calls = []

    def setup(self, state, checkpoint):
        self.calls.append(("setup", state.step, checkpoint is not None))

    def before_step(self, state, fraction):
        self.calls.append(("before_step", state.step, round(fraction, 3)))

    def after_step(self, state):
        self.calls.append(("after_step", state.step))

    def on_log(self, state, row):
        self.calls.append(("on_log", row["step"], row["val_psnr"] is not None))

    def on_validation(self, state, row):
        self.calls.append(("on_validation", row["step"]))

    def checkpoint(self, state, payload):
        payload["recorder_calls"] = len(self.calls)
        self.calls.append(("checkpoint", payload["step"]))

    def on_end(self, state):
        self.calls.append(("on_end", state.step))


def test_every_hook_is_called_in_its_place(tmp_path):
    rec = Recorder()
    result = train_nerf(_dataset(), TINY, tmp_path, steps=4, val_every=2, log_every=2, progress=False, callbacks=[rec])
    assert result.step == 4
    assert rec.calls[0] == ("setup", 0, False)
    assert [c for c in rec.calls if c[0] == "before_step"] == [("before_step", s, s / 4) for s in (1, 2, 3, 4)]
    assert [c[1] for c in rec.calls if c[0] == "after_step"] == [1, 2, 3, 4]
    assert [c for c in rec.calls if c[0] == "on_log"] == [("on_log", 1, False), ("on_log", 2, True), ("on_log", 4, True)]
    assert [c[1] for c in rec.calls if c[0] == "on_validation"] == [2, 4]
    # checkpoints every val_every steps and the final one; on_end last
    assert [c[1] for c in rec.calls if c[0] == "checkpoint"] == [2, 4, 4] and rec.calls[-1] == ("on_end", 4)
    saved = torch.load(tmp_path / "checkpoint.pt", weights_only=True)
    assert saved["recorder_calls"] == len(rec.calls) - 2  # the entry a callback added is in the checkpoint


class StopAtStep(TrainingCallback):
    def __init__(self, step, hook):
        self.step, self.hook = step, hook

    def after_step(self, state):
        if self.hook == "after_step" and state.step == self.step:
            state.stop = True

    def on_validation(self, state, row):
        if self.hook == "on_validation" and row["step"] == self.step:
            state.stop = True


@pytest.mark.parametrize("hook, last", [("after_step", 3), ("on_validation", 3)])
def test_a_callback_stops_the_run(tmp_path, hook, last):
    result = train_nerf(_dataset(), TINY, tmp_path, steps=50, val_every=2, progress=False,
                        callbacks=[StopAtStep(3 if hook == "after_step" else 2, hook)])
    assert result.step == last and not result.interrupted
    assert result.history[-1]["step"] == last and result.history[-1]["val_psnr"] is not None  # the last step is validated


class Constant(TrainingCallback):
    def loss(self, state):
        return torch.tensor(1.0)


def test_a_loss_hook_adds_its_term_to_the_step_loss(tmp_path):
    plain = train_nerf(_dataset(), TINY, tmp_path / "a", steps=3, log_every=1, progress=False)
    more = train_nerf(_dataset(), TINY, tmp_path / "b", steps=3, log_every=1, progress=False, callbacks=[Constant()])
    assert [r["loss"] + 1.0 for r in plain.history] == pytest.approx([r["loss"] for r in more.history], abs=1e-6)
    for p, q in zip(plain.model.parameters(), more.model.parameters()):  # a constant moves no weight
        assert torch.equal(p, q)


def test_callbacks_must_be_training_callbacks(tmp_path):
    with pytest.raises(TypeError, match="TrainingCallback"):
        train_nerf(_dataset(), TINY, tmp_path, steps=1, progress=False, callbacks=[object()])


def test_a_rays_hook_changes_what_the_model_sees(tmp_path):
    class Shifted(TrainingCallback):
        def rays(self, state, rays, cameras):
            return rays.__class__.from_tensors(rays.origins + 100.0, rays.directions, rays.near, rays.far)

    plain = train_nerf(_dataset(), TINY, tmp_path / "a", steps=2, progress=False)
    moved = train_nerf(_dataset(), TINY, tmp_path / "b", steps=2, progress=False, callbacks=[Shifted()])
    assert plain.history[0]["loss"] != moved.history[0]["loss"]


def test_resume_needs_the_callbacks_the_run_was_trained_with(tmp_path):
    train_nerf(_dataset(), {"model": "fast", "resolution": 8, "occupancy_resolution": 4, "num_samples": 8,
                            "coarse_resolution": 0}, tmp_path, steps=2, progress=False, refine_poses=True)
    with pytest.raises(ToolkitError, match="trained with pose refinement; resume it the same way"):
        train_nerf(_dataset(), {"model": "fast"}, tmp_path, steps=3, progress=False, resume=True)
