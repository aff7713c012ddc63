"""The gallery's own training loop (examples/plot_own_training_loop.py) takes the steps train_nerf takes."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

pytestmark = pytest.mark.slow  # a subprocess that trains the fast preset twice (a few seconds)

ROOT = Path(__file__).resolve().parents[2]


def test_the_own_loop_matches_the_trainer(tmp_path):
    env = dict(os.environ, PYTHONPATH=str(ROOT), MPLBACKEND="Agg", OMP_NUM_THREADS="1")
    proc = subprocess.run([sys.executable, str(ROOT / "examples" / "plot_own_training_loop.py"), "--smoke", "--out",
                           str(tmp_path)], capture_output=True, text=True, timeout=240, env=env, cwd=ROOT)
    assert proc.returncode == 0, proc.stderr
    c = json.loads((tmp_path / "comparison.json").read_text())
    assert c["own_loss_step1"] == pytest.approx(c["trainer_loss_step1"], rel=1e-6)
    assert abs(c["own_val_psnr"] - c["trainer_val_psnr"]) < 0.1
    assert c["trainer_val_psnr"] > 14.5  # it learnt the scene: the val image's mean colour everywhere scores 12.8 dB
