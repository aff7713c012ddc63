"""Data-parallel training on torch.distributed (gloo, CPU): two ranks equal one process on the same rays.

The two ranks are spawned with ``torch.multiprocessing`` and join a gloo group through a file
rendezvous. To make the comparison exact, both runs draw their rays from one shared stream: the
ray sampler is replaced by one that draws the *global* batch from a fixed generator and hands each
rank its slice (one process takes it whole), and the samplers' jitter is off. The trainer's
gradient averaging, the broadcast clock and the occupancy updates are the real ones.
"""

from __future__ import annotations

import datetime
import os
import time

import pytest
import torch
import torch.distributed as tdist
import torch.multiprocessing as mp

from pipeline_fixtures import tiny_dataset

from toolkit import distributed
from toolkit.data import PixelRaySampler, load_dataset
from toolkit.models import build_model
from toolkit.pipelines import train_log, train_state
from toolkit.pipelines import train_nerf as train_module

pytestmark = pytest.mark.slow  # two spawned ranks importing torch: about 30 s on 2 cores

STEPS, RANKS, BATCH = 5, 2, 32  # BATCH rays per rank: the global batch is RANKS * BATCH
CONFIGS = {
    "vanilla": {"model": "vanilla", "width": 16, "depth": 2, "skips": [], "num_samples": 8, "batch_rays": BATCH},
    # occupancy refreshed at every warm-up step and every 2nd after it: the grid is exercised in 5 steps;
    # no sparsity term (its mean over a rank's samples is not the mean over the global batch's)
    "fast": {"model": "fast", "resolution": 16, "occupancy_resolution": 8, "num_samples": 16, "warmup_samples": 8,
             "occupancy_update_every": 2, "occupancy_warmup_steps": 2, "sparsity_weight": 0.0, "batch_rays": BATCH},
}


class SharedRays(PixelRaySampler):
    """The rank's slice of a global batch drawn from one fixed stream (whatever the trainer's generator)."""

    def __init__(self, images, cameras, near, far, generator=None):
        super().__init__(images, cameras, near, far, torch.Generator().manual_seed(1234))

    def sample(self, n, per_image=False):
        rays, rgb = super().sample(n * distributed.world_size())
        r = distributed.rank()
        return rays[r * n:(r + 1) * n], rgb[r * n:(r + 1) * n]


def _no_jitter(cfg):
    model = build_model(cfg)
    model.sampler.jitter = False
    return model


def _patch(setattr_):
    setattr_(train_state, "PixelRaySampler", SharedRays)
    setattr_(train_state, "build_model", _no_jitter)


def _train(data, cfg, out, steps=STEPS, resume=False):
    # the lr decays over STEPS whatever the stop, so a run stopped early and resumed follows the same schedule
    return train_module.train_nerf(load_dataset(data), cfg, out, steps=steps, val_every=STEPS, progress=False,
                                   checkpoint_minutes=None, device="cpu", lr_decay_steps=STEPS, resume=resume)


def _helpers(rank, folder):
    # a gradient on rank 0 only is averaged (halved) on both; one on no rank stays None
    a, b = torch.nn.Parameter(torch.zeros(3)), torch.nn.Parameter(torch.zeros(2))
    if rank == 0:
        a.grad = torch.tensor([2.0, 4.0, 6.0])
    distributed.GradientAllReduce([a, b])()
    # 5 items over 2 ranks (3 and 2) come back in order on rank 0
    items = [f"item{i}" for i in distributed.shard(5)]
    torch.save({"a": a.grad, "b_is_none": b.grad is None, "gathered": distributed.gather_to_main(5, items),
                "floats": distributed.broadcast_floats(float(rank) + 0.5), "mean": distributed.all_mean(float(rank))},
               os.path.join(folder, f"helpers-rank{rank}.pt"))


def _rank_main(rank, world, folder, data):
    torch.set_num_threads(1)
    # a deadlock (ranks that disagree on the step count) fails in a minute instead of gloo's 30
    tdist.init_process_group("gloo", init_method=f"file://{folder}/rendezvous", rank=rank, world_size=world,
                             timeout=datetime.timedelta(seconds=60))
    try:
        _helpers(rank, folder)
        _patch(setattr)
        for name, cfg in CONFIGS.items():
            res = _train(data, cfg, os.path.join(folder, f"run-{name}"))
            torch.save({k: v.clone() for k, v in res.model.state_dict().items()}, os.path.join(folder, f"{name}-rank{rank}.pt"))
        # with the trainer's own per-rank ray streams (and jitter): straight through, and stopped then resumed
        train_state.PixelRaySampler, train_state.build_model = PixelRaySampler, build_model
        for name, stop in (("straight", STEPS), ("stopped", 3)):
            _train(data, CONFIGS["vanilla"], os.path.join(folder, f"run-{name}"), steps=stop)
        _train(data, CONFIGS["vanilla"], os.path.join(folder, "run-stopped"), resume=True)
        # a time budget, with validations (rank 0 only, outside the clock) that the other rank waits
        # for inside its next step: its own clock would run out steps before rank 0's
        validate = train_log.validate
        train_log.validate = lambda *a, **k: (time.sleep(0.2), validate(*a, **k))[1]
        res = train_module.train_nerf(load_dataset(data), CONFIGS["vanilla"], os.path.join(folder, "run-minutes"), steps=None,
                                      minutes=0.02, val_every=10, progress=False, checkpoint_minutes=None, device="cpu")
        torch.save({"step": res.step, "seconds": res.seconds}, os.path.join(folder, f"minutes-rank{rank}.pt"))
    finally:
        tdist.destroy_process_group()


