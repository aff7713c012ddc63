"""The fused C++ gather/scatter kernels (toolkit.kernels) against the PyTorch reference path.

Forward and gradients (table and weights) on random tables with many index collisions, float32 and
float64, gradcheck, a VoxelField forward + backward with and without them, the fallback where the
build fails, and ``import toolkit`` building nothing. The tests that need the extension skip only
where there is no C++ compiler; the first run builds it (tens of seconds), later runs load the cache.
"""

from __future__ import annotations

import os
import subprocess
import sys
import warnings
from pathlib import Path

import pytest
import torch

from toolkit import kernels
from toolkit.encodings import _Interp, grid_interpolate
from toolkit.fields import VoxelField

ROOT = Path(__file__).resolve().parents[2]


@pytest.fixture
def threads():
    """Run with 2 torch threads (the parallel scatter paths), restoring the count after."""
    before = torch.get_num_threads()
    torch.set_num_threads(2)
    yield 2
    torch.set_num_threads(before)


def _close(a, b, rtol):
    assert a.shape == b.shape and a.dtype == b.dtype
    scale = float(b.abs().max()) if b.numel() else 0.0
    err = float((a - b).abs().max()) if b.numel() else 0.0
    assert err <= rtol * scale + 1e-12, f"max error {err:.3g} against a scale {scale:.3g}"


def _case(T, M, C, K=8, dtype=torch.float32, seed=0):
    g = torch.Generator().manual_seed(seed)
    table = torch.randn(T, C, generator=g, dtype=dtype)
    idx = torch.randint(T, (M, K), generator=g)
    w = torch.rand(M, K, generator=g, dtype=dtype)
    grad = torch.randn(M, C, generator=g, dtype=dtype)
    return table, idx, w, grad


def _run(fn, table, idx, w, grad):
    t = table.clone().requires_grad_()
    ww = w.clone().requires_grad_()
    out = fn(t, idx, ww)
    out.backward(grad)
    return out.detach(), t.grad, ww.grad


@pytest.mark.parametrize("mode", ["auto", "atomic", "buffers", "serial", "partition"])
@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
@pytest.mark.parametrize("C,M,T", [(1, 100_000, 50), (3, 100_000, 37), (12, 40_000, 20), (27, 20_000, 11),
                                   (3, 50_000, 200_000), (5, 30_000, 7)])
def test_fused_matches_the_reference(ext, threads, monkeypatch, mode, dtype, C, M, T):
    monkeypatch.setattr(kernels, "SCATTER", mode)
    table, idx, w, grad = _case(T, M, C, dtype=dtype, seed=C + M)
    ref = _run(_Interp.apply, table, idx, w, grad)
    got = _run(kernels.fused_interpolate, table, idx, w, grad)
    rtol = 2e-5 if dtype == torch.float32 else 1e-10
    for a, b in zip(got, ref):
        _close(a, b, rtol)


def test_table_gradient_alone_and_one_thread(ext):
    table, idx, w, grad = _case(30, 10_000, 3, seed=1)
    before = torch.get_num_threads()
    try:
        torch.set_num_threads(1)
        t = table.clone().requires_grad_()
        kernels.fused_interpolate(t, idx, w).backward(grad)
    finally:
        torch.set_num_threads(before)
    t_ref = table.clone().requires_grad_()
    _Interp.apply(t_ref, idx, w).backward(grad)
    _close(t.grad, t_ref.grad, 2e-5)


def test_gradcheck_float64(ext, threads):
    g = torch.Generator().manual_seed(3)
    table = torch.randn(6, 3, dtype=torch.float64, generator=g, requires_grad=True)
    idx = torch.randint(6, (9, 8), generator=g)
    w = torch.rand(9, 8, dtype=torch.float64, generator=g, requires_grad=True)
    assert torch.autograd.gradcheck(kernels.fused_interpolate, (table, idx, w))


def test_grid_interpolate_dispatches_and_the_switch_turns_it_off(ext, monkeypatch):
    calls = []
    real = kernels.fused_interpolate
    monkeypatch.setattr(kernels, "fused_interpolate", lambda *a: calls.append(1) or real(*a))
    table, idx, w, _ = _case(10, 100, 3)
    monkeypatch.delenv("TOOLKIT_FUSED_KERNELS", raising=False)
    fused = grid_interpolate(table, idx, w)
    assert calls == [1]
    monkeypatch.setenv("TOOLKIT_FUSED_KERNELS", "0")
    ref = grid_interpolate(table, idx, w)
    assert calls == [1]
    _close(fused, ref, 2e-6)
    monkeypatch.setenv("TOOLKIT_FUSED_KERNELS", "1")
    grid_interpolate(table, idx[:, ::2], w[:, ::2])  # not contiguous: the reference path
    assert calls == [1]


