"""The fused candidate, corner and early-termination kernels against the paths without them.

Four modes, interleaved (A, B, C, D, A, B, ...) so that a busy machine slows them alike:

* ``fused``: everything on (the default);
* ``sampling``: the early-termination kernel off (``toolkit.kernels_termination.FUSED = False``);
* ``gather``: the sampling kernels off as well (``toolkit.kernels_sampling.FUSED = False``), the
  gather kernel on;
* ``reference``: ``TOOLKIT_FUSED_KERNELS=0``, the PyTorch path.

``render``: a trained fast model's 200x200 frames (``render_image(..., ("rgb",), 8192)`` under
``no_grad``), frames ``0 .. --frames - 1`` of the val split, each in every mode; prints the first
frame's time and the median over the frames, and each mode's PSNR against the val images.
``train``: ``--warmup`` training steps of the fast model on Lego (as ``fast_step_profile.py``
trains), then one copy of the model, optimiser and ray sampler per mode, each stepped through the
same ``--steps`` steps in blocks of ``--block``, the modes' blocks interleaved; prints the median
time a step. Both also give the process's CPU time (all threads), which another process on the
machine inflates less than the wall time.

Usage (from the repository root)::

    python benchmarks/fused_sampling.py render --checkpoint /tmp/v33/lego_fused5/checkpoint.pt
    python benchmarks/fused_sampling.py train --warmup 400 --steps 50
"""

from __future__ import annotations

import argparse
import copy
import os
import statistics
import sys
import time
from pathlib import Path

import torch

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

from toolkit import kernels, kernels_sampling, kernels_termination  # noqa: E402

MODES = ("fused", "sampling", "gather", "reference")


def set_mode(mode: str) -> None:
    os.environ["TOOLKIT_FUSED_KERNELS"] = "0" if mode == "reference" else "1"
    kernels_sampling.FUSED = mode in ("fused", "sampling")
    kernels_termination.FUSED = mode == "fused"


def machine_line() -> str:
    return (f"{torch.get_num_threads()} threads; loadavg {' '.join(f'{x:.2f}' for x in os.getloadavg())}; "
            f"torch {torch.__version__} ({torch.backends.cpu.get_cpu_capability()})")


def psnr(a: torch.Tensor, b: torch.Tensor) -> float:
    return float(-10.0 * torch.log10(((a - b) ** 2).mean()))


def bench_render(args) -> None:
    from toolkit.data import load_dataset
    from toolkit.pipelines.render import model_from_checkpoint

    model, _ = model_from_checkpoint(args.checkpoint)
    ds = load_dataset(args.data)
    val = ds.split("val")
    kernels.prepare(model)
    times = {m: [] for m in MODES}
    cpu = {m: [] for m in MODES}
    scores = {m: [] for m in MODES}
    diffs = {m: 0.0 for m in MODES}
    print(machine_line())
    for i in range(args.frames):
        images = {}
        for j in range(len(MODES)):
            mode = MODES[(i + j) % len(MODES)]  # rotate the order frame by frame
            set_mode(mode)
            with torch.no_grad():
                c0, t0 = time.process_time(), time.perf_counter()
                out = model.render_image(val.cameras, i, ds.near, ds.far, ("rgb",), 8192)
                times[mode].append(time.perf_counter() - t0)
                cpu[mode].append(time.process_time() - c0)
            images[mode] = out["rgb"].reshape(val.images[i].shape)
            scores[mode].append(psnr(images[mode].clamp(0, 1), val.images[i]))
        for mode in MODES:
            diffs[mode] = max(diffs[mode], float((images[mode] - images["reference"]).abs().max()))
        print(f"frame {i}: " + ", ".join(f"{m} {times[m][-1]:.3f} s" for m in MODES), flush=True)
    set_mode("fused")
    print(machine_line())
    print(f"{'mode':<10} {'first s':>8} {'median s':>9} {'CPU s (median)':>15} {'PSNR dB':>8} {'max |diff| vs reference':>24}")
    for m in MODES:
        print(f"{m:<10} {times[m][0]:8.3f} {statistics.median(times[m]):9.3f} {statistics.median(cpu[m]):15.3f} "
              f"{statistics.mean(scores[m]):8.3f} {diffs[m]:24.2e}")


