"""
Volume rendering: colour, depth and opacity
===========================================

From densities ``sigma_i`` and interval lengths ``delta_i`` along a ray,
:func:`toolkit.rendering.volume_weights` gives the weights
``w_i = T_i (1 - exp(-sigma_i delta_i))`` with ``T_i = exp(-sum_{j<i} sigma_j delta_j)``; every
output reuses them (:class:`toolkit.rendering.VolumeRenderer`):

* colour ``sum_i w_i c_i + (1 - sum_i w_i) c_bg``: the background shows through wherever the
  opacity is below 1 (the same scene on black, white and blue);
* expected depth ``sum_i w_i t_i`` (pulled towards 0 by half-transparent rays), the normalised
  depth ``sum_i w_i t_i / sum_i w_i`` (the depth *given* a hit, noisy where almost nothing was hit),
  and the normalised depth with ``acc_thresh`` masking (rays whose opacity is below the threshold
  are set to 0: background and faint haze are cut away);
* opacity ``sum_i w_i``.

The scene is the toolkit's analytic one, made hazy (maximum density 3 instead of 50, soft edges) so
opacities between 0 and 1 occur. A second figure shows the weights in the stiff cases the
renderer must survive (densities up to ``1e10``, an empty ray, ``near == far``). Outputs:
``colour_backgrounds.png``, ``depth_opacity.png``, ``stiff_cases.png``.
"""

import argparse
import os
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import torch

from toolkit.cameras import Cameras, orbit_poses
from toolkit.data.demo_scene import AnalyticScene
from toolkit.models import query_field
from toolkit.plots import colorize
from toolkit.rays import RayBundle, camera_rays
from toolkit.rendering import VolumeRenderer, render_depth, volume_weights
from toolkit.samplers import StratifiedSampler

NAME = "volume_rendering"
parser = argparse.ArgumentParser(description=f"gallery example: {NAME}")
parser.add_argument("--out", default=os.path.join(os.environ.get("TOOLKIT_EXAMPLES_OUT", "examples_out"), NAME))
parser.add_argument("--smoke", action="store_true", help="tiny settings (a few seconds)")
parser.add_argument("--acc-thresh", type=float, default=0.3, help="opacity below which depth is masked")
args, _ = parser.parse_known_args()
smoke = args.smoke or os.environ.get("TOOLKIT_EXAMPLES_SMOKE") == "1"
out = Path(args.out)
out.mkdir(parents=True, exist_ok=True)

size = 32 if smoke else 128
num_samples = 48 if smoke else 192
near, far = 2.0, 6.0
scene = AnalyticScene(sigma_max=3.0, edge=0.08)

# %%
# Render once, reuse the weights
# ------------------------------
cams = Cameras.from_focal(1.5 * size, orbit_poses(1, 4.0, elevation_deg=30.0, start_azimuth_deg=30.0), size, size)
rays = camera_rays(cams, 0, near, far).flatten()
samples = StratifiedSampler(num_samples, jitter=False)(rays)
with torch.no_grad():
    field = query_field(scene, samples)
    weights = volume_weights(field.density, samples.deltas)
renderer = VolumeRenderer()
backgrounds = {"black (none)": None, "white": torch.tensor([1.0, 1.0, 1.0]), "blue": torch.tensor([0.2, 0.3, 0.8])}
colours = {name: renderer(field.density, field.rgb, samples, outputs=("rgb",), background=bg, weights=weights)["rgb"]
           for name, bg in backgrounds.items()}
opacity = renderer(field.density, None, samples, outputs=("opacity",), weights=weights)["opacity"]
depth = render_depth(weights, samples.t_mids)
depth_norm = render_depth(weights, samples.t_mids, normalize=True)
depth_masked = render_depth(weights, samples.t_mids, normalize=True, acc_thresh=args.acc_thresh)
img = lambda x: x.reshape(size, size, -1)
print(f"opacity: min {opacity.min():.3f}, max {opacity.max():.3f}; "
      f"{(opacity < args.acc_thresh).float().mean():.0%} of the rays are below acc_thresh={args.acc_thresh}")

fig, axes = plt.subplots(1, 3, figsize=(9, 3.3))
for ax, (name, rgb) in zip(axes, colours.items()):
    ax.imshow(img(rgb).clamp(0, 1).numpy())
    ax.set_title(f"background: {name}", fontsize=9)
    ax.axis("off")
fig.tight_layout()
fig.savefig(out / "colour_backgrounds.png", dpi=100)

# %%
# Depth and opacity
# -----------------
# Depth maps are coloured over ``[near, far]``; masked rays are black.
fig, axes = plt.subplots(1, 4, figsize=(12, 3.4))
panels = [
    (colorize(img(depth)[..., 0], near, far), "expected depth sum w t"),
    (colorize(img(depth_norm)[..., 0], near, far), "normalised: sum w t / sum w"),
    (colorize(img(depth_masked)[..., 0], near, far, mask=img(opacity)[..., 0] >= args.acc_thresh),
     f"normalised, acc_thresh={args.acc_thresh}"),
    (img(opacity)[..., 0].numpy(), "opacity sum w"),
]
for ax, (im, title) in zip(axes, panels):
    ax.imshow(im, cmap="gray", vmin=0, vmax=1)
    ax.set_title(title, fontsize=9)
    ax.axis("off")
fig.tight_layout()
fig.savefig(out / "depth_opacity.png", dpi=100)

# %%
# Stiff cases
# -----------
# Weights stay finite and in ``[0, 1]`` however large the densities or intervals; an empty ray
# has zero opacity; ``near == far`` gives zero-length intervals and zero weight.
cases = {
    "sigma = 1e10 at t=3": (torch.where((samples.t_mids[:1] - 3.0).abs() < 0.05, 1e10, 0.0), samples.deltas[:1]),
    "sigma = 1e-8 everywhere": (torch.full_like(samples.deltas[:1], 1e-8), samples.deltas[:1]),
    "empty ray (sigma = 0)": (torch.zeros_like(samples.deltas[:1]), samples.deltas[:1]),
    "delta = 1e10, sigma = 1": (torch.ones_like(samples.deltas[:1]), torch.full_like(samples.deltas[:1], 1e10)),
}
short = StratifiedSampler(num_samples, jitter=False)(RayBundle.from_tensors(rays.origins[:1], rays.directions[:1], 3.0, 3.0))
cases["near == far"] = (torch.full_like(short.deltas, 1e10), short.deltas)
fig, ax = plt.subplots(figsize=(8, 3.4))
for k, (name, (sig, dl)) in enumerate(cases.items()):
    w = volume_weights(sig, dl)[0]
    ax.plot(range(len(w)), w + 0.0 * k, marker=".", label=f"{name}: sum w = {float(w.sum()):.3g}")
    print(f"{name:26s} sum w = {float(w.sum()):.6g}, finite: {bool(torch.isfinite(w).all())}")
ax.set_xlabel("sample index")
ax.set_ylabel("weight")
ax.legend(fontsize=8)
ax.set_title("volume_weights in stiff cases")
fig.tight_layout()
fig.savefig(out / "stiff_cases.png", dpi=100)
print(f"wrote {out}")
