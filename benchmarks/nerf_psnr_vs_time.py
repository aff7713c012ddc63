"""Val PSNR against wall-clock training time for each NeRF model, on one machine, in one run.

Each model is trained by the toolkit's own trainer (:func:`toolkit.pipelines.train_nerf.train_nerf`,
what ``toolkit train`` runs) in a child process of its own (so its peak memory is its own), for the
same wall-clock budget. Training is paused at fixed training-time marks (validation time is not
counted: the trainer's ``seconds`` column), the val views are rendered, and training resumes from
the checkpoint. Writes ``<out>/nerf_psnr_vs_time.csv`` (``model,seconds,step,val_psnr``, plus
``peak_rss_mib`` and the load average), ``<out>/nerf_psnr_vs_time.png`` (log-scale seconds) and
``<out>/nerf_psnr_vs_time_reference.json``: the machine's reference throughputs
(``benchmarks/reference_throughput.py``) before and after the runs, also printed, so that figures
from two machines can be compared (the file stem is ``--tag``).

A model may carry settings after a colon, as JSON values: ``vanilla:occupancy=false`` is the
reference path of the CS180 network (every one of its 64 samples evaluated), ``vanilla`` its
default with the occupancy filter; the name with its settings is the curve's label.

Usage (from the repository root)::

    python benchmarks/nerf_psnr_vs_time.py --seconds 300                       # all three models
    python benchmarks/nerf_psnr_vs_time.py --models fast --seconds 900 --tag fast900
    python benchmarks/nerf_psnr_vs_time.py --models vanilla vanilla:occupancy=false --seconds 180 --marks 60 120
"""

from __future__ import annotations

import argparse
import csv
import json
import re
import os
import resource
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
MARKS = [15, 30, 60, 120, 180, 300, 600, 900, 1800, 3600]


def parse_model(spec: str) -> tuple[str, dict]:
    """``"vanilla:occupancy=false,early_stop_eps=0"`` -> ``("vanilla", {"occupancy": False, "early_stop_eps": 0})``.

    Settings are split at the commas that start a ``key=``, so lists work: ``fast:aabb=[-1,-1,-1,1,1,1],resolution=96``.
    """
    name, _, rest = spec.partition(":")
    settings = {}
    for item in filter(None, re.split(r",(?=[A-Za-z_]\w*=)", rest)):
        key, _, value = item.partition("=")
        settings[key] = json.loads(value)
    return name, settings


def child(args) -> None:
    sys.path.insert(0, str(ROOT))
    import torch

    from toolkit.data import load_dataset
    from toolkit.pipelines.train_nerf import train_nerf, validate

    torch.set_num_threads(args.threads)
    ds = load_dataset(args.data)
    views = list(range(min(args.val_views, len(ds.val))))
    marks = [m for m in (args.marks or MARKS) if m < args.seconds] + [args.seconds]
    name, settings = parse_model(args.model)
    run_dir = Path(args.work_dir) / args.model.replace(":", "_").replace(",", "_").replace("=", "-")
    rows = []
    for i, mark in enumerate(marks):
        res = train_nerf(ds, {"model": name, **settings}, run_dir, steps=None, minutes=mark / 60.0, val_every=10 ** 9,
                         lr_decay_minutes=args.seconds / 60.0 if args.one_schedule else None,
                         checkpoint_every=10 ** 9, resume=i > 0, overwrite=i == 0, seed=0, progress=False, log_every=50,
                         val_views=len(views))
        # the trainer validates its last step on the first len(views) val views: the mark's figure
        val = res.val_psnr if res.val_psnr is not None else validate(res.model, ds, views)[0]
        peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0
        row = {"model": args.model, "seconds": round(res.seconds, 2), "step": res.step, "val_psnr": round(val, 3),
               "peak_rss_mib": round(peak, 1), "loadavg_1m": os.getloadavg()[0]}
        rows.append(row)
        print(json.dumps(row), flush=True)
    H, W = ds.image_size
    Path(args.child_out).write_text(json.dumps({"rows": rows, "image_size": f"{W}x{H}"}))


