"""What the occupancy filter saves the MLP presets: samples evaluated per ray, seconds per step, peak memory.

For each preset and each filter setting (``occupancy`` on: box clipping, empty-space skipping and
early termination; off: the reference path, all ``num_samples`` evaluated), a child process of its
own (so ``ru_maxrss`` is its own peak) trains ``--steps`` steps the way the trainer does
(``before_step``, ``batch_rays`` random rays, ``loss_dict``, Adam) and records per step:

* ``seconds`` (the whole step), ``update_seconds`` (the occupancy refresh inside ``before_step``);
* ``grad_samples_per_ray``: field evaluations under autograd per ray (coarse + fine for
  ``hierarchical``; activation-checkpointing recomputations in the backward pass not counted);
* ``prepass_samples_per_ray``: the no-grad density evaluations of early termination per ray
  (for ``fast``, whose early termination reuses the density: the samples whose density is read,
  while ``grad_samples_per_ray`` counts the colours read; "off" for ``fast`` keeps its box clipping);
* ``update_points``: density evaluations of the grid refresh; ``occupied_fraction``; ``train_psnr``;
* ``peak_rss_mib`` (so far) and the 1-minute load average.

The grid starts all occupied, so the first steps cost what the reference costs; ``--init RUN`` starts
from a ``toolkit train`` run's ``checkpoint.pt`` (weights and grid) to measure a trained state.
Writes ``<out>/<tag>.csv`` (one row per step) and prints a summary per configuration (the mean of
the last ``--summary-steps`` steps).

Usage (from the repository root)::

    python benchmarks/mlp_occupancy_cost.py --steps 20
    python benchmarks/mlp_occupancy_cost.py --models vanilla --filter on --steps 30 \\
        --init /tmp/toolkit_bench_nerf/vanilla --tag mlp_occupancy_cost_trained
"""

from __future__ import annotations

import argparse
import csv
import json
import os
import resource
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
COLUMNS = ["model", "occupancy", "step", "seconds", "update_seconds", "grad_samples_per_ray",
           "prepass_samples_per_ray", "update_points", "occupied_fraction", "train_psnr", "peak_rss_mib", "loadavg_1m"]


def child(args) -> None:
    sys.path.insert(0, str(ROOT))
    import torch

    from toolkit import value_checks
    from toolkit.checkpoints import load_checkpoint
    from toolkit.data import PixelRaySampler, load_dataset
    from toolkit.metrics import mse_to_psnr
    from toolkit.models import build_model, model_config

    torch.set_num_threads(args.threads)
    ds = load_dataset(args.data)
    on = args.occupancy == "on"
    voxel = args.model == "fast"  # always clipped to its box; "off" keeps only the clipping
    overrides = dict(json.loads(args.settings or "{}"), **({} if voxel else {"occupancy": on}))
    cfg = model_config(args.model, **{**ds.scene_config(), **overrides})
    torch.manual_seed(0)
    model = build_model(cfg)
    if voxel and not on:
        model.sample_filter.skip_empty, model.sample_filter.early_stop_eps = False, 0.0
    start = 0
    if args.init:
        ckpt = load_checkpoint(Path(args.init) / "checkpoint.pt")
        own = model.state_dict()  # "off" has no grid: it takes the weights alone
        model.load_state_dict({k: v for k, v in ckpt["model"].items() if k in own})
        start = int(ckpt["step"])
    model.train()
    counts = {"grad": 0, "nograd": 0}
    counting = [False]
    fields = [model.field] + ([model.fine_field] if model.fine_field is not None else [])
    if voxel:  # the voxel path reads density for the occupied samples, colour for the kept ones
        f = model.field
        dens, col = f.density_at, f.rgb_at

        def density_at(idx, w, inside, _f=dens):
            if counting[0]:
                counts["nograd"] += idx.shape[0]  # reported as the pre-pass: what early termination looks at
            return _f(idx, w, inside)

        def rgb_at(idx, w, d, _f=col):
            if counting[0]:
                counts["grad"] += idx.shape[0]
            return _f(idx, w, d)

        f.density_at, f.rgb_at = density_at, rgb_at
        fields = []
    for f in fields:  # count the rows each field evaluates, by whether autograd records them
        fwd, den = f.forward, f.density

        def forward(p, d=None, _f=fwd):
            if counting[0]:
                counts["grad" if torch.is_grad_enabled() else "nograd"] += p.reshape(-1, 3).shape[0]
            return _f(p, d)

        def density(p, _f=den):
            if counting[0]:
                counts["grad" if torch.is_grad_enabled() else "nograd"] += p.reshape(-1, 3).shape[0]
            return _f(p)

        f.forward, f.density = forward, density
    opt = torch.optim.Adam(model.parameters(), lr=float(cfg["lr"]))
    g = torch.Generator().manual_seed(0)
    train = ds.train
    rays_sampler = PixelRaySampler(train.images, train.cameras, ds.near, ds.far, g)
    batch = int(cfg["batch_rays"])
    rows = []
    for step in range(start + 1, start + args.steps + 1):
        t0 = time.perf_counter()
        counts.update(grad=0, nograd=0)
        counting[0] = True
        model.before_step(step)
        t_update = time.perf_counter() - t0
        update_points = counts["nograd"]
        counts["nograd"] = 0
        with value_checks(False):
            rays, target = rays_sampler.sample(batch)
        out = model(rays, outputs=("rgb",), generator=g)
        counting[0] = False
        losses = model.loss_dict(out, target)
        opt.zero_grad(set_to_none=True)
        sum(losses.values()).backward()
        opt.step()
        dt = time.perf_counter() - t0
        grid = model.sample_filter
        row = {"model": args.model, "occupancy": args.occupancy, "step": step, "seconds": round(dt, 3),
               "update_seconds": round(t_update, 3), "grad_samples_per_ray": round(counts["grad"] / batch, 2),
               "prepass_samples_per_ray": round(counts["nograd"] / batch, 2), "update_points": update_points,
               "occupied_fraction": round(grid.occupied_fraction, 4) if grid is not None else 1.0,
               "train_psnr": round(mse_to_psnr(losses["rgb"].item()), 3),
               "peak_rss_mib": round(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0, 1),
               "loadavg_1m": round(os.getloadavg()[0], 2)}
        rows.append(row)
        print(json.dumps(row), flush=True)
    Path(args.child_out).write_text(json.dumps(rows))


