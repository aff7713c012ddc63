"""Data-parallel training throughput: 1 process x 2 threads against 2 processes x 1 thread, per preset.

For each preset the same global batch is trained on Lego 200x200 (a) in one process with two
threads and (b) as two torchrun ranks (gloo, one thread each) with half the batch each, the
gradients averaged by :class:`toolkit.distributed.GradientAllReduce` (or, with ``--ddp``, by
``DistributedDataParallel``). Each rank times every step and its two collectives (the gradient
all-reduce and the trainer's per-step clock broadcast; both include waiting for the slower rank),
then times the all-reduce of the same bytes alone after a barrier (``pure_allreduce_ms``); rank 0
reports the medians.

It also writes the communication each preset's *default* model needs a step (bytes all-reduced, the
ring all-reduce's traffic per rank, and the seconds that takes at 10 and 100 Gbit/s); a model whose
grids grow over a run is counted at its final grid, which most of a run's steps use
(``--comm-only``: that table alone).

On a 2-core machine this cannot show scaling: both configurations share the same two cores, so
(b) can at best match (a); what it measures is the overhead of being distributed (the
communication share of a step), from which the scaling on separate machines is predicted.

Usage (from the repository root)::

    python benchmarks/distributed_throughput.py                    # all presets, CSV in benchmarks/results/
    python benchmarks/distributed_throughput.py --presets fast --steps 20
    python benchmarks/distributed_throughput.py --comm-only                                # the communication table
"""

from __future__ import annotations

import argparse
import csv
import json
import os
import statistics
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
RESULTS = ROOT / "benchmarks" / "results"
# global rays per step: the presets' own 4096 for fast; the MLPs take seconds a step on 2 cores
GLOBAL_BATCH = {"fast": 4096, "vanilla": 512, "hierarchical": 256}
WARMUP = {"fast": 8, "vanilla": 2, "hierarchical": 1}
STEPS = {"fast": 30, "vanilla": 6, "hierarchical": 4}


def comm_table() -> list[dict]:
    """Bytes all-reduced a step by each preset's default model, and what that costs on a network."""
    sys.path.insert(0, str(ROOT))
    from toolkit.distributed import GradientAllReduce
    from toolkit.models import MODEL_PRESETS, build_model

    rows = []
    for name in sorted(MODEL_PRESETS):
        model = build_model({"model": name})
        if getattr(model, "upsample_events", 0):
            model.upsample(model.upsample_events)  # the final grid
        nbytes = GradientAllReduce(model.parameters()).bytes_per_step
        row = {"preset": name, "parameters": sum(p.numel() for p in model.parameters() if p.requires_grad),
               "bytes_per_step": nbytes}
        for world in (2, 8, 64):
            traffic = 2 * (world - 1) / world * nbytes  # what each rank sends (and receives) in a ring all-reduce
            for gbit in (10, 100):
                row[f"ms_{gbit}gbit_{world}ranks"] = round(1e3 * traffic * 8 / (gbit * 1e9), 2)
        rows.append(row)
    return rows


