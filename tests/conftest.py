"""Shared fixtures for the test suite: the real-data path helper and the Lego fixture.

The tests mirror the package: ``core/`` (cameras, rays, samplers, encodings, fields, rendering,
occupancy), ``models/``, ``data/``, ``pipelines/`` (commands end to end), ``calibration``; the
helper modules beside this file (``pipeline_fixtures``, ``calibration_fixtures``) import from any
of them. End-to-end runs carry the ``slow`` marker: ``python -m pytest -m "not slow"`` skips them.

The data folder is ``../shared/data`` beside the repository root (``<repo>/../shared/data``),
overridable with the environment variable ``TOOLKIT_DATA``. Tests that need a file skip with a
reason when it is absent.
"""

from __future__ import annotations

import os
import shutil
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))  # the helper modules, for tests in subfolders

LEGO_FILE = "lego_200x200.npz"


def data_dir() -> Path:
    """The folder holding the real data (``$TOOLKIT_DATA`` or ``<repo>/../shared/data``)."""
    env = os.environ.get("TOOLKIT_DATA")
    if env:
        return Path(env)
    return Path(__file__).resolve().parents[2] / "shared" / "data"


@pytest.fixture(scope="session")
def lego_npz():
    """The Lego 200x200 arrays as a dict of numpy arrays; skips if the file is absent."""
    path = data_dir() / LEGO_FILE
    if not path.is_file():
        pytest.skip(f"real data {path} not found (set TOOLKIT_DATA to the folder holding {LEGO_FILE})")
    with np.load(path) as z:
        return {k: z[k] for k in z.files}


@pytest.fixture(scope="module")
def ext():
    """``toolkit.kernels`` freshly built (its cache of a failed build cleared); skips without a C++ compiler.

    The fused-kernel tests (``core/test_fused_*.py``) take it. It lives here, not in a
    ``core/conftest.py``: a second ``conftest`` module would shadow this one for the tests'
    ``from conftest import data_dir``.
    """
    from toolkit import kernels

    if shutil.which(os.environ.get("CXX", "c++")) is None and shutil.which("g++") is None:
        pytest.skip("no C++ compiler (c++/g++) on PATH: the fused kernels cannot be built")
    kernels._reset()
    assert kernels.available(), f"the fused kernels failed to build: {kernels._failed}"
    return kernels


@pytest.fixture(autouse=True)
def _seed():
    """Every test starts from the same global seed (tests that draw random numbers also pass their own generators)."""
    torch.manual_seed(0)
    np.random.seed(0)
    yield