def summary(rows: list, last: int) -> dict:
    rs = rows[-last:]
    mean = lambda k: round(sum(float(r[k]) for r in rs) / len(rs), 3)  # noqa: E731
    return {"model": rows[0]["model"], "occupancy": rows[0]["occupancy"], "steps": f"{rs[0]['step']}-{rs[-1]['step']}",
            "s_per_step": mean("seconds"), "grad_samples_per_ray": mean("grad_samples_per_ray"),
            "prepass_samples_per_ray": mean("prepass_samples_per_ray"), "occupied_fraction": rs[-1]["occupied_fraction"],
            "peak_rss_mib": rows[-1]["peak_rss_mib"], "load": mean("loadavg_1m")}


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--data", default=str(ROOT.parent / "shared" / "data" / "lego_200x200.npz"))
    p.add_argument("--models", nargs="+", default=["vanilla", "hierarchical"])
    p.add_argument("--filter", nargs="+", choices=["on", "off"], default=["on", "off"], dest="filters")
    p.add_argument("--steps", type=int, default=20)
    p.add_argument("--summary-steps", type=int, default=5, help="steps averaged in the printed summary")
    p.add_argument("--settings", help='JSON of model settings for every run, e.g. \'{"early_stop_eps": 0}\'')
    p.add_argument("--init", help="a training run folder whose checkpoint.pt the runs start from (one model)")
    p.add_argument("--threads", type=int, default=min(os.cpu_count() or 1, 2))
    p.add_argument("--out", default=str(ROOT / "benchmarks" / "results"))
    p.add_argument("--work-dir", default="/tmp/toolkit_bench_mlp")
    p.add_argument("--tag", default="mlp_occupancy_cost")
    p.add_argument("--model", help=argparse.SUPPRESS)
    p.add_argument("--occupancy", help=argparse.SUPPRESS)
    p.add_argument("--child-out", help=argparse.SUPPRESS)
    args = p.parse_args()
    if args.model:
        return child(args)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    Path(args.work_dir).mkdir(parents=True, exist_ok=True)
    rows, summaries = [], []
    for model in args.models:
        for occ in args.filters:
            tmp = Path(args.work_dir) / f"{model}_{occ}.json"
            cmd = [sys.executable, __file__, "--model", model, "--occupancy", occ, "--child-out", str(tmp), "--data", args.data,
                   "--steps", str(args.steps), "--threads", str(args.threads)]
            cmd += (["--settings", args.settings] if args.settings else []) + (["--init", args.init] if args.init else [])
            subprocess.run(cmd, check=True)
            got = json.loads(tmp.read_text())
            rows += got
            summaries.append(summary(got, args.summary_steps))
            with open(out / f"{args.tag}.csv", "w", newline="") as fh:
                w = csv.DictWriter(fh, fieldnames=COLUMNS)
                w.writeheader()
                w.writerows(rows)
    for s in summaries:
        print(json.dumps(s))
    print(f"wrote {out / (args.tag + '.csv')}")


if __name__ == "__main__":
    main()
