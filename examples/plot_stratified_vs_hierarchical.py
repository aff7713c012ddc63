"""
Stratified against hierarchical sampling
========================================

A NeRF evaluates its field at a few points per ray and integrates with the volume-rendering
quadrature. *Stratified* sampling (:class:`toolkit.samplers.StratifiedSampler`) splits
``[near, far]`` into equal bins (jittered while training). *Hierarchical* sampling
(:class:`toolkit.samplers.PDFSampler`) uses the weights of a coarse stratified pass as a
piecewise-constant PDF and draws more samples where the weight is, i.e. near surfaces.

The field here is the toolkit's generated scene (:class:`toolkit.data.demo_scene.AnalyticScene`,
soft spheres of density up to 50), so the exact answer is known: a render with 1024 samples.

1. one ray through the big sphere: where the coarse samples, the PDF samples and the weights are;
2. the error of a rendered image against the reference for the same number ``N`` of samples in
   the final pass: ``N`` stratified samples against ``N/3`` coarse plus ``2N/3`` PDF samples (the
   fine pass re-evaluates the coarse points too, as NeRF does, so hierarchical sampling costs
   ``N/3`` more field evaluations per ray).

Outputs: ``one_ray.png``, ``error_vs_samples.png``, ``renders.png``.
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
from toolkit.metrics import psnr
from toolkit.models import RadianceFieldModel, query_field
from toolkit.rays import RayBundle, camera_rays
from toolkit.rendering import volume_weights
from toolkit.samplers import PDFSampler, StratifiedSampler

NAME = "stratified_vs_hierarchical"
parser = argparse.ArgumentParser(description=f"gallery example: {NAME}")
parser.add_argument("--out", default=os.path.join(os.environ.get("TOOLKIT_EXAMPLES_OUT", "examples_out"), NAME))
parser.add_argument("--smoke", action="store_true", help="tiny settings (a few seconds)")
args, _ = parser.parse_known_args()
smoke = args.smoke or os.environ.get("TOOLKIT_EXAMPLES_SMOKE") == "1"
out = Path(args.out)
out.mkdir(parents=True, exist_ok=True)
torch.manual_seed(0)
scene = AnalyticScene()
near, far = 2.0, 6.0

# %%
# One ray
# -------
# A ray from ``(0, 0, 4)`` straight down through the big sphere (radius 0.55 at the origin): the
# surface is at ``t = 3.45``.
ray = RayBundle.from_tensors(torch.tensor([[0.0, 0.0, 4.0]]), torch.tensor([[0.0, 0.0, -1.0]]), near, far)
coarse_sampler = StratifiedSampler(16, jitter=False)
coarse = coarse_sampler(ray)
w_coarse = volume_weights(query_field(scene, coarse, need_rgb=False).density, coarse.deltas)
fine = PDFSampler(32).eval()(ray, coarse, w_coarse)
w_fine = volume_weights(query_field(scene, fine, need_rgb=False).density, fine.deltas)
dense = StratifiedSampler(2048, jitter=False)(ray)
sigma_dense = query_field(scene, dense, need_rgb=False).density

fig, ax = plt.subplots(figsize=(8, 3.6))
ax.plot(dense.t_mids[0], sigma_dense[0] / sigma_dense.max(), color="0.6", label="density (scaled)")
ax.bar(coarse.t_starts[0], w_coarse[0], width=coarse.deltas[0], align="edge", alpha=0.4, label="coarse weights (16)")
ax.bar(fine.t_starts[0], w_fine[0], width=fine.deltas[0], align="edge", alpha=0.6, label="fine weights (16 + 32)")
ax.plot(fine.t_mids[0], torch.full_like(fine.t_mids[0], -0.05), "|", color="C1", ms=12, label="fine sample positions")
ax.plot(coarse.t_mids[0], torch.full_like(coarse.t_mids[0], -0.12), "|", color="C0", ms=12, label="coarse sample positions")
ax.set_xlabel("t along the ray")
ax.set_ylabel("weight")
ax.set_xlim(near, far)
ax.legend(fontsize=8, loc="upper right")
ax.set_title("hierarchical sampling puts the fine samples where the coarse weight is")
fig.tight_layout()
fig.savefig(out / "one_ray.png", dpi=100)

# %%
# Error against the number of field evaluations
# ---------------------------------------------
# A 30-degree elevation view of the scene, rendered with both strategies in eval mode (no jitter,
# deterministic PDF samples) and compared with a 1024-sample reference.
size = 24 if smoke else 64
cams = Cameras.from_focal(1.5 * size, orbit_poses(1, 4.0, elevation_deg=30.0, start_azimuth_deg=20.0), size, size)
rays = camera_rays(cams, 0, near, far)  # (H, W) rays


def render(model):
    return model.eval().render_rays(rays)["rgb"]  # (H, W, 3)


reference = render(RadianceFieldModel(scene, num_samples=256 if smoke else 1024))
budgets = (12, 24, 48) if smoke else (12, 24, 48, 96, 192)
rows = []
renders = {}
for n in budgets:
    strat = RadianceFieldModel(scene, num_samples=n)
    hier = RadianceFieldModel(scene, num_samples=n // 3, fine_field=scene, num_fine_samples=n - n // 3)
    img_s, img_h = render(strat), render(hier)
    rows.append((n, psnr(img_s.clamp(0, 1), reference), psnr(img_h.clamp(0, 1), reference)))
    renders[n] = (img_s, img_h)
    print(f"N = {n:4d}: stratified {rows[-1][1]:6.2f} dB, hierarchical {rows[-1][2]:6.2f} dB")

fig, ax = plt.subplots(figsize=(5, 3.6))
ax.plot([r[0] for r in rows], [r[1] for r in rows], marker="o", label="stratified N")
ax.plot([r[0] for r in rows], [r[2] for r in rows], marker="s", label="N/3 coarse + 2N/3 PDF")
ax.set_xscale("log", base=2)
ax.set_xlabel("samples per ray in the final pass (N)")
ax.set_ylabel("PSNR against the reference (dB)")
ax.grid(alpha=0.3)
ax.legend()
fig.tight_layout()
fig.savefig(out / "error_vs_samples.png", dpi=100)

n0 = budgets[0]
fig, axes = plt.subplots(1, 3, figsize=(9, 3.2))
for ax, img, title in zip(axes, (renders[n0][0], renders[n0][1], reference),
                          (f"stratified, {n0}", f"hierarchical, {n0 // 3} + {n0 - n0 // 3}", "reference")):
    ax.imshow(img.clamp(0, 1).numpy())
    ax.set_title(title, fontsize=9)
    ax.axis("off")
fig.tight_layout()
fig.savefig(out / "renders.png", dpi=100)
print(f"wrote {out}")