def bench_train(args) -> None:
    from toolkit import value_checks
    from toolkit.data import PixelRaySampler, load_dataset
    from toolkit.models import build_model, model_config

    torch.manual_seed(0)
    ds = load_dataset(args.data)
    train = ds.split("train")
    cfg = model_config("fast")
    model = build_model(cfg)
    optimizer = model.make_optimizer(float(cfg["lr"]))
    gen = torch.Generator().manual_seed(0)
    batch = int(cfg["batch_rays"])
    model.train()
    kernels.prepare(model)

    def make_step(model, optimizer, sampler, gen):
        def step(n: int) -> None:
            model.before_step(n, optimizer)
            with value_checks(False):
                rays, target = sampler.sample(batch)
            out = model(rays, outputs=("rgb",), generator=gen)
            loss = sum(model.loss_dict(out, target).values())
            optimizer.zero_grad(set_to_none=True)
            loss.backward()
            optimizer.step()
        return step

    set_mode("fused")
    warm = make_step(model, optimizer, PixelRaySampler(train.images, train.cameras, ds.near, ds.far, gen), gen)
    t0 = time.perf_counter()
    for n in range(1, args.warmup + 1):
        warm(n)
    print(f"warm-up: {args.warmup} steps in {time.perf_counter() - t0:.1f} s; "
          f"occupied fraction {model.sample_filter.occupied_fraction:.3f}")
    steps = {}
    for mode in MODES:  # one copy a mode, each from the same state and the same random stream
        m = copy.deepcopy(model)
        opt = m.make_optimizer(float(cfg["lr"]))
        opt.load_state_dict(copy.deepcopy(optimizer.state_dict()))
        g = torch.Generator()
        g.set_state(gen.get_state())
        steps[mode] = make_step(m, opt, PixelRaySampler(train.images, train.cameras, ds.near, ds.far, g), g)
    per_step = {m: [] for m in MODES}
    cpu = {m: [] for m in MODES}
    print(machine_line())
    first = args.warmup + 1
    for b, start in enumerate(range(first, first + args.steps, args.block)):
        stop = min(start + args.block, first + args.steps)
        for j in range(len(MODES)):
            mode = MODES[(b + j) % len(MODES)]
            set_mode(mode)
            c0, t0 = time.process_time(), time.perf_counter()
            for n in range(start, stop):
                steps[mode](n)
            per_step[mode].append((time.perf_counter() - t0) / (stop - start))
            cpu[mode].append((time.process_time() - c0) / (stop - start))
    set_mode("fused")
    print(machine_line())
    print(f"{'mode':<10} {'median ms/step':>15} {'min':>8} {'max':>8} {'CPU ms/step (median)':>21}"
          f"   ({args.steps} steps in blocks of {args.block})")
    for m in MODES:
        v = per_step[m]
        print(f"{m:<10} {1e3 * statistics.median(v):15.1f} {1e3 * min(v):8.1f} {1e3 * max(v):8.1f} "
              f"{1e3 * statistics.median(cpu[m]):21.1f}")


def main(argv=None) -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("what", choices=("render", "train"))
    p.add_argument("--data", default=str(ROOT.parent / "shared" / "data" / "lego_200x200.npz"))
    p.add_argument("--checkpoint", default="/tmp/v33/lego_fused5/checkpoint.pt")
    p.add_argument("--frames", type=int, default=5)
    p.add_argument("--warmup", type=int, default=400)
    p.add_argument("--steps", type=int, default=50)
    p.add_argument("--block", type=int, default=1, help="steps a mode runs before the next mode's turn")
    p.add_argument("--threads", type=int, default=None)
    args = p.parse_args(argv)
    if args.threads:
        torch.set_num_threads(args.threads)
    bench_render(args) if args.what == "render" else bench_train(args)


if __name__ == "__main__":
    main()
