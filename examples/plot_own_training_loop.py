"""
A training loop of your own
===========================

``toolkit train`` is a short loop over library parts, and the same parts make a loop of your own:
the preset's config completed by the dataset (:func:`toolkit.pipelines.train_state.run_config`), the
model (:func:`toolkit.models.build_model`) and the optimiser it asks for
(:meth:`toolkit.models.Model.make_optimizer`), random rays over the training pixels
(:class:`toolkit.data.PixelRaySampler`), the learning-rate schedule (:mod:`toolkit.schedule`), and
the model's own losses (:meth:`toolkit.models.Model.loss_dict`).

This script trains the ``fast`` preset with the 20-line loop below and with
:func:`toolkit.pipelines.train_nerf.train_nerf` on the same data, seed and steps, and compares the
two: the loss of the first step and the val PSNR after the last. They agree because the loop takes
the same steps the trainer takes; the trainer adds checkpoints, logs, callbacks and ranks around
them. ``--data ../shared/data/lego_200x200.npz`` uses Lego instead of a generated scene.

Outputs: ``trainer/`` (the trainer's run folder), ``comparison.json``, ``own_loop_vs_trainer.png``.
"""

import argparse
import json
import os
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import torch

from toolkit.data import PixelRaySampler, load_dataset
from toolkit.data.demo_scene import make_demo_dataset
from toolkit.metrics import psnr
from toolkit.models import build_model
from toolkit.pipelines.train_nerf import train_nerf
from toolkit.pipelines.train_state import run_config
from toolkit.schedule import lr_at, set_lr

NAME = "own_training_loop"
parser = argparse.ArgumentParser(description=f"gallery example: {NAME}")
parser.add_argument("--out", default=os.path.join(os.environ.get("TOOLKIT_EXAMPLES_OUT", "examples_out"), NAME))
parser.add_argument("--smoke", action="store_true", help="tiny settings (a few seconds)")
parser.add_argument("--data", default=None, help="a .npz dataset or Blender folder, e.g. ../shared/data/lego_200x200.npz")
parser.add_argument("--steps", type=int, default=300)
args, _ = parser.parse_known_args()
smoke = args.smoke or os.environ.get("TOOLKIT_EXAMPLES_SMOKE") == "1"
out = Path(args.out)
out.mkdir(parents=True, exist_ok=True)
steps = 40 if smoke else args.steps

if args.data:
    dataset = load_dataset(args.data)
else:
    path = out / "demo_scene.npz"
    make_demo_dataset(path, size=16 if smoke else 48, n_train=8 if smoke else 40, n_val=1, n_test=2)
    dataset = load_dataset(path)
settings = {"model": "fast"}
if smoke:
    settings.update(resolution=16, coarse_resolution=8, upsample_steps=[10], shrink_step=20, occupancy_resolution=8,
                    num_samples=24, warmup_samples=8, batch_rays=256, occupancy_warmup_steps=2, occupancy_update_every=2)

# %%
# The loop
# --------
# Twenty lines: the schedule sets every group's lr, the model's ``before_step`` refreshes its
# occupancy grid and grows its grids (resizing the optimiser's moments), and the loss is the sum of
# the model's own terms (colour MSE and, for ``fast``, a sparsity term).


def train_own_loop(dataset, settings, steps, seed=0):
    cfg = run_config(dataset, settings)  # the preset, completed by the dataset's box and background
    torch.manual_seed(seed)
    model = build_model(cfg)
    optimizer = model.make_optimizer(cfg["lr"])
    generator = torch.Generator().manual_seed(seed)
    train = dataset.split("train")
    rays = PixelRaySampler(train.images, train.cameras, dataset.near, dataset.far, generator)
    background = None if cfg["background"] is None else torch.tensor(cfg["background"], dtype=torch.float32)
    losses = []
    model.train()
    for step in range(1, steps + 1):
        fraction = step / steps  # the share of the run spent: the lr schedule and a late upsample follow it
        set_lr(optimizer, lr_at(cfg, fraction))
        model.before_step(step, optimizer, fraction)
        batch, colours = rays.sample(cfg["batch_rays"])
        loss = sum(model.loss_dict(model(batch, background=background, generator=generator), colours).values())
        optimizer.zero_grad(set_to_none=True)
        loss.backward()
        optimizer.step()
        losses.append(loss.item())
    return model, losses, background


model, losses, background = train_own_loop(dataset, settings, steps)
val = dataset.split("val")
mine = model.render_image(val.cameras, 0, dataset.near, dataset.far, background=background)["rgb"]

# %%
# The trainer, on the same seed and steps
# ---------------------------------------
result = train_nerf(dataset, settings, out / "trainer", steps=steps, val_every=steps, val_views=1, log_every=1,
                    progress=False, overwrite=True)
theirs = result.model.render_image(val.cameras, 0, dataset.near, dataset.far, background=background)["rgb"]
comparison = {"steps": steps, "own_loss_step1": losses[0], "trainer_loss_step1": result.history[0]["loss"],
              "own_val_psnr": psnr(mine, val.images[0]), "trainer_val_psnr": psnr(theirs, val.images[0])}
(out / "comparison.json").write_text(json.dumps(comparison, indent=1))
print(json.dumps(comparison))

fig, axes = plt.subplots(1, 3, figsize=(9, 3.2))
for ax, img, title in zip(axes, (mine, theirs, val.images[0]),
                          (f"own loop {comparison['own_val_psnr']:.2f} dB",
                           f"train_nerf {comparison['trainer_val_psnr']:.2f} dB", "ground truth")):
    ax.imshow(img.clamp(0, 1).numpy())
    ax.set_title(title, fontsize=9)
    ax.axis("off")
fig.tight_layout()
fig.savefig(out / "own_loop_vs_trainer.png", dpi=100)
print(f"wrote {out}")
