"""Fused CPU kernels for the grids' weighted gather and its scatter backward, built at first use.

:func:`fused_interpolate` computes what :func:`toolkit.encodings.grid_interpolate`'s reference
PyTorch path does, ``out[m, c] = sum_k w[m, k] * table[idx[m, k], c]``, in one pass over the samples
without the ``(M, K, C)`` intermediate of rows that ``index_select`` + ``bmm`` build; its backward
adds ``w[m, k] * grad[m, c]`` into ``grad_table[idx[m, k], c]`` and, when ``w`` requires a gradient,
``grad_w[m, k] = sum_c table[idx[m, k], c] * grad[m, c]``, in the same pass. float32 and float64.
The same extension holds the voxel model's candidate pass and the 3-D grid corners, whose source
and wiring live in :mod:`toolkit.kernels_sampling`, and its packed weights with early termination
(:mod:`toolkit.kernels_termination`): one build, one cache entry, one switch.

* The extension is a small C++ source compiled with ``torch.utils.cpp_extension`` (``-O3 -fopenmp``,
  ninja and a C++ compiler needed) the first time a call would use it, never at ``import toolkit``;
  that build prints one line and takes tens of seconds. It lands in ``~/.cache/toolkit/kernels``
  (or ``$TOOLKIT_KERNEL_CACHE``) in a folder keyed by a hash of the source, the flags and the torch
  version, so a changed source or another torch rebuilds and later processes just load it.
* Threads: ``at::parallel_for`` (OpenMP), so the kernels use torch's thread count
  (``torch.set_num_threads``). The forward and the weights' gradient split the samples. The
  table's gradient must be right under index collisions: by default each thread owns a slab of
  the table's rows, reads every sample and adds plainly into its own rows only (no atomics, no
  extra memory, and the same sums in the same order whatever the thread count: deterministic).
  :data:`SCATTER` picks another way for measuring: ``"atomic"`` (CAS adds, samples split),
  ``"buffers"`` (a zeroed private gradient per thread, summed at the end) or ``"serial"``.
* ``TOOLKIT_FUSED_KERNELS=0`` in the environment switches the fused path off: ``grid_interpolate``
  then runs the PyTorch reference (read at each call). Where the extension cannot be built (no
  compiler, no ninja) a one-line warning says so, once a process, and the reference path runs, with
  the same numbers to float rounding.

Example:
    >>> import toolkit.kernels as K
    >>> K.enabled() in (True, False)
    True
"""

from __future__ import annotations

import hashlib
import importlib.util
import os
import platform
import sys
import threading
import time
import warnings
from pathlib import Path
from typing import Optional

import torch

from ._sampling_source import CPP_SOURCE as _SAMPLING_SOURCE
from ._termination_source import CPP_SOURCE as _TERMINATION_SOURCE

__all__ = ["available", "enabled", "fused_interpolate", "can_fuse", "cache_dir", "SCATTER"]

#: how the table's gradient is made parallel: "auto" (= "partition": threads own row slabs),
#: "atomic", "buffers" (per-thread copies) or "serial"
SCATTER = "auto"
_MODES = {"auto": 0, "atomic": 1, "buffers": 2, "serial": 3, "partition": 4}

