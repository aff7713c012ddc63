"""
Cameras, rays and samples in 3D
===============================

Where the training views of a scene are, which rays a NeRF step draws through their pixels, and
where along those rays the field is evaluated. The scene is drawn with pyvista (offscreen) by
:mod:`toolkit.viz`:

1. every training camera of a dataset as a frustum with its image on the far face, random rays
   through random pixels, and points along them between ``near`` and ``far`` coloured by the pixel
   they come from (:func:`toolkit.viz.dataset_scene`);
2. one camera, a fan of its rays, and the jittered stratified samples of
   :class:`toolkit.samplers.StratifiedSampler` on them, coloured by their volume-rendering weight
   under the generated scene (bright where the ray meets a surface).

By default the dataset is the toolkit's generated demo scene; ``--data ../shared/data/lego_200x200.npz``
(or a Blender folder) shows Lego instead. Outputs: ``dataset_scene.png``, ``samples_scene.png``.
"""

import argparse
import os
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import imageio.v3 as iio
import matplotlib.pyplot as plt
import pyvista
import torch

pyvista.OFF_SCREEN = True

from toolkit.data import load_dataset
from toolkit.data.demo_scene import AnalyticScene, make_demo_dataset
from toolkit.models import query_field
from toolkit.rays import rays_from_pixels
from toolkit.rendering import volume_weights
from toolkit.samplers import StratifiedSampler
from toolkit.viz import build_scene, dataset_scene, save_scene_png

NAME = "cameras_rays_3d"
parser = argparse.ArgumentParser(description=f"gallery example: {NAME}")
parser.add_argument("--out", default=os.path.join(os.environ.get("TOOLKIT_EXAMPLES_OUT", "examples_out"), NAME))
parser.add_argument("--smoke", action="store_true", help="tiny settings (a few seconds)")
parser.add_argument("--data", default=None, help="a .npz dataset or Blender folder (default: the generated scene)")
args, _ = parser.parse_known_args()
smoke = args.smoke or os.environ.get("TOOLKIT_EXAMPLES_SMOKE") == "1"
out = Path(args.out)
out.mkdir(parents=True, exist_ok=True)
window = (480, 360) if smoke else (1024, 768)

# %%
# The dataset
# -----------
if args.data:
    dataset = load_dataset(args.data)
else:
    path = out / "demo_scene.npz"
    make_demo_dataset(path, size=16 if smoke else 48, n_train=8 if smoke else 24, n_val=1, n_test=4)
    dataset = load_dataset(path)
print(f"{len(dataset.train)} training views of {dataset.image_size}, near {dataset.near}, far {dataset.far}")

# %%
# Cameras, rays and points along them
# -----------------------------------
png1 = save_scene_png(out / "dataset_scene.png", dataset_scene(dataset, n_rays=16 if smoke else 48, n_points=12,
                                                               off_screen=True, window_size=window))

# %%
# Stratified samples weighted by the scene
# ----------------------------------------
# A fan of rays through the middle row of the first camera; each ray gets ``S`` jittered
# stratified samples, and the generated scene's densities give each sample its weight
# ``w_i = T_i (1 - exp(-sigma_i delta_i))``.
cams = dataset.train.cameras
H, W = dataset.image_size
n_rays = 8 if smoke else 24
uv = torch.stack([torch.linspace(0.5, W - 0.5, n_rays), torch.full((n_rays,), H / 2)], -1)
rays = rays_from_pixels(cams, torch.zeros(n_rays, dtype=torch.long), uv, dataset.near, dataset.far)
sampler = StratifiedSampler(24 if smoke else 64).train()
samples = sampler(rays, generator=torch.Generator().manual_seed(0))
field = AnalyticScene() if not args.data else None
if field is not None:
    density = query_field(field, samples, need_rgb=False).density
    weights = volume_weights(density, samples.deltas)
    a = (weights / weights.max().clamp_min(1e-6)).sqrt().numpy().reshape(-1, 1)
    colours = (1 - a) * [0.8, 0.8, 0.8] + a * [0.85, 0.05, 0.05]  # grey: no weight, red: the surface
else:  # no analytic field for real data: colour by depth along the ray instead
    t = ((samples.t_mids - dataset.near) / (dataset.far - dataset.near)).numpy().reshape(-1)
    colours = plt.get_cmap("viridis")(t)[:, :3]
plotter = build_scene(cams.c2w[:1].numpy(), cams.K[0].numpy(), H, W, images=dataset.train.images[:1],
                      ray_origins=rays.origins.numpy(), ray_dirs=rays.directions.numpy(), ray_length=dataset.far,
                      points=samples.positions.reshape(-1, 3).numpy(), point_colors=colours,
                      frustum_depth=0.5, off_screen=True, window_size=window)
png2 = save_scene_png(out / "samples_scene.png", plotter)

# %%
# Both scenes (the PNGs pyvista wrote)
fig, axes = plt.subplots(1, 2, figsize=(12, 4.6))
for ax, p, title in zip(axes, (png1, png2), ("training cameras, rays, points", "stratified samples (red: high weight)")):
    ax.imshow(iio.imread(p))
    ax.set_title(title)
    ax.axis("off")
fig.tight_layout()
fig.savefig(out / "scenes.png", dpi=100)
print(f"wrote {out}")
