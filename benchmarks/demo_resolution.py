"""The demo's grid against its images: val PSNR of ``toolkit demo``'s scene (64x64, 40 views) with the
fast model at the preset's 128^3 grid, at one vertex a pixel (64^3; diffuse, or with the box
never shrunk) and at 3/4 of that (48^3, what the demo takes), at a fixed
step count (so the comparison holds on a busy machine). Writes ``<out>/demo_resolution.csv``
(step, seconds, train and val PSNR per variant) and prints the last and best val PSNR of each.

Usage (from the repository root)::

    python benchmarks/demo_resolution.py --steps 2400 --out benchmarks/results
"""

from __future__ import annotations

import argparse
import csv
import sys
import tempfile
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
VARIANTS = {
    "preset_128": {},
    "preset_128_diffuse": {"view_sh_degree": 0},
    "pixel_64": {"resolution": 64, "coarse_resolution": 32},
    "pixel_64_diffuse": {"resolution": 64, "coarse_resolution": 32, "view_sh_degree": 0},
    "pixel_64_no_shrink": {"resolution": 64, "coarse_resolution": 32, "shrink_step": 0},
    "pixel_48": {"resolution": 48, "coarse_resolution": 24},
}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--steps", type=int, default=2400)
    ap.add_argument("--size", type=int, default=64)
    ap.add_argument("--out", default="benchmarks/results")
    ap.add_argument("--variants", nargs="+", default=list(VARIANTS), choices=list(VARIANTS))
    args = ap.parse_args()
    sys.path.insert(0, str(ROOT))
    from toolkit.data import load_dataset
    from toolkit.data.demo_scene import make_demo_dataset
    from toolkit.models import model_config
    from toolkit.pipelines.train_nerf import train_nerf

    work = Path(tempfile.mkdtemp(prefix="demo_resolution_"))
    data = make_demo_dataset(work / "demo.npz", size=args.size, seed=0)
    rows = []
    for name in args.variants:
        over = VARIANTS[name]
        train_nerf(load_dataset(data), model_config("fast", **over), work / name, steps=args.steps, val_every=200,
                   progress=False, data_path=str(data), seed=0, lr_decay_steps=args.steps)
        with open(work / name / "metrics.csv") as f:
            got = [r for r in csv.DictReader(f) if r["val_psnr"]]
        rows += [{"variant": name, "run_steps": args.steps, "step": r["step"], "seconds": r["seconds"], "train_psnr": r["train_psnr"],
                  "val_psnr": r["val_psnr"]} for r in got]
        vals = [float(r["val_psnr"]) for r in got]
        print(f"{name}: last val {vals[-1]:.2f} dB, best {max(vals):.2f} dB", flush=True)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    with open(out / "demo_resolution.csv", "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=list(rows[0]))
        w.writeheader()
        w.writerows(rows)
    print(f"wrote {out / 'demo_resolution.csv'}")


if __name__ == "__main__":
    main()
