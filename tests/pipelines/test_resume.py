"""A run killed with SIGKILL continues from its last checkpoint with --resume."""

from __future__ import annotations

import csv
import os
import signal
import subprocess
import sys
import time

import pytest
import torch

from pipeline_fixtures import ROOT, TINY_MODEL, run_toolkit, tiny_dataset

pytestmark = pytest.mark.slow  # end-to-end runs of the commands


def test_sigkill_then_resume_continues_from_checkpoint(tmp_path):
    data = tiny_dataset(tmp_path)
    out = tmp_path / "run"
    env = dict(os.environ, PYTHONPATH=str(ROOT), OMP_NUM_THREADS="1", MPLBACKEND="Agg")
    cmd = [sys.executable, "-m", "toolkit", "train", str(data), "--out", str(out), "--steps", "100000", "--val-every", "10",
           "--checkpoint-every", "10", *TINY_MODEL, "--quiet"]
    proc = subprocess.Popen(cmd, env=env, cwd=ROOT, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    ckpt_path = out / "checkpoint.pt"
    deadline = time.time() + 120
    try:
        while time.time() < deadline:
            if ckpt_path.exists():
                try:
                    if torch.load(ckpt_path, weights_only=True)["step"] >= 20:
                        break
                except Exception:
                    pass  # being replaced right now: the rename is atomic, so retry
            time.sleep(0.2)
        else:
            raise AssertionError("no checkpoint within 120 s")
        time.sleep(0.3)  # let it run past the checkpoint, so rows beyond it exist
    finally:
        proc.send_signal(signal.SIGKILL)
        proc.wait()
    killed = torch.load(ckpt_path, weights_only=True)
    k = killed["step"]
    assert k >= 20 and k % 10 == 0

    # a resume with nothing left to train writes back exactly the weights it restored (a fresh
    # initialisation, or a load that silently skipped a tensor, would differ)
    run_toolkit("train", data, "--out", out, "--steps", k, "--val-every", 10, "--checkpoint-every", 10, *TINY_MODEL,
                "--resume", "--quiet")
    restored = torch.load(ckpt_path, weights_only=True)
    assert restored["step"] == k
    for n in killed["model"]:
        assert torch.equal(killed["model"][n], restored["model"][n]), n

    target = k + 15
    run_toolkit("train", data, "--out", out, "--steps", target, "--val-every", 10, "--checkpoint-every", 10, *TINY_MODEL,
                "--resume", "--quiet")
    with open(out / "metrics.csv") as fh:
        rows = list(csv.DictReader(fh))
    steps = [int(r["step"]) for r in rows]
    assert steps == sorted(set(steps)), "rows were duplicated or reordered by the resume"
    assert steps[-1] == target
    resumed = torch.load(ckpt_path, weights_only=True)
    assert resumed["step"] == target
    # the training clock continues from the checkpoint's, it does not restart at zero
    before = [float(r["seconds"]) for r in rows if int(r["step"]) <= k]
    after = [float(r["seconds"]) for r in rows if int(r["step"]) > k]
    assert after and min(after) >= max(before)
    # and the resumed steps trained on from there
    assert not all(torch.equal(killed["model"][n], resumed["model"][n]) for n in killed["model"])
