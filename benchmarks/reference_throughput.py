"""The machine's reference throughputs, printed beside every benchmark's results.

Machines of one kind differ (the same build has run 2.4x slower on another 2-core machine), and
how much depends on the work: a voxel field's gather/scatter rests on memory, an MLP on compute. So
a benchmark measures, in the same process and run as its results, three small kernels that stand
for the toolkit's hot paths (forward + backward, million samples a second):

* ``dense_grid``: :class:`toolkit.encodings.DenseGrid` 128^3 with 1 + 3 channels (the fast field's
  density and colour; PyTorch's gather + scatter-add, the reference path: the fused kernels of
  :mod:`toolkit.kernels` do not move this figure);
* ``grid_sample``: ``torch.nn.functional.grid_sample`` on a dense 128^3 x 4 volume;
* ``mlp_head``: a 32-64-64-4 MLP (compute-bound).

A figure is compared only with one from the same machine and run; dividing a benchmark's rate by a
reference rate gives a figure that travels between machines (``docs/performance.md``).

Usage: ``python benchmarks/reference_throughput.py`` (or ``from reference_throughput import
reference_throughputs`` in a benchmark run from the repository root).
"""

from __future__ import annotations

import contextlib
import json
import os
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))


def reference_throughputs(threads: int | None = None, samples: int = 2 ** 16, reps: int = 3) -> dict:
    """Million samples a second (forward + backward) of the three reference kernels, plus the load average."""
    import torch
    from torch.nn import functional as F

    from toolkit.encodings import DenseGrid, grid_interpolate

    if threads is not None:
        previous = torch.get_num_threads()
        torch.set_num_threads(threads)
    gen = torch.Generator().manual_seed(0)
    x = torch.rand(samples, 3, generator=gen)
    dg, cg = DenseGrid((128,) * 3, 1), DenseGrid((128,) * 3, 3)
    vol = (torch.randn(1, 4, 128, 128, 128, generator=gen) * 0.1).requires_grad_()
    mlp = torch.nn.Sequential(torch.nn.Linear(32, 64), torch.nn.ReLU(), torch.nn.Linear(64, 64), torch.nn.ReLU(),
                              torch.nn.Linear(64, 4))
    feats = torch.rand(samples, 32, generator=gen)

    def dense():  # always PyTorch's own ops (the reference path), so the figure stays the machine's, fused kernels or not
        idx, w = dg.corners(x)
        return torch.cat([grid_interpolate(dg.table, idx, w, fused=False), grid_interpolate(cg.table, idx, w, fused=False)], -1)

    kernels = {
        "dense_grid": (dense, [dg.table, cg.table]),
        "grid_sample": (lambda: F.grid_sample(vol, (x * 2 - 1).view(1, -1, 1, 1, 3), align_corners=True), [vol]),
        "mlp_head": (lambda: mlp(feats), list(mlp.parameters())),
    }
    out = {}
    for name, (fn, params) in kernels.items():
        fn().square().sum().backward()  # warm-up
        best = float("inf")
        for _ in range(reps):
            for p in params:
                p.grad = None
            t = time.perf_counter()
            fn().square().sum().backward()
            best = min(best, time.perf_counter() - t)
        out[f"{name}_msamples_per_s"] = round(samples / best / 1e6, 3)
    out["threads"] = torch.get_num_threads()
    out["loadavg_1m"] = round(os.getloadavg()[0], 2)
    if threads is not None:
        torch.set_num_threads(previous)
    return out


def format_reference(ref: dict) -> str:
    """One line for a benchmark's printout and results file.

    Example:
        >>> format_reference({"dense_grid_msamples_per_s": 2.0, "grid_sample_msamples_per_s": 0.5,
        ...                   "mlp_head_msamples_per_s": 1.5, "threads": 2, "loadavg_1m": 0.3})
        'reference throughputs (M samples/s fwd+bwd, 2 threads, load 0.3): dense grid 2.0, grid_sample 0.5, MLP head 1.5'
    """
    return (f"reference throughputs (M samples/s fwd+bwd, {ref['threads']} threads, load {ref['loadavg_1m']}): "
            f"dense grid {ref['dense_grid_msamples_per_s']}, grid_sample {ref['grid_sample_msamples_per_s']}, "
            f"MLP head {ref['mlp_head_msamples_per_s']}")


@contextlib.contextmanager
def recorded(path, threads: int | None = None):
    """Measure the reference throughputs before and after a benchmark's runs; print both, write them to ``path`` (JSON).

    Yields the dict (``{"before": ...}``, ``"after"`` added at the end) for a benchmark that also
    keeps it in its own summary.
    """
    ref = {"before": reference_throughputs(threads)}
    print(format_reference(ref["before"]), flush=True)
    yield ref
    ref["after"] = reference_throughputs(threads)
    print(format_reference(ref["after"]), flush=True)
    Path(path).write_text(json.dumps(ref, indent=1) + "\n")


if __name__ == "__main__":
    ref = reference_throughputs()
    print(format_reference(ref))
    print(json.dumps(ref))