def worker(args) -> None:
    sys.path.insert(0, str(ROOT))
    import torch

    from toolkit import _checks, distributed
    from toolkit.data import PixelRaySampler, load_dataset
    from toolkit.models import build_model, model_config

    torch.set_num_threads(args.threads)
    distributed.init_from_env("cpu")
    W, r = distributed.world_size(), distributed.rank()
    ds = load_dataset(args.data)
    cfg = model_config(args.preset)
    for k, v in ds.scene_config().items():
        cfg[k] = v
    torch.manual_seed(0)
    model = build_model(cfg)
    distributed.broadcast_module(model)
    groups = model.param_groups(float(cfg["lr"]))
    optimizer = torch.optim.Adam(groups, lr=float(cfg["lr"]))
    reduce = distributed.GradientAllReduce(model.parameters())
    forward = model
    if args.ddp and W > 1:
        from torch.nn.parallel import DistributedDataParallel

        forward = DistributedDataParallel(model, broadcast_buffers=False)
    g = torch.Generator().manual_seed(distributed.rank_seed(0))
    train = ds.split("train")
    sampler = PixelRaySampler(train.images, train.cameras, ds.near, ds.far, g)
    batch = args.global_batch // W
    times, reduces, clocks = [], [], []
    for step in range(1, args.warmup + args.steps + 1):
        t0 = time.perf_counter()
        model.before_step(step)
        with _checks.value_checks(False):
            rays, target = sampler.sample(batch)
        out = forward(rays, outputs=("rgb",), generator=g)
        loss = sum(model.loss_dict(out, target).values())
        optimizer.zero_grad(set_to_none=True)
        loss.backward()
        t1 = time.perf_counter()
        if not args.ddp:
            reduce()
        t2 = time.perf_counter()
        optimizer.step()
        t3 = time.perf_counter()
        distributed.broadcast_floats(t3 - t0, 0.0)  # the trainer's per-step clock and checkpoint decision
        t4 = time.perf_counter()
        if step > args.warmup:
            times.append(t4 - t0)
            reduces.append(t2 - t1)
            clocks.append(t4 - t3)
    pure = 0.0
    if distributed.is_distributed():  # the all-reduce alone: after a barrier, so no rank waits for another's compute
        import torch.distributed as tdist

        flat, runs = torch.zeros(reduce.bytes_per_step // 4), []
        for _ in range(5):
            tdist.barrier()
            t0 = time.perf_counter()
            tdist.all_reduce(flat)
            runs.append(time.perf_counter() - t0)
        pure = statistics.median(runs)
    if r == 0:
        med = statistics.median(times)
        print(json.dumps({"step_s": med, "allreduce_s": statistics.median(reduces), "clock_s": statistics.median(clocks),
                          "pure_allreduce_s": pure, "bytes_per_step": reduce.bytes_per_step, "steps": args.steps}))
    if distributed.is_distributed():
        import torch.distributed as tdist

        tdist.destroy_process_group()


def run_config(preset: str, nproc: int, threads: int, data: str, steps: int, ddp: bool) -> dict:
    env = dict(os.environ, PYTHONPATH=str(ROOT), OMP_NUM_THREADS=str(threads), MPLBACKEND="Agg")
    me = [str(Path(__file__).resolve()), "--worker", "--preset", preset, "--threads", str(threads), "--data", data,
          "--global-batch", str(GLOBAL_BATCH[preset]), "--steps", str(steps), "--warmup", str(WARMUP[preset])]
    if ddp:
        me.append("--ddp")
    cmd = ([sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc-per-node", str(nproc), *me]
           if nproc > 1 else [sys.executable, *me])
    proc = subprocess.run(cmd, capture_output=True, text=True, env=env, cwd=ROOT, timeout=900)
    if proc.returncode != 0:
        raise RuntimeError(f"{cmd} failed:\n{proc.stderr[-3000:]}")
    line = [ln for ln in proc.stdout.splitlines() if ln.startswith("{")][-1]
    return json.loads(line)


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--presets", nargs="+", default=["fast", "vanilla", "hierarchical"])
    p.add_argument("--data", default=str(ROOT.parent / "shared" / "data" / "lego_200x200.npz"))
    p.add_argument("--steps", type=int, help="timed steps (default per preset)")
    p.add_argument("--ddp", action="store_true", help="also time DistributedDataParallel instead of the explicit all-reduce")
    p.add_argument("--configs", nargs="+", help="only these of 1x1 1x2 2x1 2x1-ddp (default: all)")
    p.add_argument("--tag", default="distributed_throughput")
    p.add_argument("--comm-only", action="store_true", help="write the communication table (distributed_comm.csv) and stop")
    p.add_argument("--worker", action="store_true", help=argparse.SUPPRESS)
    p.add_argument("--preset", help=argparse.SUPPRESS)
    p.add_argument("--threads", type=int, default=1, help=argparse.SUPPRESS)
    p.add_argument("--global-batch", type=int, help=argparse.SUPPRESS)
    p.add_argument("--warmup", type=int, default=2, help=argparse.SUPPRESS)
    args = p.parse_args()
    if args.worker:
        return worker(args)

    RESULTS.mkdir(parents=True, exist_ok=True)
    comm = comm_table()
    with open(RESULTS / "distributed_comm.csv", "w", newline="") as fh:
        w = csv.DictWriter(fh, fieldnames=list(comm[0]))
        w.writeheader()
        w.writerows(comm)
    print(json.dumps(comm, indent=1))
    if args.comm_only:
        return
    rows = []
    for preset in args.presets:
        steps = args.steps or STEPS[preset]
        modes = [("1x1", 1, 1, False), ("1x2", 1, 2, False), ("2x1", 2, 1, False)] + ([("2x1-ddp", 2, 1, True)] if args.ddp else [])
        modes = [m for m in modes if not args.configs or m[0] in args.configs]
        for label, nproc, threads, ddp in modes:
            load = os.getloadavg()[0]
            res = run_config(preset, nproc, threads, args.data, steps, ddp)
            rays = GLOBAL_BATCH[preset]
            row = {"preset": preset, "config": label, "global_batch": rays, "steps": steps,
                   "steps_per_s": round(1.0 / res["step_s"], 3), "rays_per_s": round(rays / res["step_s"], 1),
                   "step_ms": round(1e3 * res["step_s"], 2), "allreduce_ms": round(1e3 * res["allreduce_s"], 2),
                   "clock_ms": round(1e3 * res["clock_s"], 3), "pure_allreduce_ms": round(1e3 * res["pure_allreduce_s"], 2),
                   "comm_share": round((res["allreduce_s"] + res["clock_s"]) / res["step_s"], 4) if nproc > 1 else 0.0,
                   "bytes_per_step": res["bytes_per_step"], "load_1min": round(load, 2)}
            print(row, flush=True)
            rows.append(row)
    out = RESULTS / f"{args.tag}.csv"
    with open(out, "w", newline="") as fh:
        w = csv.DictWriter(fh, fieldnames=list(rows[0]))
        w.writeheader()
        w.writerows(rows)
    print(f"wrote {out} and {RESULTS / 'distributed_comm.csv'}")


if __name__ == "__main__":
    main()
