"""PSNR against wall-clock seconds for the 2D field: MLP + positional encoding vs the grid encoding.

Both run through :func:`toolkit.pipelines.fit_image.fit_image` (what ``toolkit fit-image`` runs) on
a 512x512 photograph (scikit-image's astronaut, no download), each for the same wall-clock budget:
a few calibration steps give the seconds per step, and the step count is set to fill the budget.
PSNR is measured on the whole image outside the training clock. Writes
``<out>/image_psnr_vs_time.csv`` (``encoding,seconds,step,psnr``) and ``.png`` (log-scale seconds).

Usage (from the repository root)::

    python benchmarks/image_psnr_vs_time.py --seconds 30
"""

from __future__ import annotations

import argparse
import csv
import os
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

# the CS180 settings for PE, and the grid defaults this benchmark recommends for `--encoding grid`
CONFIGS = {
    "mlp_pe": dict(encoding="sinusoidal", width=256, num_layers=4, num_frequencies=10, lr=1e-2, batch=10000),
    "grid": dict(encoding="grid", width=32, num_layers=2, lr=3e-2, batch=65536),
}


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--seconds", type=float, default=30.0)
    p.add_argument("--image", default=None, help="an image file (default: the built-in 512x512 astronaut)")
    p.add_argument("--threads", type=int, default=min(os.cpu_count() or 1, 2))
    p.add_argument("--out", default=str(ROOT / "benchmarks" / "results"))
    args = p.parse_args()

    import torch

    from toolkit.pipelines.fit_image import default_image, fit_image, load_image

    torch.set_num_threads(args.threads)
    img = default_image() if args.image is None else load_image(args.image)
    rows = []
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    sys.path.insert(0, str(Path(__file__).resolve().parent))
    from reference_throughput import recorded

    with recorded(out / "image_psnr_vs_time_reference.json", args.threads):  # the machine's speed beside the results
        for name, cfg in CONFIGS.items():
            cal = fit_image(img, steps=5, log_every=10 ** 6, snapshots=(), progress=False, device="cpu", **cfg)
            per_step = cal.seconds / 5
            steps = max(10, int(args.seconds / per_step))
            t0 = time.time()
            res = fit_image(img, steps=steps, log_every=max(1, steps // 25), snapshots=(), progress=False, device="cpu", **cfg)
            for h in res.history:
                rows.append({"encoding": name, "seconds": h["seconds"], "step": h["step"], "psnr": h["psnr"],
                             "loadavg_1m": round(os.getloadavg()[0], 2)})
            print(f"{name}: {steps} steps, {res.seconds:.1f} s training ({time.time() - t0:.0f} s wall), final PSNR {res.psnr:.2f} dB",
                  flush=True)
    with open(out / "image_psnr_vs_time.csv", "w", newline="") as fh:
        w = csv.DictWriter(fh, fieldnames=["encoding", "seconds", "step", "psnr", "loadavg_1m"])
        w.writeheader()
        w.writerows(rows)
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6.5, 4.2))
    for name in CONFIGS:
        rs = [r for r in rows if r["encoding"] == name]
        ax.plot([r["seconds"] for r in rs], [r["psnr"] for r in rs], "o-", ms=3, label=name)
    ax.axhline(30, color="grey", lw=0.6, ls=":")
    ax.set_xscale("log")
    ax.set_xlabel("training wall-clock seconds")
    ax.set_ylabel("PSNR (dB), whole image")
    ax.set_title(f"2D field on a {img.shape[0]}x{img.shape[1]} photograph, {args.threads} CPU threads", fontsize=9)
    ax.grid(True, which="both", alpha=0.3)
    ax.legend()
    fig.tight_layout()
    fig.savefig(out / "image_psnr_vs_time.png", dpi=110)
    print(f"wrote {out / 'image_psnr_vs_time.csv'} and .png")


if __name__ == "__main__":
    main()