_SOURCE = r"""
#include <torch/extension.h>
#include <ATen/Parallel.h>
#include <atomic>
#include <vector>

namespace {

template <typename T>
inline void atomic_add(T* p, T v) {
  // a relaxed CAS loop (lock cmpxchg on x86); a plain float has no atomic add instruction
  T old, want;
  __atomic_load(p, &old, __ATOMIC_RELAXED);
  do {
    want = old + v;
  } while (!__atomic_compare_exchange(p, &old, &want, true, __ATOMIC_RELAXED, __ATOMIC_RELAXED));
}

template <typename scalar_t, int CS>
void forward_rows(const scalar_t* __restrict__ table, const int64_t* __restrict__ idx,
                  const scalar_t* __restrict__ w, scalar_t* __restrict__ out,
                  int64_t begin, int64_t end, int64_t K, int64_t Cd, int64_t T, std::atomic<bool>& bad) {
  const int64_t C = CS > 0 ? CS : Cd;
  for (int64_t m = begin; m < end; ++m) {
    const int64_t* im = idx + m * K;
    const scalar_t* wm = w + m * K;
    scalar_t* om = out + m * C;
    if (CS > 0) {
      scalar_t acc[CS > 0 ? CS : 1];
      for (int c = 0; c < CS; ++c) acc[c] = 0;
      for (int64_t k = 0; k < K; ++k) {
        const int64_t r = im[k];
        if ((uint64_t)r >= (uint64_t)T) { bad = true; continue; }
        const scalar_t wk = wm[k];
        const scalar_t* row = table + r * CS;
        for (int c = 0; c < CS; ++c) acc[c] += wk * row[c];
      }
      for (int c = 0; c < CS; ++c) om[c] = acc[c];
    } else {
      for (int64_t c = 0; c < C; ++c) om[c] = 0;
      for (int64_t k = 0; k < K; ++k) {
        const int64_t r = im[k];
        if ((uint64_t)r >= (uint64_t)T) { bad = true; continue; }
        const scalar_t wk = wm[k];
        const scalar_t* row = table + r * C;
        for (int64_t c = 0; c < C; ++c) om[c] += wk * row[c];
      }
    }
  }
}

// MODE 0: plain adds into gt (one thread, or a private buffer); 1: atomic adds
template <typename scalar_t, int CS, int MODE>
void backward_rows(const scalar_t* __restrict__ table, const int64_t* __restrict__ idx,
                   const scalar_t* __restrict__ w, const scalar_t* __restrict__ grad,
                   scalar_t* gt, scalar_t* __restrict__ gw,
                   int64_t begin, int64_t end, int64_t K, int64_t Cd, int64_t T, std::atomic<bool>& bad,
                   int64_t lo = 0, int64_t hi = -1) {
  const int64_t C = CS > 0 ? CS : Cd;
  if (hi < 0) hi = T;
  for (int64_t m = begin; m < end; ++m) {
    const int64_t* im = idx + m * K;
    const scalar_t* wm = w + m * K;
    const scalar_t* g = grad + m * C;
    scalar_t gl[CS > 0 ? CS : 1];
    if (CS > 0) for (int c = 0; c < CS; ++c) gl[c] = g[c];
    for (int64_t k = 0; k < K; ++k) {
      const int64_t r = im[k];
      if ((uint64_t)r >= (uint64_t)T) { bad = true; continue; }
      if (gt && r >= lo && r < hi) {
        const scalar_t wk = wm[k];
        scalar_t* row = gt + r * C;
        if (CS > 0) {
          for (int c = 0; c < CS; ++c) {
            if (MODE == 1) atomic_add(row + c, wk * gl[c]); else row[c] += wk * gl[c];
          }
        } else {
          for (int64_t c = 0; c < C; ++c) {
            if (MODE == 1) atomic_add(row + c, wk * g[c]); else row[c] += wk * g[c];
          }
        }
      }
      if (gw) {
        const scalar_t* trow = table + r * C;
        scalar_t s = 0;
        if (CS > 0) { for (int c = 0; c < CS; ++c) s += trow[c] * gl[c]; }
        else { for (int64_t c = 0; c < C; ++c) s += trow[c] * g[c]; }
        gw[m * K + k] = s;
      }
    }
  }
}

void check_args(const at::Tensor& table, const at::Tensor& idx, const at::Tensor& w) {
  TORCH_CHECK(table.dim() == 2 && idx.dim() == 2 && w.dim() == 2, "table (T, C), idx and w (M, K) expected");
  TORCH_CHECK(idx.sizes() == w.sizes(), "idx and w must have the same shape");
  TORCH_CHECK(idx.scalar_type() == at::kLong, "idx must be int64");
  TORCH_CHECK(table.scalar_type() == w.scalar_type(), "table and w must have the same dtype");
  TORCH_CHECK(table.is_contiguous() && idx.is_contiguous() && w.is_contiguous(), "contiguous tensors expected");
  TORCH_CHECK(table.device().is_cpu() && idx.device().is_cpu() && w.device().is_cpu(), "CPU tensors expected");
}

constexpr int64_t GRAIN = 2048;

#define TK_DISPATCH_C(C, NAME, ...)                                        \
  switch (C) {                                                             \
    case 1: { constexpr int NAME = 1; __VA_ARGS__; break; }                \
    case 2: { constexpr int NAME = 2; __VA_ARGS__; break; }                \
    case 3: { constexpr int NAME = 3; __VA_ARGS__; break; }                \
    case 4: { constexpr int NAME = 4; __VA_ARGS__; break; }                \
    case 12: { constexpr int NAME = 12; __VA_ARGS__; break; }              \
    case 24: { constexpr int NAME = 24; __VA_ARGS__; break; }              \
    case 27: { constexpr int NAME = 27; __VA_ARGS__; break; }              \
    default: { constexpr int NAME = 0; __VA_ARGS__; break; }               \
  }

}  // namespace

at::Tensor interp_forward(const at::Tensor& table, const at::Tensor& idx, const at::Tensor& w) {
  check_args(table, idx, w);
  const int64_t M = idx.size(0), K = idx.size(1), T = table.size(0), C = table.size(1);
  auto out = at::empty({M, C}, table.options());
  std::atomic<bool> bad{false};
  AT_DISPATCH_FLOATING_TYPES(table.scalar_type(), "toolkit_interp_forward", [&] {
    const scalar_t* tp = table.data_ptr<scalar_t>();
    const int64_t* ip = idx.data_ptr<int64_t>();
    const scalar_t* wp = w.data_ptr<scalar_t>();
    scalar_t* op = out.data_ptr<scalar_t>();
    TK_DISPATCH_C(C, CS, at::parallel_for(0, M, GRAIN, [&](int64_t b, int64_t e) {
      forward_rows<scalar_t, CS>(tp, ip, wp, op, b, e, K, C, T, bad);
    }));
  });
  TORCH_CHECK(!bad.load(), "grid_interpolate: an index is out of the table's range [0, ", T, ")");
  return out;
}

// returns (grad_table or an undefined tensor, grad_w or an undefined tensor)
std::vector<at::Tensor> interp_backward(const at::Tensor& grad, const at::Tensor& table, const at::Tensor& idx,
                                        const at::Tensor& w, bool need_table, bool need_w, int64_t mode) {
  check_args(table, idx, w);
  TORCH_CHECK(grad.is_contiguous() && grad.scalar_type() == table.scalar_type(), "grad: contiguous, table's dtype");
  const int64_t M = idx.size(0), K = idx.size(1), T = table.size(0), C = table.size(1);
  TORCH_CHECK(grad.dim() == 2 && grad.size(0) == M && grad.size(1) == C, "grad must be (M, C)");
  at::Tensor gt, gw;
  if (need_table) gt = at::zeros({T, C}, table.options());
  if (need_w) gw = at::empty({M, K}, w.options());
  if (!need_table && !need_w) return {gt, gw};
  const int64_t nt = at::in_parallel_region() ? 1 : std::max<int64_t>(1, at::get_num_threads());
  // the work in chunks of GRAIN samples at least, one chunk a thread
  const int64_t chunks = std::max<int64_t>(1, std::min<int64_t>(nt, (M + GRAIN - 1) / GRAIN));
  // auto (0) is the row partition: measured as fast as or faster than atomics and per-thread
  // copies here (benchmarks/results/fused_kernels.md), deterministic, and no extra memory
  const bool buffers = mode == 2, serial = mode == 3, partition = mode == 0 || mode == 4;
  std::atomic<bool> bad{false};
  AT_DISPATCH_FLOATING_TYPES(table.scalar_type(), "toolkit_interp_backward", [&] {
    const scalar_t* tp = table.data_ptr<scalar_t>();
    const int64_t* ip = idx.data_ptr<int64_t>();
    const scalar_t* wp = w.data_ptr<scalar_t>();
    const scalar_t* gp = grad.data_ptr<scalar_t>();
    scalar_t* gtp = need_table ? gt.data_ptr<scalar_t>() : nullptr;
    scalar_t* gwp = need_w ? gw.data_ptr<scalar_t>() : nullptr;
    const int64_t per = (M + chunks - 1) / chunks;
    TK_DISPATCH_C(C, CS, {
      if (chunks == 1 || !need_table || serial) {
        if (chunks == 1 || serial) {
          backward_rows<scalar_t, CS, 0>(tp, ip, wp, gp, gtp, gwp, 0, M, K, C, T, bad);
        } else {  // grad_w only: no collisions
          at::parallel_for(0, M, GRAIN, [&](int64_t b, int64_t e) {
            backward_rows<scalar_t, CS, 0>(tp, ip, wp, gp, nullptr, gwp, b, e, K, C, T, bad);
          });
        }
      } else if (partition) {
        // thread j owns the rows [j T / n, (j + 1) T / n): every thread reads every sample, adds plainly
        at::parallel_for(0, chunks, 1, [&](int64_t b, int64_t e) {
          for (int64_t j = b; j < e; ++j)
            backward_rows<scalar_t, CS, 0>(tp, ip, wp, gp, gtp, nullptr, 0, M, K, C, T, bad,
                                           j * T / chunks, (j + 1) * T / chunks);
        });
        if (need_w) {
          at::parallel_for(0, M, GRAIN, [&](int64_t b, int64_t e) {
            backward_rows<scalar_t, CS, 0>(tp, ip, wp, gp, nullptr, gwp, b, e, K, C, T, bad);
          });
        }
      } else if (buffers) {
        // chunk 0 adds into the gradient itself, chunk j > 0 into a private zeroed copy; then a sum
        std::vector<at::Tensor> bufs(chunks);
        at::parallel_for(0, chunks, 1, [&](int64_t b, int64_t e) {
          for (int64_t j = b; j < e; ++j) {
            scalar_t* dst = gtp;
            if (j > 0) { bufs[j] = at::zeros({T, C}, table.options()); dst = bufs[j].data_ptr<scalar_t>(); }
            backward_rows<scalar_t, CS, 0>(tp, ip, wp, gp, dst, gwp, j * per, std::min(M, (j + 1) * per), K, C, T, bad);
          }
        });
        std::vector<const scalar_t*> src(chunks, nullptr);
        for (int64_t j = 1; j < chunks; ++j) src[j] = bufs[j].data_ptr<scalar_t>();
        at::parallel_for(0, T * C, 1 << 15, [&](int64_t b, int64_t e) {
          for (int64_t j = 1; j < chunks; ++j) {
            const scalar_t* s = src[j];
            for (int64_t i = b; i < e; ++i) gtp[i] += s[i];
          }
        });
      } else {
        at::parallel_for(0, chunks, 1, [&](int64_t b, int64_t e) {
          for (int64_t j = b; j < e; ++j)
            backward_rows<scalar_t, CS, 1>(tp, ip, wp, gp, gtp, gwp, j * per, std::min(M, (j + 1) * per), K, C, T, bad);
        });
      }
    });
  });
  TORCH_CHECK(!bad.load(), "grid_interpolate: an index is out of the table's range [0, ", T, ")");
  return {gt, gw};
}

int64_t num_threads() { return at::get_num_threads(); }
"""