def _relative(a: torch.Tensor, b: torch.Tensor) -> float:
    a, b = a.double(), b.double()
    return float((a - b).norm() / b.norm().clamp_min(1e-12))


@pytest.fixture(scope="module")
def two_rank_runs(tmp_path_factory):
    folder = tmp_path_factory.mktemp("ddp")
    data = tiny_dataset(folder)
    mp.spawn(_rank_main, args=(RANKS, str(folder), str(data)), nprocs=RANKS, join=True)
    return folder, data


@pytest.mark.parametrize("name", sorted(CONFIGS))
def test_two_ranks_equal_one_process_on_the_same_rays(name, two_rank_runs, tmp_path, monkeypatch):
    folder, data = two_rank_runs
    ranks = [torch.load(folder / f"{name}-rank{r}.pt", weights_only=True) for r in range(RANKS)]
    _patch(monkeypatch.setattr)
    one = _train(data, dict(CONFIGS[name], batch_rays=RANKS * BATCH), tmp_path / "one").model.state_dict()
    half = _train(data, CONFIGS[name], tmp_path / "half").model.state_dict()  # rank 0's rays only
    init = _train(data, CONFIGS[name], tmp_path / "init", steps=0).model.state_dict()
    floats = [k for k, v in one.items() if v.is_floating_point()]
    for k, v in one.items():
        # every rank holds the same weights and buffers (occupancy grid included), bit for bit
        assert torch.equal(ranks[0][k], ranks[1][k]), k
        if v.is_floating_point():
            assert _relative(ranks[0][k], v) <= 1e-5, (k, _relative(ranks[0][k], v))
        else:  # the occupancy grid's cells
            assert torch.equal(ranks[0][k], v), k
    # the check can fail: the weights moved, and training on rank 0's rays alone lands elsewhere, by
    # over 100 times the tolerance (measured: 3e-3 to 1e-2 moved, 5e-3 to 0.4 apart)
    assert max(_relative(one[k], init[k]) for k in floats) > 1e-3
    assert max(_relative(half[k], one[k]) for k in floats) > 1e-3


def test_the_ranks_checkpoint_holds_every_ranks_ray_stream(two_rank_runs):
    folder, _ = two_rank_runs
    ckpt = torch.load(folder / "run-vanilla" / "checkpoint.pt", weights_only=True)
    assert ckpt["world_size"] == RANKS and ckpt["step"] == STEPS and len(ckpt["generator_states"]) == RANKS
    assert torch.equal(ckpt["generator_states"][0], ckpt["generator_state"])
    assert not torch.equal(ckpt["generator_states"][0], ckpt["generator_states"][1])  # seed + rank: two streams
    # rank 0 alone wrote: one metrics file, no lock or backup left behind
    assert sorted(p.name for p in (folder / "run-vanilla").iterdir()) == ["checkpoint.pt", "metrics.csv", "psnr.png", "val"]


def test_a_run_resumed_by_as_many_ranks_continues_bit_identically(two_rank_runs):
    folder, _ = two_rank_runs
    straight = torch.load(folder / "run-straight" / "checkpoint.pt", weights_only=True)
    resumed = torch.load(folder / "run-stopped" / "checkpoint.pt", weights_only=True)
    assert straight["step"] == resumed["step"] == STEPS
    for k, v in straight["model"].items():
        assert torch.equal(v, resumed["model"][k]), k
    for a, b in zip(straight["generator_states"], resumed["generator_states"]):
        assert torch.equal(a, b)
    # and the per-rank streams were in use: these runs differ from the shared-ray runs above
    other = torch.load(folder / "vanilla-rank0.pt", weights_only=True)
    assert not all(torch.equal(v, other[k]) for k, v in straight["model"].items())


def test_a_time_budget_ends_on_the_same_step_on_every_rank(two_rank_runs):
    folder, _ = two_rank_runs
    ends = [torch.load(folder / f"minutes-rank{r}.pt", weights_only=True) for r in range(RANKS)]
    assert ends[0]["step"] == ends[1]["step"] >= 2  # rank 0's clock, broadcast, decided for both (how many: the load's)
    assert ends[0]["seconds"] == ends[1]["seconds"] >= 0.02 * 60
    ckpt = torch.load(folder / "run-minutes" / "checkpoint.pt", weights_only=True)
    assert ckpt["step"] == ends[0]["step"]


def test_the_collectives_average_gather_and_broadcast(two_rank_runs):
    folder, _ = two_rank_runs
    got = [torch.load(folder / f"helpers-rank{r}.pt", weights_only=True) for r in range(RANKS)]
    for g in got:
        assert g["a"].tolist() == [1.0, 2.0, 3.0] and g["b_is_none"]
        assert g["floats"] == (0.5,) and g["mean"] == (0.5,)
    assert got[0]["gathered"] == [f"item{i}" for i in range(5)] and got[1]["gathered"] is None