def plot(rows, path: Path, title: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    models = list(dict.fromkeys(r["model"] for r in rows))  # in the order they ran
    # many curves or long labels: the legend goes below the axes, where it hides no curve
    many = len(models) > 4 or max(len(m) for m in models) > 30
    fig, ax = plt.subplots(figsize=(7.5, 4.2 + (0.22 * len(models) if many else 0.0)))
    colours = plt.cm.tab20.colors if len(models) > 10 else plt.cm.tab10.colors
    for i, model in enumerate(models):
        rs = [r for r in rows if r["model"] == model]
        peaks = [float(r["peak_rss_mib"]) for r in rs if r.get("peak_rss_mib") not in (None, "")]
        label = f"{model} (peak {max(peaks) / 1024:.1f} GiB)" if peaks else model
        ax.plot([r["seconds"] for r in rs], [r["val_psnr"] for r in rs], "o-", label=label, color=colours[i % len(colours)])
    for y in (23, 28, 30):
        ax.axhline(y, color="grey", lw=0.6, ls=":")
    ax.set_xscale("log")
    ax.set_xlabel("training wall-clock seconds (validation excluded)")
    ax.set_ylabel("val PSNR (dB)")
    ax.set_title(title, fontsize=9)
    ax.grid(True, which="both", alpha=0.3)
    if many:
        ax.legend(fontsize=7, loc="upper center", bbox_to_anchor=(0.5, -0.16), ncol=1, frameon=False)
    else:
        ax.legend()
    fig.tight_layout()
    fig.savefig(path, dpi=110)


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--data", default=str(ROOT.parent / "shared" / "data" / "lego_200x200.npz"))
    p.add_argument("--models", nargs="+", default=["vanilla", "hierarchical", "fast"])
    p.add_argument("--seconds", type=float, default=300.0, help="training wall-clock budget per model")
    p.add_argument("--val-views", type=int, default=10, help="val images rendered at each mark (10: all of Lego's)")
    p.add_argument("--marks", type=float, nargs="+", help=f"training-time marks in seconds (default {MARKS})")
    p.add_argument("--threads", type=int, default=torch_threads_default())
    p.add_argument("--out", default=str(ROOT / "benchmarks" / "results"))
    p.add_argument("--work-dir", default="/tmp/toolkit_bench_nerf", help="checkpoints (large; not kept in the repo)")
    p.add_argument("--tag", default="nerf_psnr_vs_time", help="output file stem")
    p.add_argument("--merge", nargs="+", metavar="CSV", help="combine earlier result CSVs into <out>/<tag>.csv/.png (no training)")
    p.add_argument("--one-schedule", action="store_true",
                   help="the lr decays over the whole --seconds (as in one `toolkit train --minutes` run); "
                        "default: over each mark's budget, restarting at each resume")
    p.add_argument("--model", help=argparse.SUPPRESS)
    p.add_argument("--child-out", help=argparse.SUPPRESS)
    args = p.parse_args()
    if args.model:
        return child(args)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    if args.merge:
        rows = []
        for path in args.merge:
            with open(path, newline="") as fh:
                for r in csv.DictReader(fh):
                    rows.append({**r, "seconds": float(r["seconds"]), "val_psnr": float(r["val_psnr"])})
        with open(out / f"{args.tag}.csv", "w", newline="") as fh:
            w = csv.DictWriter(fh, fieldnames=FIELDS, restval="", extrasaction="ignore")
            w.writeheader()
            w.writerows(rows)
        plot(rows, out / f"{args.tag}.png", "val PSNR vs training time, 2-core CPU (merged runs)")
        print(f"wrote {out / (args.tag + '.csv')} and .png")
        return
    # the machine's reference throughputs before and after the runs (a machine's speed drifts)
    sys.path.insert(0, str(Path(__file__).resolve().parent))
    from reference_throughput import recorded

    with recorded(out / f"{args.tag}_reference.json", args.threads) as ref:
        run_models(args, out, ref["before"]["dense_grid_msamples_per_s"])
    print(f"wrote {out / (args.tag + '.csv')}, .png and _reference.json")


FIELDS = ["model", "seconds", "step", "val_psnr", "peak_rss_mib", "loadavg_1m", "steps_per_s", "steps_per_dense_grid"]


def with_rates(row: dict, dense_grid: float) -> dict:
    """``row`` with its mean step rate, and that rate per M samples/s of the machine's dense-grid reference.

    The second figure travels between machines where a step is bound by the same memory traffic as
    the reference kernel (``docs/performance.md``, Comparing machines).

    Example:
        >>> with_rates({"seconds": 10.0, "step": 50}, 2.0)
        {'seconds': 10.0, 'step': 50, 'steps_per_s': 5.0, 'steps_per_dense_grid': 2.5}
    """
    rate = row["step"] / row["seconds"] if row["seconds"] else 0.0
    return {**row, "steps_per_s": round(rate, 3), "steps_per_dense_grid": round(rate / dense_grid, 3)}


def run_models(args, out, dense_grid: float) -> None:
    rows = []
    for model in args.models:
        tmp = Path(args.work_dir) / (model.replace(":", "_").replace(",", "_").replace("=", "-") + ".json")
        tmp.parent.mkdir(parents=True, exist_ok=True)
        cmd = [sys.executable, __file__, "--model", model, "--child-out", str(tmp), "--data", args.data,
               "--seconds", str(args.seconds), "--val-views", str(args.val_views), "--threads", str(args.threads),
               "--work-dir", args.work_dir] + (["--marks", *map(str, args.marks)] if args.marks else []) \
            + (["--one-schedule"] if args.one_schedule else [])
        subprocess.run(cmd, check=True)
        child_out = json.loads(tmp.read_text())
        rows += [with_rates(r, dense_grid) for r in child_out["rows"]]
        title = f"{Path(args.data).name} at {child_out['image_size']}"
        with open(out / f"{args.tag}.csv", "w", newline="") as fh:
            w = csv.DictWriter(fh, fieldnames=FIELDS)
            w.writeheader()
            w.writerows(rows)
        plot(rows, out / f"{args.tag}.png", f"{title}, val PSNR ({args.val_views} views) vs training time, "
             f"{args.threads} CPU threads")


def torch_threads_default() -> int:
    return min(os.cpu_count() or 1, 2)


if __name__ == "__main__":
    main()
