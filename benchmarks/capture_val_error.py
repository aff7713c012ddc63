"""Where a trained capture model's error lies: by region, by spatial frequency, train views beside val views.

For a checkpoint and its dataset (e.g. the capture_mouse run of ``benchmarks/capture_mouse_nerf.py``),
every view of the ``val`` split and every ``--train-every``-th training photo is rendered and
compared with its photo:

* **regions** (each pixel's ray): ``box`` (the box's content is more than half opaque), ``floor``
  (the ray goes down and the box lets it through: the floor plane or the page on it), ``up`` (the
  room above the horizon); ``floor, < 3 views``: floor points that fewer than three training
  cameras see (what no model can have learnt). Per region: its share of the pixels and of the
  squared error.
* **frequency**: PSNR after a Gaussian blur of both images (sigma 0, 1, 2, 4, 8 pixels): what
  remains at sigma 8 is low-frequency error (shading, exposure, the room's layout), what the
  blur removes is detail (texture, edges, alignment); and the PSNR after the best per-image
  colour affine (exposure and white balance).

Writes ``<out>/<tag>.md`` (the tables) and ``<out>/<tag>.jpg`` (per view: photo, render, squared
error, white at 0.05; val views first).

Usage (from the repository root)::

    PYTHONPATH=$PWD python benchmarks/capture_val_error.py RUN/checkpoint.pt mouse_200.npz --tag capture_mouse_val_error
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

BLURS = (0, 1, 2, 4, 8)


def _psnr(a, b) -> float:
    from toolkit.metrics import mse_to_psnr

    return mse_to_psnr(max(float(((a - b) ** 2).mean()), 1e-12))


def view_errors(model, dataset, cameras, index, image, train_cameras) -> tuple[dict, np.ndarray, np.ndarray]:
    """Region shares, blurred PSNRs and the affine-corrected PSNR of one view; its render and squared error."""
    import cv2
    import torch

    from toolkit.rays import camera_rays

    H, W = cameras.height, cameras.width
    out = model.render_image(cameras, index, dataset.near, dataset.far, ("rgb", "opacity"), 8192)
    pred, gt = out["rgb"].numpy(), image.numpy()
    se = ((pred - gt) ** 2).mean(-1)
    rays = camera_rays(cameras, index, dataset.near, dataset.far)
    d, o = rays.directions.reshape(H, W, 3), rays.origins.reshape(H, W, 3)
    down = (d[..., 2] < -1e-6).numpy()
    opaque = (out["opacity"][..., 0] > 0.5).numpy()
    # how many training cameras see each floor point (in front of them, inside their image)
    t = -o[..., 2] / torch.where(d[..., 2].abs() > 1e-6, d[..., 2], torch.full_like(d[..., 2], -1e-6))
    pts = (o + t[..., None] * d)[torch.from_numpy(down)]
    w2c = torch.linalg.inv(train_cameras.c2w)
    cam = torch.einsum("nij,mj->nmi", w2c[:, :3, :3], pts) + w2c[:, None, :3, 3]
    uvw = torch.einsum("nij,nmj->nmi", train_cameras.K, cam)
    u, v = uvw[..., 0] / uvw[..., 2], uvw[..., 1] / uvw[..., 2]
    seen = ((uvw[..., 2] > 0) & (u >= 0) & (u < W) & (v >= 0) & (v < H)).sum(0).numpy()
    few = np.zeros((H, W), bool)
    few[down] = seen < 3
    regions = {"box": opaque, "floor": down & ~opaque, "up": ~down & ~opaque, "floor, < 3 views": down & ~opaque & few}
    total = float(se.sum())
    row = {name: (float(m.mean()), float(se[m].sum()) / total) for name, m in regions.items()}
    for s in BLURS:
        a, b = (pred, gt) if s == 0 else (cv2.GaussianBlur(pred, (0, 0), s), cv2.GaussianBlur(gt, (0, 0), s))
        row[f"blur {s}"] = _psnr(a, b)
    X = np.c_[pred.reshape(-1, 3), np.ones(H * W)]
    coef, *_ = np.linalg.lstsq(X, gt.reshape(-1, 3), rcond=None)
    row["affine"] = _psnr(X @ coef, gt.reshape(-1, 3))
    return row, pred, se


def main(argv=None) -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("checkpoint")
    p.add_argument("data")
    p.add_argument("--train-every", type=int, default=8, help="every k-th training photo is scored beside the val ones")
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--out", default=str(ROOT / "benchmarks" / "results"))
    p.add_argument("--tag", default="capture_val_error")
    args = p.parse_args(argv)

    import imageio.v3 as iio
    import torch

    from toolkit.data import load_dataset
    from toolkit.pipelines.render import model_from_checkpoint

    torch.set_num_threads(args.threads)
    model, ckpt = model_from_checkpoint(args.checkpoint)
    ds = load_dataset(args.data)
    train = ds.split("train")
    results, panels = {}, []
    for split, every in (("val", 1), ("train", args.train_every)):
        sp = ds.split(split)
        rows = []
        for i in range(0, len(sp), every):
            row, pred, se = view_errors(model, ds, sp.cameras, i, sp.images[i], train.cameras)
            rows.append(row)
            panels.append(np.concatenate([sp.images[i].numpy(), pred, np.repeat(np.clip(se / 0.05, 0, 1)[..., None], 3, -1)], 1))
        results[split] = rows
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    iio.imwrite(out / f"{args.tag}.jpg", (np.concatenate(panels, 0) * 255).round().astype(np.uint8), quality=85)
    lines = [f"# Where the error lies: `{args.checkpoint}` (step {int(ckpt['step'])}) on `{args.data}`", "",
             f"`PYTHONPATH=$PWD python benchmarks/capture_val_error.py {' '.join(argv or sys.argv[1:])}`", "",
             "Regions: share of the pixels / share of the squared error (means over the views).", "",
             ]
    names = [k for k in results["val"][0] if not k.startswith("blur") and k != "affine"]
    lines.append("| views | n | " + " | ".join(names) + " |")
    lines.append("|---|---:|" + "---|" * len(names))
    for split, rows in results.items():
        cells = [f"{np.mean([r[k][0] for r in rows]):.3f} / {np.mean([r[k][1] for r in rows]):.3f}" for k in names]
        lines.append(f"| {split} | {len(rows)} | " + " | ".join(cells) + " |")
    lines += ["", "PSNR (dB, mean over the views) after a Gaussian blur of photo and render (sigma in pixels), "
              "and after the best per-image colour affine:", "",
              "| views | " + " | ".join(f"sigma {s}" for s in BLURS) + " | affine |", "|---|" + "---:|" * (len(BLURS) + 1)]
    for split, rows in results.items():
        lines.append(f"| {split} | " + " | ".join(f"{np.mean([r[f'blur {s}'] for r in rows]):.2f}" for s in BLURS)
                     + f" | {np.mean([r['affine'] for r in rows]):.2f} |")
    (out / f"{args.tag}.md").write_text("\n".join(lines) + "\n")
    print("\n".join(lines))


if __name__ == "__main__":
    main()
