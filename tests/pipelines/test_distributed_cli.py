"""``toolkit train``, ``render`` and ``eval`` under ``python -m torch.distributed.run`` (2 CPU ranks, gloo)."""

from __future__ import annotations

import csv
import json
import os
import subprocess
import sys

import imageio.v3 as iio
import numpy as np
import pytest
import torch

from pipeline_fixtures import ROOT, TINY_MODEL, run_toolkit, tiny_dataset

pytestmark = pytest.mark.slow  # each torchrun launch starts three Pythons that import torch


def torchrun(*args, nproc: int = 2) -> subprocess.CompletedProcess:
    env = dict(os.environ, PYTHONPATH=str(ROOT), MPLBACKEND="Agg", OMP_NUM_THREADS="1")
    cmd = [sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc-per-node", str(nproc),
           "-m", "toolkit", *map(str, args)]
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=300, env=env, cwd=ROOT)
    assert proc.returncode == 0, f"exit {proc.returncode}\nstdout:\n{proc.stdout}\nstderr:\n{proc.stderr}"
    return proc


def rows(run):
    with open(run / "metrics.csv") as fh:
        return list(csv.DictReader(fh))


def test_torchrun_train_then_resume_in_one_process_then_in_two(tmp_path):
    data = tiny_dataset(tmp_path)
    run = tmp_path / "run"
    common = ["--val-every", 10, *TINY_MODEL, "--quiet"]
    proc = torchrun("train", data, "--out", run, "--steps", 20, *common)
    assert proc.stdout.count("stopped at step 20") == 1  # rank 0 alone reports
    assert sorted(p.name for p in run.iterdir()) == ["checkpoint.pt", "metrics.csv", "psnr.png", "val"]
    assert sorted(p.name for p in (run / "val").iterdir()) == ["step_000010.png", "step_000020.png"]
    assert [int(r["step"]) for r in rows(run)] == [1, 10, 20]  # one writer: no row twice
    two = torch.load(run / "checkpoint.pt", weights_only=True)
    assert (two["step"], two["world_size"], len(two["generator_states"])) == (20, 2, 2)

    run_toolkit("train", data, "--out", run, "--steps", 30, *common, "--resume")  # one process continues it
    one = torch.load(run / "checkpoint.pt", weights_only=True)
    assert (one["step"], one["world_size"]) == (30, 1)
    assert [int(r["step"]) for r in rows(run)] == [1, 10, 20, 30]
    assert not all(torch.equal(two["model"][k], one["model"][k]) for k in one["model"])  # it trained on

    torchrun("train", data, "--out", run, "--steps", 40, *common, "--resume")  # and two ranks continue that
    again = torch.load(run / "checkpoint.pt", weights_only=True)
    assert (again["step"], again["world_size"]) == (40, 2)
    got = rows(run)
    assert [int(r["step"]) for r in got] == [1, 10, 20, 30, 40]
    seconds = [float(r["seconds"]) for r in got]
    assert seconds == sorted(seconds) and seconds[-1] > seconds[2]  # the clock carried over both resumes


def test_torchrun_render_and_eval_match_one_process(tmp_path):
    data = tiny_dataset(tmp_path)
    run = tmp_path / "run"
    run_toolkit("train", data, "--out", run, "--steps", 10, "--val-every", 10, *TINY_MODEL, "--quiet")
    ckpt = run / "checkpoint.pt"
    run_toolkit("render", ckpt, "--out", tmp_path / "one", "--frames", 5, "--outputs", "rgb,depth", "--quiet")
    torchrun("render", ckpt, "--out", tmp_path / "two", "--frames", 5, "--outputs", "rgb,depth", "--quiet")
    for kind in ("rgb", "depth"):
        names = sorted(p.name for p in (tmp_path / "one" / kind).iterdir())
        assert names == [f"{i:04d}.png" for i in range(5)]
        assert sorted(p.name for p in (tmp_path / "two" / kind).iterdir()) == names
        for n in names:  # 5 frames over 2 ranks: 3 and 2, put back in order
            assert np.array_equal(iio.imread(tmp_path / "one" / kind / n), iio.imread(tmp_path / "two" / kind / n)), (kind, n)
        assert np.array_equal(iio.imread(tmp_path / "one" / f"{kind}.gif"), iio.imread(tmp_path / "two" / f"{kind}.gif"))

    single = json.loads(run_toolkit("eval", ckpt, "--split", "val").stdout)
    out = torchrun("eval", ckpt, "--split", "val").stdout.strip().splitlines()
    assert len(out) == 1  # one JSON object, from rank 0
    multi = json.loads(out[0])
    assert multi.keys() == single.keys()
    for k in single:
        if isinstance(single[k], (str, dict, bool)) or single[k] is None:  # e.g. pose_alignment
            assert multi[k] == single[k], k
        elif k != "seconds_per_frame":
            assert multi[k] == pytest.approx(single[k], rel=1e-6), k
    assert multi["num_images"] == 2 and len(multi["psnr_per_image"]) == 2