# after the sampling and termination kernels' sources: one module with all of them
_BINDINGS = r"""
PYBIND11_MODULE(TORCH_EXTENSION_NAME, m) {
  m.def("forward", &interp_forward, "fused weighted gather");
  m.def("backward", &interp_backward, "its scatter-add backward (table) and gather backward (w)");
  m.def("num_threads", &num_threads, "at::get_num_threads() as the extension sees it");
  register_sampling(m);
  register_termination(m);
}
"""

# -ffp-contract=off: no multiply-add is fused unless the source asks (std::fma), so the kernels round
# as the reference does; -mfma where torch itself runs its AVX2/AVX512 kernels (an FMA unit)
_CFLAGS = ["-O3", "-fopenmp", "-ffp-contract=off"]
_LDFLAGS = ["-fopenmp"]


def _cflags() -> list:
    fma = (platform.machine().lower() in ("x86_64", "amd64")
           and torch.backends.cpu.get_cpu_capability().upper().startswith("AVX"))
    return _CFLAGS + (["-mfma"] if fma else [])


def _full_source() -> str:
    """The extension's C++: the gather kernels, the sampling and termination kernels, and the bindings."""
    return _SOURCE + _SAMPLING_SOURCE + _TERMINATION_SOURCE + _BINDINGS

