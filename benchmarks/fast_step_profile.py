"""Where a training step of ``--model fast`` spends its time, and how that moves with the machine.

Trains the fast model on Lego the way the trainer does (``before_step``, ``batch_rays`` random
rays, ``loss_dict``, Adam) for ``--warmup`` steps, so the occupancy grid has carved the box, then
profiles ``--steps`` more with :mod:`torch.profiler` and prints:

* the step split into its phases (the occupancy refresh, drawing rays, the forward pass's own
  phases: clip and skip, density, early termination, colour, rendering; the loss; backward; the
  optimiser), in milliseconds a step and as a share;
* the operators that cost most (self CPU time, all phases);
* the machine's reference throughputs (``benchmarks/reference_throughput.py``) in the same run, so
  that a step's time on another machine can be predicted from its own reference figures.

Writes ``<out>/<tag>.csv`` (``phase,ms_per_step,share``) and ``<out>/<tag>_ops.csv``.

Usage (from the repository root)::

    python benchmarks/fast_step_profile.py --warmup 300 --steps 20
    python benchmarks/fast_step_profile.py --set resolution=192 --tag fast_step_profile_192
"""

from __future__ import annotations

import argparse
import csv
import json
import os
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

from reference_throughput import format_reference, reference_throughputs  # noqa: E402

PHASES = ("before_step", "rays", "forward", "loss", "backward", "optimizer")


def parse_set(items) -> dict:
    out = {}
    for item in items or []:
        key, _, value = item.partition("=")
        try:
            out[key] = json.loads(value)
        except json.JSONDecodeError:
            out[key] = value
    return out


def main(argv=None) -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--data", default=str(ROOT.parent / "shared" / "data" / "lego_200x200.npz"))
    p.add_argument("--warmup", type=int, default=300, help="steps trained before profiling")
    p.add_argument("--steps", type=int, default=20, help="steps profiled")
    p.add_argument("--threads", type=int, default=None)
    p.add_argument("--set", nargs="*", default=[], metavar="KEY=VALUE", help="fast-model settings (JSON values)")
    p.add_argument("--out", default=str(ROOT / "benchmarks" / "results"))
    p.add_argument("--tag", default="fast_step_profile")
    args = p.parse_args(argv)

    import torch
    from torch.profiler import ProfilerActivity, profile, record_function

    from toolkit import value_checks
    from toolkit.data import PixelRaySampler, load_dataset
    from toolkit.models import build_model, model_config

    if not Path(args.data).exists():
        sys.exit(f"no dataset at {args.data} (pass --data)")
    if args.threads:
        torch.set_num_threads(args.threads)
    torch.manual_seed(0)
    ds = load_dataset(args.data)
    cfg = model_config("fast", **parse_set(args.set))
    model = build_model(cfg)
    optimizer = model.make_optimizer(float(cfg["lr"]))
    train = ds.split("train")
    gen = torch.Generator().manual_seed(0)
    sampler = PixelRaySampler(train.images, train.cameras, ds.near, ds.far, gen)
    batch = int(cfg["batch_rays"])
    model.train()

    def step(n: int, timed: bool) -> None:
        scope = record_function if timed else _null
        with scope("before_step"):
            model.before_step(n, optimizer)
        with scope("rays"), value_checks(False):
            rays, target = sampler.sample(batch)
        with scope("forward"):
            out = model(rays, outputs=("rgb",), generator=gen)
        with scope("loss"):
            loss = sum(model.loss_dict(out, target).values())
        with scope("backward"):
            optimizer.zero_grad(set_to_none=True)
            loss.backward()
        with scope("optimizer"):
            optimizer.step()

    t0 = time.perf_counter()
    for n in range(1, args.warmup + 1):
        step(n, False)
    warm_s = time.perf_counter() - t0
    ref = reference_throughputs()
    t0 = time.perf_counter()
    with profile(activities=[ProfilerActivity.CPU]) as prof:
        for n in range(args.warmup + 1, args.warmup + args.steps + 1):
            step(n, True)
    wall = (time.perf_counter() - t0) / args.steps
    # the same steps again without the profiler, for its overhead
    t0 = time.perf_counter()
    for n in range(args.warmup + args.steps + 1, args.warmup + 2 * args.steps + 1):
        step(n, False)
    plain = (time.perf_counter() - t0) / args.steps

    events = prof.key_averages()
    by_name = {e.key: e for e in events}
    rows = []
    for name in PHASES + tuple(k for k in by_name if k.startswith("voxel.")):
        if name in by_name:
            ms = by_name[name].cpu_time_total / 1e3 / args.steps  # microseconds -> ms a step
            rows.append({"phase": name, "ms_per_step": round(ms, 2), "share": round(ms / (wall * 1e3), 3)})
    ops = sorted((e for e in events if not e.key.startswith(("voxel.",) + PHASES) and not e.key.startswith("ProfilerStep")),
                 key=lambda e: e.self_cpu_time_total, reverse=True)[:20]
    op_rows = [{"op": e.key, "self_ms_per_step": round(e.self_cpu_time_total / 1e3 / args.steps, 2),
                "calls_per_step": round(e.count / args.steps, 1)} for e in ops]

    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    with open(out / f"{args.tag}.csv", "w", newline="") as fh:
        w = csv.DictWriter(fh, fieldnames=["phase", "ms_per_step", "share"])
        w.writeheader()
        w.writerows(rows)
    with open(out / f"{args.tag}_ops.csv", "w", newline="") as fh:
        w = csv.DictWriter(fh, fieldnames=["op", "self_ms_per_step", "calls_per_step"])
        w.writeheader()
        w.writerows(op_rows)
    occ = model.sample_filter.occupied_fraction
    print(format_reference(ref))
    print(f"settings {json.dumps(parse_set(args.set))}; {torch.get_num_threads()} threads; warm-up {args.warmup} steps "
          f"in {warm_s:.1f} s; occupied fraction {occ:.3f}; load {os.getloadavg()[0]:.2f}")
    print(f"step: {plain * 1e3:.1f} ms without the profiler, {wall * 1e3:.1f} ms with it")
    for r in rows:
        print(f"  {r['phase']:<22} {r['ms_per_step']:8.1f} ms  {100 * r['share']:5.1f} %")
    print("top operators (self time a step):")
    for r in op_rows:
        print(f"  {r['op']:<40} {r['self_ms_per_step']:8.1f} ms  x{r['calls_per_step']}")


class _null:
    def __init__(self, name):
        pass

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        return False


if __name__ == "__main__":
    main()
