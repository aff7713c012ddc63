"""
The fast field: voxel grids with empty-space skipping
=====================================================

The ``"fast"`` model preset (:mod:`toolkit.models.voxel`) stores density and colour directly in
dense voxel grids (:class:`toolkit.fields.VoxelField`, no MLP) and skips empty space with
an occupancy grid (:class:`toolkit.occupancy.OccupancyGrid`): samples in cells known to be empty,
and samples behind an opaque surface, are never evaluated. On a CPU it reaches a given PSNR many
times sooner than the MLP NeRF.

This script trains both models on the same generated scene for the same wall-clock budget and
plots validation PSNR against seconds of training (the error-against-run-time view of
``docs/performance.md``), then renders an orbit of the fast model. ``--data
../shared/data/lego_200x200.npz`` uses Lego instead.

Outputs: ``fast/`` and ``small/`` (training folders), ``psnr_vs_seconds.png``, ``renders.png``,
``orbit/rgb.gif``.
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
from toolkit.models import model_config
from toolkit.pipelines.demo import demo_config
from toolkit.pipelines.render import render_path, scene_orbit
from toolkit.pipelines.train_nerf import train_nerf

NAME = "fast_field"
parser = argparse.ArgumentParser(description=f"gallery example: {NAME}")
parser.add_argument("--out", default=os.path.join(os.environ.get("TOOLKIT_EXAMPLES_OUT", "examples_out"), NAME))
parser.add_argument("--smoke", action="store_true", help="tiny settings (a few seconds)")
parser.add_argument("--data", default=None, help="a .npz dataset or Blender folder, e.g. ../shared/data/lego_200x200.npz")
parser.add_argument("--seconds", type=float, default=50.0, help="training budget of each model, seconds")
args, _ = parser.parse_known_args()
smoke = args.smoke or os.environ.get("TOOLKIT_EXAMPLES_SMOKE") == "1"
out = Path(args.out)
out.mkdir(parents=True, exist_ok=True)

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

# %%
# Two models, one budget
# ----------------------
configs = {"fast": model_config("fast"), "small": demo_config("small")}
if smoke:
    configs["fast"].update(resolution=16, occupancy_resolution=8, num_samples=24, warmup_samples=8, batch_rays=256,
                           occupancy_warmup_steps=2, occupancy_update_every=2)
    configs["small"].update(width=32, depth=2, skips=[], num_samples=16, batch_rays=256)
else:
    configs["fast"].update(resolution=96, coarse_resolution=48, batch_rays=2048)  # 48^3 -> 68^3 at step 150 -> 96^3 at 0.35
results = {}
for name, cfg in configs.items():
    r = train_nerf(dataset, cfg, out / name, steps=6 if smoke else None, minutes=None if smoke else args.seconds / 60,
                   val_every=3 if smoke else 10, val_views=1, log_every=1 if smoke else 10,
                   progress=False, lr_decay_steps=3000 if name == "small" else 1500, overwrite=True)
    results[name] = r
    print(f"{name}: {r.step} steps in {r.seconds:.1f} s, val PSNR {r.val_psnr}")

fig, ax = plt.subplots(figsize=(6, 3.8))
for name, r in results.items():
    pts = [(row["seconds"], row["val_psnr"]) for row in r.history if row.get("val_psnr") is not None]
    ax.plot([p[0] for p in pts], [p[1] for p in pts], marker="o", label=f"{name} ({r.step} steps)")
ax.set_xlabel("seconds of training (wall clock)")
ax.set_ylabel("validation PSNR (dB)")
ax.grid(alpha=0.3)
ax.legend()
ax.set_title("error against run time")
fig.tight_layout()
fig.savefig(out / "psnr_vs_seconds.png", dpi=100)

# %%
# Renders and an orbit of the fast model
# --------------------------------------
val = dataset.val if dataset.val is not None and dataset.val.images is not None else dataset.train
bg = None if dataset.background is None else torch.tensor(dataset.background, dtype=torch.float32)
fig, axes = plt.subplots(1, 3, figsize=(9, 3.2))
for ax, (name, r) in zip(axes, results.items()):
    img = r.model.eval().render_image(val.cameras, 0, dataset.near, dataset.far, ("rgb",), background=bg)["rgb"]
    ax.imshow(img.clamp(0, 1).numpy())
    ax.set_title(name, fontsize=9)
axes[2].imshow(val.images[0].numpy())
axes[2].set_title("ground truth", fontsize=9)
for ax in axes:
    ax.axis("off")
fig.tight_layout()
fig.savefig(out / "renders.png", dpi=100)

train_cams = dataset.train.cameras
cams = Cameras.from_K(train_cams.K[0], scene_orbit(train_cams.c2w, 3 if smoke else 24), train_cams.height, train_cams.width)
if train_cams.height > 100:
    cams = cams.resize(train_cams.height // 2, train_cams.width // 2)
render_path(results["fast"].model.eval(), cams, dataset.near, dataset.far, out / "orbit", ("rgb",), background=bg,
            progress=False)
print(f"wrote {out}")