_lock = threading.Lock()
_ext = None  # the loaded module
_failed: Optional[str] = None  # why the build failed (then the reference path runs)
_warned = False
#: seconds the last build or load took, and whether it was a build (for the benchmark notes)
last_load: dict = {}


def enabled() -> bool:
    """Whether the environment allows the fused path (``TOOLKIT_FUSED_KERNELS`` not ``0``/``false``/``off``/``no``)."""
    return os.environ.get("TOOLKIT_FUSED_KERNELS", "1").strip().lower() not in ("0", "false", "off", "no")


def cache_dir() -> Path:
    """The folder the extension is built in: ``$TOOLKIT_KERNEL_CACHE`` or ``~/.cache/toolkit/kernels``."""
    root = os.environ.get("TOOLKIT_KERNEL_CACHE")
    return Path(root).expanduser() if root else Path.home() / ".cache" / "toolkit" / "kernels"


def _key() -> str:
    h = hashlib.sha256()
    for part in (_full_source(), torch.__version__, " ".join(_cflags() + _LDFLAGS), sys.version.split()[0]):
        h.update(part.encode())
        h.update(b"\0")
    return h.hexdigest()[:16]


def _build():
    """Build (or load the cached build of) the extension module; raises where it cannot."""
    name = f"toolkit_kernels_{_key()}"
    folder = cache_dir() / name
    so = folder / f"{name}.so"
    if name in sys.modules:
        return sys.modules[name]
    t0 = time.perf_counter()
    if so.exists() and not (folder / "lock").exists():  # a build in progress holds the lock: wait on it below
        spec = importlib.util.spec_from_file_location(name, so)
        mod = importlib.util.module_from_spec(spec)
        spec.loader.exec_module(mod)
        sys.modules[name] = mod
        last_load.update(built=False, seconds=time.perf_counter() - t0, path=str(so))
        return mod
    from torch.utils import cpp_extension

    cpp_extension.verify_ninja_availability()
    folder.mkdir(parents=True, exist_ok=True)
    print(f"toolkit.kernels: building the fused CPU kernels in {folder} (first use; tens of seconds)",
          file=sys.stderr, flush=True)
    mod = cpp_extension.load_inline(name=name, cpp_sources=[_full_source()], extra_cflags=_cflags(),
                                    extra_ldflags=_LDFLAGS, build_directory=str(folder), verbose=False)
    sys.modules[name] = mod
    last_load.update(built=True, seconds=time.perf_counter() - t0, path=str(so))
    return mod


