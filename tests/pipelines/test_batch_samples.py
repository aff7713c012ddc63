"""A ``batch_samples`` target: each step draws as many rays as make that many field evaluations."""

from __future__ import annotations

import csv

import pytest
import torch

from toolkit.cameras import Cameras, orbit_poses
from toolkit.checkpoints import load_checkpoint
from toolkit.data import SceneDataset, Split
from toolkit.models import MODEL_PRESETS, Model, build_model
from toolkit.pipelines.train_nerf import next_batch, train_nerf
from toolkit.rays import RayBundle

TINY = {"model": "vanilla", "width": 8, "depth": 2, "skips": [], "num_samples": 4, "batch_rays": 64,
        "occupancy": False}


def _dataset():
    cams = Cameras.from_focal(5.0, orbit_poses(3, 4.0), 8, 8)
    g = torch.Generator().manual_seed(0)
    return SceneDataset(train=Split(cams, torch.rand(3, 8, 8, 3, generator=g)))


def _rays(n):
    return RayBundle.from_tensors(torch.zeros(n, 3), torch.tensor([[0.0, 0, 1]]).expand(n, 3), 2.0, 6.0)


def test_the_mlp_presets_count_every_pass():
    vanilla = build_model(dict(TINY))
    hierarchical = build_model(dict(TINY, model="hierarchical", num_fine_samples=8))
    merged = build_model(dict(TINY, model="hierarchical", num_fine_samples=8, merge_coarse_samples=True))
    for model in (vanilla, hierarchical, merged):
        model(_rays(5))
    assert vanilla.samples_evaluated() == 5 * 4
    assert hierarchical.samples_evaluated() == 5 * (4 + 8)
    assert merged.samples_evaluated() == 5 * (4 + 4 + 8)  # the fine pass sees the coarse samples too
    with_filter = build_model(dict(TINY, occupancy=True, occupancy_resolution=4, aabb=[-1, -1, -1, 1, 1, 1]))
    with_filter.sample_filter.occupied.zero_()  # nothing occupied: no sample reaches the field
    with_filter(_rays(5))
    assert with_filter.samples_evaluated() == 0


def test_a_step_draws_the_rays_that_make_the_target(tmp_path):
    # with the filter: the first step draws the smallest batch (64 / 16 = 4 rays), the next ones what
    # the last step's evaluations per ray make (rays that miss the box cost nothing)
    cfg = dict(TINY, occupancy=True, occupancy_resolution=4, batch_samples=32)
    result = train_nerf(_dataset(), cfg, tmp_path, steps=3, log_every=1, progress=False)
    rays = [r["rays"] for r in result.history]
    assert rays[0] == 4 and all(4 <= n <= 64 for n in rays)
    expected = next_batch(32, rays[-1], result.model.samples_evaluated(), 64)
    assert load_checkpoint(tmp_path / "checkpoint.pt")["batch_rays_now"] == expected
    with open(tmp_path / "metrics.csv") as fh:
        assert [int(row["rays"]) for row in csv.DictReader(fh)] == rays


def test_the_reference_path_keeps_its_fixed_batch(tmp_path):
    result = train_nerf(_dataset(), dict(TINY, batch_samples=32), tmp_path, steps=2, log_every=1, progress=False)
    assert [r["rays"] for r in result.history] == [64, 64]
    assert result.model.samples_evaluated() == 64 * 4



def test_hierarchical_sizes_its_batch_by_its_evaluations_by_default(tmp_path):
    # the preset's own batch_rays (4096) and batch_samples: its first step draws the smallest batch, as
    # vanilla's does, not 4096 rays of 64 + 192 evaluations each through an uncarved grid
    cfg = {"model": "hierarchical", "width": 8, "depth": 2, "skips": [], "num_samples": 4, "num_fine_samples": 8,
           "occupancy_resolution": 4}
    result = train_nerf(_dataset(), cfg, tmp_path, steps=2, log_every=1, progress=False)
    rays = [r["rays"] for r in result.history]
    assert rays[0] == 4096 // 16 and result.model.sample_filter is not None

class _Carving(Model):
    """A model whose rays cost 64 evaluations at first and 4 from step 4 on, as a carving grid's do."""

    def __init__(self, cfg):
        super().__init__()
        self.colour = torch.nn.Parameter(torch.zeros(3))
        self.step, self.rays = 0, 0

    def before_step(self, step, optimizer=None, fraction=None):
        self.step = step

    def forward(self, rays, outputs=("rgb",), background=None, generator=None):
        self.rays = rays.numel()
        return {"rgb": self.colour.expand(self.rays, 3)}

    def density(self, positions):
        return torch.zeros(positions.shape[:-1])

    def samples_evaluated(self):
        return self.rays * (64 if self.step < 4 else 4)


def test_the_batch_grows_as_the_rays_get_cheaper_and_survives_a_resume(tmp_path, monkeypatch):
    defaults = {"batch_rays": 4096, "batch_samples": 32768, "num_samples": 64, "lr": 1e-2, "lr_final": 1e-2}
    monkeypatch.setitem(MODEL_PRESETS, "carving", (defaults, _Carving))
    result = train_nerf(_dataset(), {"model": "carving"}, tmp_path, steps=3, log_every=1, progress=False)
    # the first step draws the smallest batch (4096 / 16), then 32768 / 64 rays
    assert [r["rays"] for r in result.history] == [256, 512, 512]
    result = train_nerf(_dataset(), {"model": "carving"}, tmp_path, steps=6, log_every=1, progress=False, resume=True)
    # step 4 is the first cheap one: it still drew 512 rays, then the batch grows to its cap
    assert [r["rays"] for r in result.history] == [256, 512, 512, 512, 4096, 4096]


def test_next_batch_keeps_to_its_bounds():
    assert next_batch(32768, 4096, 4096 * 64, 4096) == 512
    assert next_batch(32768, 4096, 4096 * 1000, 4096) == 256  # a sixteenth of the cap at least
    assert next_batch(32768, 100, 100, 4096) == 4096  # at most the cap
    assert next_batch(32768, 100, None, 4096) == 4096  # a model that does not count: a fixed batch


def test_a_negative_target_is_an_error(tmp_path):
    with pytest.raises(Exception, match="batch_samples"):
        train_nerf(_dataset(), dict(TINY, batch_samples=-1), tmp_path, steps=1, progress=False)
