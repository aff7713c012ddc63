"""
Training a small NeRF and rendering an orbit
============================================

The whole NeRF job on a laptop CPU: posed images, a radiance field trained by
:func:`toolkit.pipelines.train_nerf.train_nerf` (random rays over all training pixels, volume
rendering, Adam on the MSE), then an orbit around the scene rendered to a GIF with
:func:`toolkit.pipelines.render.render_path`.

By default the images are rendered from the toolkit's generated scene
(:func:`toolkit.data.demo_scene.make_demo_dataset`, no download); ``--data
../shared/data/lego_200x200.npz`` trains on Lego instead (then expect a blurry but recognisable
model after the default minute and a half). The model is the small MLP NeRF of ``toolkit demo``
(:func:`toolkit.pipelines.demo.demo_config` with ``"small"``: width 128, depth 4, 48 samples).

Outputs: ``train/`` (``metrics.csv``, ``psnr.png`` with PSNR against steps and seconds,
``val/`` renders, ``checkpoint.pt``), ``orbit/rgb.gif`` and ``orbit/depth.gif`` (depth masked with
``acc_thresh``), and ``summary.png`` (curves and a validation render beside the ground truth).
"""

import argparse
import os
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import torch

from toolkit.cameras import Cameras
from toolkit.data import load_dataset
from toolkit.data.demo_scene import make_demo_dataset
from toolkit.pipelines.demo import demo_config
from toolkit.pipelines.render import render_path, scene_orbit
from toolkit.pipelines.train_nerf import train_nerf

NAME = "train_small_nerf"
parser = argparse.ArgumentParser(description=f"gallery example: {NAME}")
parser.add_argument("--out", default=os.path.join(os.environ.get("TOOLKIT_EXAMPLES_OUT", "examples_out"), NAME))
parser.add_argument("--smoke", action="store_true", help="tiny settings (a few seconds)")
parser.add_argument("--data", default=None, help="a .npz dataset or Blender folder, e.g. ../shared/data/lego_200x200.npz")
parser.add_argument("--minutes", type=float, default=1.5, help="training budget (wall clock of the training steps)")
args, _ = parser.parse_known_args()
smoke = args.smoke or os.environ.get("TOOLKIT_EXAMPLES_SMOKE") == "1"
out = Path(args.out)
out.mkdir(parents=True, exist_ok=True)
torch.set_num_threads(max(1, min(4, torch.get_num_threads())))

# %%
# The data
# --------
if args.data:
    dataset = load_dataset(args.data)
else:
    path = out / "demo_scene.npz"
    if smoke:
        make_demo_dataset(path, size=16, n_train=6, n_val=1, n_test=2)
    else:
        make_demo_dataset(path, size=48, n_train=40, n_val=2, n_test=4)
    dataset = load_dataset(path)
print(f"{len(dataset.train)} training images of {dataset.image_size}")

# %%
# Training
# --------
# Budgeted by steps in smoke mode and by minutes otherwise; validation renders go to ``train/val``.
cfg = demo_config("small")
if smoke:
    cfg.update(width=32, depth=2, skips=[], num_samples=16, batch_rays=256)
result = train_nerf(dataset, cfg, out / "train", steps=6 if smoke else None, minutes=None if smoke else args.minutes,
                    val_every=3 if smoke else 25, val_views=1, log_every=1 if smoke else 10, progress=False,
                    lr_decay_steps=3000, overwrite=True)
print(f"{result.step} steps in {result.seconds:.1f} s of training; val PSNR {result.val_psnr}")

# %%
# An orbit around the scene
# -------------------------
# The orbit circles the point nearest to all training cameras' optical axes at their mean distance
# and elevation (:func:`toolkit.pipelines.render.scene_orbit`); Lego is rendered at half size.
model = result.model.eval()
train_cams = dataset.train.cameras
poses = scene_orbit(train_cams.c2w, 3 if smoke else 24)
cams = Cameras.from_K(train_cams.K[0], poses, train_cams.height, train_cams.width)
if train_cams.height > 100:
    cams = cams.resize(train_cams.height // 2, train_cams.width // 2)
bg = None if cfg.get("background") is None else torch.tensor(cfg["background"])
if dataset.background is not None:
    bg = torch.tensor(dataset.background, dtype=torch.float32)
written = render_path(model, cams, dataset.near, dataset.far, out / "orbit", ("rgb", "depth"), background=bg,
                      acc_thresh=0.3, progress=False)
print("orbit:", written["rgb"][-1] if written["rgb"][-1].suffix == ".gif" else written["rgb"])

# %%
# Curves and a validation view
# ----------------------------
rows = result.history
val_split = dataset.val if dataset.val is not None and dataset.val.images is not None else dataset.train
pred = model.render_image(val_split.cameras, 0, dataset.near, dataset.far, ("rgb",), background=bg)["rgb"]
fig, axes = plt.subplots(1, 4, figsize=(13, 3.2), gridspec_kw={"width_ratios": [1.6, 1.6, 1, 1]})
for key, style in (("train_psnr", "-"), ("val_psnr", "o-")):
    pts = [(r["step"], r["seconds"], r[key]) for r in rows if r.get(key) is not None]
    if pts:
        axes[0].plot([p[0] for p in pts], [p[2] for p in pts], style, label=key)
        axes[1].plot([p[1] for p in pts], [p[2] for p in pts], style, label=key)
axes[0].set_xlabel("step")
axes[1].set_xlabel("seconds of training")
for ax in axes[:2]:
    ax.set_ylabel("PSNR (dB)")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
axes[2].imshow(pred.clamp(0, 1).numpy())
axes[2].set_title("model", fontsize=9)
axes[3].imshow(val_split.images[0].numpy())
axes[3].set_title("ground truth", fontsize=9)
for ax in axes[2:]:
    ax.axis("off")
fig.tight_layout()
fig.savefig(out / "summary.png", dpi=100)
print(f"wrote {out}")