def _load():
    global _ext, _failed, _warned
    if _ext is not None or _failed is not None:
        return _ext
    with _lock:
        if _ext is None and _failed is None:
            try:
                _ext = _build()
            except Exception as e:  # no compiler, no ninja, a failed compile: the reference path
                reason = " ".join(str(e).split())[:300] or type(e).__name__
                _failed = f"{type(e).__name__}: {reason}"
                if not _warned:
                    _warned = True
                    warnings.warn(f"toolkit.kernels: could not build the fused CPU kernels ({_failed}); "
                                  "using the PyTorch reference path", RuntimeWarning, stacklevel=3)
    return _ext


def _reset() -> None:
    """Forget a loaded or failed build (tests)."""
    global _ext, _failed, _warned
    with _lock:
        _ext, _failed, _warned = None, None, False


def available() -> bool:
    """Whether the extension is loaded, building or loading it on the first call (``False``: it cannot be built)."""
    return _load() is not None


def prepare(model: torch.nn.Module) -> bool:
    """Build (or load) the extension now if ``model`` has grids that would use it (modules that say
    ``uses_fused_kernels``, as :class:`toolkit.encodings.DenseGrid` does), so that the first
    build's tens of seconds land before a run's clock starts, not inside its first step or frame.
    ``False`` when the model has no grid, the fused path is off, or the build fails.

    Example:
        >>> prepare(torch.nn.Linear(2, 2))   # no grid: nothing is built
        False
    """
    if not enabled() or not any(getattr(m, "uses_fused_kernels", False) for m in model.modules()):
        return False
    return available()


def can_fuse(table: torch.Tensor, idx: torch.Tensor, w: torch.Tensor) -> bool:
    """Whether :func:`fused_interpolate` takes these tensors: the environment allows it, CPU, contiguous,
    float32/float64 table and weights of one dtype, int64 indices, a non-empty gather, and the extension loads."""
    return (enabled() and table.device.type == "cpu" and idx.device.type == "cpu" and w.device.type == "cpu"
            and table.dtype in (torch.float32, torch.float64) and w.dtype == table.dtype and idx.dtype == torch.int64
            and table.ndim == 2 and idx.ndim == 2 and idx.shape == w.shape and idx.numel() > 0
            and table.is_contiguous() and idx.is_contiguous() and w.is_contiguous() and available())


class _FusedInterp(torch.autograd.Function):
    @staticmethod
    def forward(ctx, table, idx, w):
        ctx.save_for_backward(table, idx, w)
        return _ext.forward(table, idx, w)

    @staticmethod
    @torch.autograd.function.once_differentiable
    def backward(ctx, grad):
        table, idx, w = ctx.saved_tensors
        need_table, need_w = ctx.needs_input_grad[0], ctx.needs_input_grad[2]
        grad = grad.to(table.dtype).contiguous()
        gt, gw = _ext.backward(grad, table, idx, w, need_table, need_w, _MODES[SCATTER])
        return (gt if need_table else None), None, (gw if need_w else None)


def fused_interpolate(table: torch.Tensor, idx: torch.Tensor, w: torch.Tensor) -> torch.Tensor:
    """``(T, C)`` table, ``(M, K)`` int64 indices and weights -> ``(M, C)``, by the fused kernels.

    Differentiable in ``table`` and ``w`` (once). Raises ``RuntimeError`` where the extension is not
    :func:`available`; :func:`toolkit.encodings.grid_interpolate` checks :func:`can_fuse` first.
    """
    if _load() is None:
        raise RuntimeError(f"toolkit.kernels: the fused kernels are not available ({_failed})")
    return _FusedInterp.apply(table, idx, w)
