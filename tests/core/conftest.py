"""Fixtures shared by the fused-kernel tests of this folder."""

from __future__ import annotations

import os
import shutil

import pytest

from toolkit import kernels


@pytest.fixture(scope="module")
def ext():
    """:mod:`toolkit.kernels`, its extension built (or loaded) afresh; skips where no C++ compiler exists."""
    if shutil.which(os.environ.get("CXX", "c++")) is None and shutil.which("g++") is None:
        pytest.skip("no C++ compiler (c++/g++) on PATH: the fused kernels cannot be built")
    kernels._reset()
    assert kernels.available(), f"the fused kernels failed to build: {kernels._failed}"
    return kernels
