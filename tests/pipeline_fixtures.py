"""Tiny datasets and settings shared by the pipeline tests (seconds per run on 2 cores)."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

from toolkit.data.demo_scene import make_demo_dataset

ROOT = Path(__file__).resolve().parents[1]

# a model small enough that 20 steps take about a second
TINY_MODEL = ["--width", "16", "--depth", "2", "--num-samples", "8", "--batch-rays", "64"]


def tiny_dataset(folder: Path, size: int = 12) -> Path:
    return make_demo_dataset(folder / "tiny.npz", size=size, n_train=6, n_val=2, n_test=3, seed=1)


def run_toolkit(*args, timeout: float = 300, check_rc: int | None = 0) -> subprocess.CompletedProcess:
    env = dict(os.environ, PYTHONPATH=str(ROOT), MPLBACKEND="Agg", OMP_NUM_THREADS="1")
    proc = subprocess.run([sys.executable, "-m", "toolkit", *map(str, args)], capture_output=True, text=True,
                          timeout=timeout, env=env, cwd=ROOT)
    if check_rc is not None:
        assert proc.returncode == check_rc, f"exit {proc.returncode}\nstdout:\n{proc.stdout}\nstderr:\n{proc.stderr}"
    return proc
