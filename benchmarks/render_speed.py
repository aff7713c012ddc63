"""Seconds per 200x200 frame and peak memory for each NeRF model; for ``fast``, how cost grows with
the occupied fraction of the scene; and field throughput (samples per second, forward+backward).

Each model renders val view 0 of Lego with :meth:`toolkit.models.Model.render_image` (what
``toolkit render`` runs) in a child process of its own (``first_frame_s``: the first frame after
loading the checkpoint; ``seconds_per_frame``: the median of ``--repeats``), so ``peak_rss_mib`` (``ru_maxrss``) is that
model's. Trained weights come from the checkpoints that ``nerf_psnr_vs_time.py`` leaves in its
``--work-dir`` (an untrained model is timed otherwise, and flagged: for ``fast`` that means an
all-occupied grid, the worst case). Writes ``<out>/render_speed.csv``,
``<out>/occupancy_cost.csv`` and ``<out>/render_speed_reference.json`` (the machine's reference
throughputs before and after, also printed).

Usage (from the repository root)::

    python benchmarks/render_speed.py --work-dir /tmp/toolkit_bench_nerf
"""

from __future__ import annotations

import argparse
import csv
import json
import os
import resource
import statistics
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def _load(model_name: str, work_dir: Path):
    from toolkit.models import build_model

    ckpt = work_dir / model_name / "checkpoint.pt"
    if ckpt.exists():
        from toolkit.pipelines.render import model_from_checkpoint

        model, _ = model_from_checkpoint(ckpt)
        return model, True
    return build_model({"model": model_name}).eval(), False


def child(args) -> None:
    sys.path.insert(0, str(ROOT))
    import torch
    from torch.nn import functional as F

    from toolkit.data import load_dataset
    from toolkit.metrics import psnr

    torch.set_num_threads(args.threads)
    ds = load_dataset(args.data)
    val = ds.split("val")
    model, trained = _load(args.model, Path(args.work_dir))
    times = []
    with torch.no_grad():
        for _ in range(args.repeats):
            t = time.perf_counter()
            out = model.render_image(val.cameras, 0, ds.near, ds.far, ("rgb",), 8192)
            times.append(time.perf_counter() - t)
    row = {"model": args.model, "trained": trained, "first_frame_s": round(times[0], 3),
           "seconds_per_frame": round(statistics.median(times), 3),
           "val0_psnr": round(psnr(out["rgb"], val.images[0]), 2),
           "peak_rss_mib": round(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024, 1),
           "loadavg_1m": round(os.getloadavg()[0], 2)}
    extra = []
    if args.model == "fast":
        occ = model.sample_filter
        row["occupied_fraction"] = round(occ.occupied_fraction, 4)
        # cost against the occupied fraction: dilate the trained grid step by step, up to all cells
        saved = occ.occupied.clone()
        grid = saved.clone()
        for k in range(6):
            occ.occupied.copy_(grid)
            with torch.no_grad():
                t = time.perf_counter()
                out = model.render_image(val.cameras, 0, ds.near, ds.far, ("rgb",), 8192)
                dt = time.perf_counter() - t
            extra.append({"occupied_fraction": round(occ.occupied_fraction, 4), "seconds_per_frame": round(dt, 3),
                          "val0_psnr": round(psnr(out["rgb"], val.images[0]), 2)})
            grid = F.max_pool3d(grid[None, None].float(), 2 * k + 3, stride=1, padding=k + 1)[0, 0] > 0
        occ.occupied.fill_(True)
        with torch.no_grad():
            t = time.perf_counter()
            model.render_image(val.cameras, 0, ds.near, ds.far, ("rgb",), 8192)
            extra.append({"occupied_fraction": 1.0, "seconds_per_frame": round(time.perf_counter() - t, 3), "val0_psnr": None})
        occ.occupied.copy_(saved)
        # field throughput, forward+backward, on 2^17 random points in the box
        field = model.field
        box = field.aabb
        x = box[:3] + torch.rand(2 ** 17, 3) * (box[3:] - box[:3])
        d = F.normalize(torch.randn(2 ** 17, 3), dim=-1)
        field.train()
        for i in range(3):
            if i == 1:
                t = time.perf_counter()
            out = field(x, d)
            (out.density.sum() + out.rgb.sum()).backward()
        row["field_samples_per_s_fwd_bwd"] = round(2 * 2 ** 17 / (time.perf_counter() - t))
    Path(args.child_out).write_text(json.dumps({"row": row, "occupancy": extra}))


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--data", default=str(ROOT.parent / "shared" / "data" / "lego_200x200.npz"))
    p.add_argument("--models", nargs="+", default=["vanilla", "hierarchical", "fast"])
    p.add_argument("--work-dir", default="/tmp/toolkit_bench_nerf")
    p.add_argument("--repeats", type=int, default=3)
    p.add_argument("--threads", type=int, default=min(os.cpu_count() or 1, 2))
    p.add_argument("--out", default=str(ROOT / "benchmarks" / "results"))
    p.add_argument("--model", help=argparse.SUPPRESS)
    p.add_argument("--child-out", help=argparse.SUPPRESS)
    args = p.parse_args()
    if args.model:
        return child(args)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    rows, occ_rows = [], []
    sys.path.insert(0, str(Path(__file__).resolve().parent))
    from reference_throughput import recorded

    with recorded(out / "render_speed_reference.json", args.threads):  # the machine's speed beside the results
        for m in args.models:
            tmp = Path("/tmp") / f"render_speed_{m}_{os.getpid()}.json"
            subprocess.run([sys.executable, __file__, "--model", m, "--child-out", str(tmp), "--data", args.data,
                            "--work-dir", args.work_dir, "--repeats", str(args.repeats), "--threads", str(args.threads)], check=True)
            res = json.loads(tmp.read_text())
            tmp.unlink()
            rows.append(res["row"])
            occ_rows += res["occupancy"]
            print(json.dumps(res["row"]), flush=True)
    keys = sorted({k for r in rows for k in r}, key=lambda k: list(rows[-1]).index(k) if k in rows[-1] else 99)
    with open(out / "render_speed.csv", "w", newline="") as fh:
        w = csv.DictWriter(fh, fieldnames=keys)
        w.writeheader()
        w.writerows(rows)
    if occ_rows:
        with open(out / "occupancy_cost.csv", "w", newline="") as fh:
            w = csv.DictWriter(fh, fieldnames=["occupied_fraction", "seconds_per_frame", "val0_psnr"])
            w.writeheader()
            w.writerows(occ_rows)
    print(f"wrote {out / 'render_speed.csv'}")


if __name__ == "__main__":
    main()