def test_out_of_range_indices_raise(ext):
    table, idx, w, _ = _case(10, 100, 3)
    idx[5, 3] = 10
    with pytest.raises(RuntimeError, match="out of the table's range"):
        kernels.fused_interpolate(table, idx, w)
    idx[5, 3] = -1
    with pytest.raises(RuntimeError, match="out of the table's range"):
        kernels.fused_interpolate(table, idx, w)


def _voxel_pass(field, pos, dirs, seed=0):
    field.zero_grad(set_to_none=True)
    p = pos.clone().requires_grad_()  # the coordinates' gradient too (through the weights)
    out = field(p, dirs)
    g = torch.Generator().manual_seed(seed)
    loss = (out.density * torch.rand(out.density.shape, generator=g)).sum() + (out.rgb * torch.rand(out.rgb.shape, generator=g)).sum()
    loss.backward()
    grads = {n: q.grad.clone() for n, q in field.named_parameters() if q.grad is not None}
    return out.density.detach(), out.rgb.detach(), p.grad, grads


@pytest.mark.parametrize("kw", [dict(sh_degree=1), dict(sh_degree=0, view_sh_degree=2, view_resolution=6)])
def test_voxel_field_fused_equals_reference(ext, threads, monkeypatch, kw):
    torch.manual_seed(0)
    field = VoxelField([-1, -1, -1, 1, 1, 1], resolution=12, **kw)
    with torch.no_grad():
        for q in field.parameters():
            q.normal_(0.0, 0.5)
    pos = torch.rand(20_000, 3) * 2.2 - 1.1  # a few outside the box
    dirs = torch.nn.functional.normalize(torch.randn(20_000, 3), dim=-1)
    monkeypatch.delenv("TOOLKIT_FUSED_KERNELS", raising=False)
    fused = _voxel_pass(field, pos, dirs)
    monkeypatch.setenv("TOOLKIT_FUSED_KERNELS", "0")
    ref = _voxel_pass(field, pos, dirs)
    for a, b in list(zip(fused[:3], ref[:3])):
        _close(a, b, 1e-5)
    assert fused[3].keys() == ref[3].keys() and len(ref[3]) >= 2
    for name in ref[3]:
        _close(fused[3][name], ref[3][name], 2e-5)


@pytest.fixture
def fresh_state():
    kernels._reset()
    yield
    kernels._reset()


def test_a_failed_build_warns_once_and_runs_the_reference(fresh_state, monkeypatch):
    def fail():
        raise RuntimeError("Ninja is required to load C++ extensions")

    monkeypatch.setattr(kernels, "_build", fail)
    monkeypatch.delenv("TOOLKIT_FUSED_KERNELS", raising=False)
    table, idx, w, grad = _case(10, 500, 3)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        got = [_run(grid_interpolate, table, idx, w, grad) for _ in range(3)]
        assert not kernels.available()
    notices = [c for c in caught if "could not build the fused CPU kernels" in str(c.message)]
    assert len(notices) == 1 and "Ninja is required" in str(notices[0].message)
    assert "\n" not in str(notices[0].message)
    ref = _run(_Interp.apply, table, idx, w, grad)
    for run in got:
        for a, b in zip(run, ref):
            assert torch.equal(a, b)
    with pytest.raises(RuntimeError, match="not available"):
        kernels.fused_interpolate(table, idx, w)


def test_the_cache_is_keyed_by_the_source(monkeypatch, tmp_path):
    key = kernels._key()
    monkeypatch.setattr(kernels, "_SOURCE", kernels._SOURCE + "\n// changed\n")
    assert kernels._key() != key
    monkeypatch.setenv("TOOLKIT_KERNEL_CACHE", str(tmp_path))
    assert kernels.cache_dir() == tmp_path
    monkeypatch.delenv("TOOLKIT_KERNEL_CACHE")
    assert kernels.cache_dir() == Path.home() / ".cache" / "toolkit" / "kernels"


def test_import_toolkit_builds_nothing():
    code = ("import sys, toolkit, toolkit.encodings, toolkit.fields, toolkit.models, toolkit.kernels as k; "
            "assert k._ext is None and k._failed is None; "
            "assert not [m for m in sys.modules if m.startswith('toolkit_kernels_')]; "
            "assert 'torch.utils.cpp_extension' not in sys.modules")
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    subprocess.run([sys.executable, "-c", code], check=True, env=env, cwd=ROOT, timeout=120)


def test_the_default_table_gradient_is_deterministic(ext, monkeypatch):
    monkeypatch.setattr(kernels, "SCATTER", "auto")
    table, idx, w, grad = _case(40, 30_000, 3, seed=5)
    before = torch.get_num_threads()
    grads = []
    try:
        for nt in (1, 2, 2):
            torch.set_num_threads(nt)
            grads.append(_run(kernels.fused_interpolate, table, idx, w, grad)[1])
    finally:
        torch.set_num_threads(before)
    assert torch.equal(grads[0], grads[1]) and torch.equal(grads[1], grads[2])
