"""
Pose refinement: cameras that learn with the field
==================================================

The poses of a real capture carry errors (a fraction of a degree to a few degrees from one ArUco
tag), and they bound the PSNR a field can reach. With ``refine_poses`` (``toolkit train
--refine-poses``) every training frame gets an se(3) correction ``c2w' = c2w · exp(δ)``
(:class:`toolkit.camera_opt.CameraCorrection`, kornia's ``Se3``), trained with the field in its
own optimiser group: the rendered colour's gradient reaches ``δ`` through the samples and rays.

This script perturbs the poses of the generated scene (seeded: each camera turned by 2 degrees
about a random axis and moved by 2 % of its distance), trains the fast model on them with and
without refinement, and plots the validation PSNR (val cameras aligned to the refined frame, see
:func:`toolkit.camera_opt.align_umeyama`) and the training cameras' rotation error against
training steps, and each frame's correction. ``--data ../shared/data/lego_200x200.npz`` uses Lego.

Outputs: ``perturbed/``, ``refined/`` (training folders, with ``cameras.csv``,
``corrections.csv``), ``pose_refinement.png``.
"""

import argparse
import csv
import os
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt

from toolkit.camera_opt import perturb_poses, pose_errors
from toolkit.cameras import Cameras
from toolkit.data import Split, load_dataset
from toolkit.data.demo_scene import make_demo_dataset
from toolkit.pipelines.train_nerf import train_nerf

NAME = "pose_refinement"
parser = argparse.ArgumentParser(description=f"gallery example: {NAME}")
parser.add_argument("--out", default=os.path.join(os.environ.get("TOOLKIT_EXAMPLES_OUT", "examples_out"), NAME))
parser.add_argument("--smoke", action="store_true", help="tiny settings (a few seconds)")
parser.add_argument("--data", default=None, help="a .npz dataset, e.g. ../shared/data/lego_200x200.npz")
parser.add_argument("--steps", type=int, default=250, help="training steps of each run")
args, _ = parser.parse_known_args()
smoke = args.smoke or os.environ.get("TOOLKIT_EXAMPLES_SMOKE") == "1"
out = Path(args.out)
out.mkdir(parents=True, exist_ok=True)

# %%
# Perturbed poses
# ---------------
if args.data:
    path = Path(args.data)
else:
    path = out / "demo_scene.npz"
    if smoke:
        make_demo_dataset(path, size=16, n_train=6, n_val=1, n_test=2)
    else:
        make_demo_dataset(path, size=32, n_train=20, n_val=2, n_test=2)


def perturbed():
    ds = load_dataset(path)
    clean = ds.train.cameras
    noisy = perturb_poses(clean.c2w, 2.0, 0.02, seed=0)
    ds.train = Split(Cameras(clean.K, noisy, clean.height, clean.width), ds.train.images)
    ds.extras = dict(ds.extras, reference_c2ws=clean.c2w.clone())  # scored in cameras.csv
    return ds, clean.c2w


dataset, clean_c2w = perturbed()
initial = float(pose_errors(dataset.train.cameras.c2w, clean_c2w)["rotation_deg"].mean())
print(f"mean rotation error of the perturbed training cameras: {initial:.3f} deg")

# %%
# Train with and without refinement
# ---------------------------------
steps = 6 if smoke else args.steps
cfg = {"model": "fast", "resolution": 16 if smoke else 48, "occupancy_resolution": 8 if smoke else 16,
       "num_samples": 24 if smoke else 96, "batch_rays": 256 if smoke else 1024}
if not args.data:
    cfg["aabb"] = [-1.5, -1.5, -1.5, 1.5, 1.5, 1.5]
runs = {}
for name, refine in (("perturbed", False), ("refined", True)):
    runs[name] = train_nerf(dataset, cfg, out / name, steps=steps, val_every=max(1, steps // 5), progress=False,
                            overwrite=True, refine_poses=refine, pose_settings={"warmup_steps": 2} if smoke else None)
    print(f"{name}: val PSNR {runs[name].val_psnr:.2f} dB after {runs[name].step} steps")

with open(out / "refined" / "cameras.csv") as fh:
    pose_rows = list(csv.DictReader(fh))
with open(out / "refined" / "corrections.csv") as fh:
    per_frame = list(csv.DictReader(fh))

# %%
# Curves and corrections
# ----------------------
fig, (a, b, c) = plt.subplots(1, 3, figsize=(13, 3.6))
for name, r in runs.items():
    pts = [(row["step"], row["val_psnr"]) for row in r.history if row.get("val_psnr") is not None]
    a.plot([p[0] for p in pts], [p[1] for p in pts], marker="o", label=name)
a.set_xlabel("step")
a.set_ylabel("val PSNR (dB)")
a.legend()
a.grid(alpha=0.3)
b.plot([0] + [int(r["step"]) for r in pose_rows], [initial] + [float(r["rotation_error_deg"]) for r in pose_rows], marker="o")
b.set_xlabel("step")
b.set_ylabel("mean rotation error (deg)")
b.grid(alpha=0.3)
c.bar([int(r["frame"]) for r in per_frame], [float(r["rotation_deg"]) for r in per_frame], color="tab:red")
c.set_xlabel("training frame")
c.set_ylabel("learned correction (deg)")
fig.tight_layout()
fig.savefig(out / "pose_refinement.png", dpi=100)
print(f"wrote {out}")
