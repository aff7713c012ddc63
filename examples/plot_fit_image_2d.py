"""
Fitting a 2D neural field, and the width x L study
==================================================

A 2D neural field maps a pixel coordinate ``(x, y)`` in ``[0, 1]^2`` to a colour. Here
:func:`toolkit.pipelines.fit_image.fit_image` fits :class:`toolkit.fields.NeuralField2D`
(sinusoidal positional encoding with ``L`` frequencies, then an MLP of a given width) to
scikit-image's astronaut photograph, downscaled so it runs on a laptop CPU.

The script shows

1. the reconstruction improving over training (snapshots beside the target) and the PSNR curve
   against steps and against seconds of training;
2. the **width x L** study: the same budget of steps for every combination of hidden width and
   number of encoding frequencies. Without enough frequencies (small ``L``) the field is blurry
   whatever its width (the spectral bias of MLPs); with many frequencies a narrow network cannot
   use them all.

Outputs (in ``--out``): ``fit/`` (``metrics.csv``, ``psnr.png``, ``progress.png``, ``final.png``),
``study_grid.png`` (final images of the study) and ``study_psnr.png`` (PSNR per configuration).
"""

import argparse
import os
import time
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import numpy as np
from skimage.transform import resize

from toolkit.pipelines.fit_image import default_image, fit_image

NAME = "fit_image_2d"
parser = argparse.ArgumentParser(description=f"gallery example: {NAME}")
parser.add_argument("--out", default=os.path.join(os.environ.get("TOOLKIT_EXAMPLES_OUT", "examples_out"), NAME))
parser.add_argument("--smoke", action="store_true", help="tiny settings (a few seconds)")
parser.add_argument("--image", default=None, help="an RGB image file (default: scikit-image's astronaut)")
args, _ = parser.parse_known_args()
smoke = args.smoke or os.environ.get("TOOLKIT_EXAMPLES_SMOKE") == "1"
out = Path(args.out)
out.mkdir(parents=True, exist_ok=True)

size = 32 if smoke else 96
steps = 15 if smoke else 300
study_steps = 10 if smoke else 150
widths = (16, 32) if smoke else (32, 128)
Ls = (0, 4) if smoke else (0, 4, 10)

# %%
# The target
# ----------
# Any RGB image works (``--image``); by default the astronaut, resized to ``size x size``.
if args.image:
    from toolkit.pipelines.fit_image import load_image

    image = load_image(args.image)
else:
    image = default_image()
target = resize(image, (size, size), anti_aliasing=True).astype(np.float32)  # float in [0, 1]

# %%
# One fit, with snapshots and curves
# ----------------------------------
# ``fit_image`` writes ``metrics.csv``, the PSNR curves and snapshot images into its folder.
t0 = time.perf_counter()
result = fit_image(target, out / "fit", steps=steps, width=64 if smoke else 128, num_frequencies=4 if smoke else 10,
                   lr=1e-2, batch=min(2048, size * size // 2), log_every=max(1, steps // 20),
                   snapshots=(1, max(1, steps // 10), max(1, steps // 2)), progress=False)
print(f"fit: {result.psnr:.2f} dB after {steps} steps ({result.seconds:.1f} s of training, "
      f"{time.perf_counter() - t0:.1f} s in all)")

fig, axes = plt.subplots(1, 2, figsize=(7, 3.5))
axes[0].imshow(np.clip(result.final.numpy(), 0, 1))
axes[0].set_title(f"field, {result.psnr:.1f} dB")
axes[1].imshow(target)
axes[1].set_title("target")
for ax in axes:
    ax.axis("off")
fig.tight_layout()
fig.savefig(out / "fit_vs_target.png", dpi=100)

# %%
# The width x L study
# -------------------
# Every configuration gets the same number of steps; the grid shows the final images.
rows = []
images = {}
for L in Ls:
    for w in widths:
        r = fit_image(target, None, steps=study_steps, width=w, num_frequencies=L, lr=1e-2, batch=min(2048, size * size // 2),
                      log_every=study_steps, snapshots=(), progress=False)
        rows.append((L, w, r.psnr, r.seconds))
        images[(L, w)] = np.clip(r.final.numpy(), 0, 1)
        print(f"L={L:2d} width={w:4d}: {r.psnr:6.2f} dB in {r.seconds:5.1f} s")

fig, axes = plt.subplots(len(Ls), len(widths), figsize=(2.6 * len(widths), 2.6 * len(Ls)), squeeze=False)
for i, L in enumerate(Ls):
    for j, w in enumerate(widths):
        ax = axes[i, j]
        ax.imshow(images[(L, w)])
        ax.set_xticks([])
        ax.set_yticks([])
        psnr_ = next(p for (l_, w_, p, _) in rows if l_ == L and w_ == w)
        ax.set_title(f"{psnr_:.1f} dB", fontsize=9)
        if j == 0:
            ax.set_ylabel(f"L = {L}")
        if i == len(Ls) - 1:
            ax.set_xlabel(f"width = {w}")
fig.suptitle(f"width x L after {study_steps} steps")
fig.tight_layout()
fig.savefig(out / "study_grid.png", dpi=100)

fig, ax = plt.subplots(figsize=(5, 3.5))
for w in widths:
    ax.plot(Ls, [p for (l_, w_, p, _) in rows if w_ == w], marker="o", label=f"width {w}")
ax.set_xlabel("L (encoding frequencies)")
ax.set_ylabel("PSNR (dB)")
ax.grid(alpha=0.3)
ax.legend()
fig.tight_layout()
fig.savefig(out / "study_psnr.png", dpi=100)
print(f"wrote {out}")
