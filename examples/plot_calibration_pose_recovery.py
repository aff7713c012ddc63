"""
Calibration and pose recovery on a synthetic capture
====================================================

The capture workflow of :mod:`toolkit.calibration` (see the capture page), checked against ground
truth. :mod:`toolkit.calibration.synthetic` ray-casts photos with known intrinsics, OpenCV lens
distortion and poses:

1. **calibration**: photos of a printed 5 x 4 grid of ArUco tags from tilted views are
   calibrated with :func:`toolkit.calibration.calibrate.calibrate_photos` (tag detection, then
   ``cv2.calibrateCamera`` on the board); the recovered ``K`` and distortion are compared with the
   true ones;
2. **pose recovery**: photos taken walking around an object beside a single tag are turned into a
   NeRF dataset by :func:`toolkit.calibration.capture.capture_dataset` (tag pose by IPPE + LM per
   photo, undistortion, crop, resize); the recovered camera-to-world poses are compared with the
   true ones (rotation error in degrees, position error in millimetres), and the capture report's
   coverage and warnings are printed.

Outputs: ``calibration_photos.png``, ``capture_photos.png``, ``pose_errors.png``,
``camera_positions.png``, ``capture_report.json``.
"""

import argparse
import json
import os
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import numpy as np

from toolkit.calibration import calibrate_photos, grid_board
from toolkit.calibration.capture import capture_dataset, save_report
from toolkit.calibration.poses import rotation_error_deg
from toolkit.calibration.synthetic import DEFAULT_DIST, DEFAULT_K, make_calibration_set, make_object_capture, write_images

NAME = "calibration_pose_recovery"
parser = argparse.ArgumentParser(description=f"gallery example: {NAME}")
parser.add_argument("--out", default=os.path.join(os.environ.get("TOOLKIT_EXAMPLES_OUT", "examples_out"), NAME))
parser.add_argument("--smoke", action="store_true", help="tiny settings (a few seconds)")
args, _ = parser.parse_known_args()
smoke = args.smoke or os.environ.get("TOOLKIT_EXAMPLES_SMOKE") == "1"
out = Path(args.out)
out.mkdir(parents=True, exist_ok=True)

# The true camera: 640 x 480 (320 x 240 in smoke mode, K scaled exactly: pixel centres at +0.5).
scale = 0.5 if smoke else 1.0
width, height = int(640 * scale), int(480 * scale)
K_true = DEFAULT_K.copy()
K_true[:2] *= scale
dist_true = DEFAULT_DIST.copy()

# %%
# Calibration from a tag board
# ----------------------------
calib = make_calibration_set(4 if smoke else 12, width=width, height=height, K=K_true, dist=dist_true, seed=0)
calib_files = write_images(out / "calibration_photos", calib["images"])
board = grid_board(5, 4, 0.04, 0.012)
camera = calibrate_photos(calib_files, board=board)
K = np.array(camera["K"])
print(f"calibration from {len(camera['photos'])} photos: RMS {camera['rms_px']:.3f} px")
for name, est, true in (("fx", K[0, 0], K_true[0, 0]), ("fy", K[1, 1], K_true[1, 1]),
                        ("cx", K[0, 2], K_true[0, 2]), ("cy", K[1, 2], K_true[1, 2])):
    print(f"  {name}: {est:8.2f} (true {true:8.2f}, error {est - true:+.2f} px)")
print(f"  dist: {np.round(camera['dist'], 4).tolist()} (true {dist_true.tolist()})")

fig, axes = plt.subplots(1, 3, figsize=(10, 2.8))
for ax, im in zip(axes, calib["images"]):
    ax.imshow(im)
    ax.axis("off")
fig.suptitle(f"calibration photos (K error: fx {K[0, 0] - K_true[0, 0]:+.2f} px, fy {K[1, 1] - K_true[1, 1]:+.2f} px)")
fig.tight_layout()
fig.savefig(out / "calibration_photos.png", dpi=100)

# %%
# Poses from a single tag
# -----------------------
# The object capture is packaged with the *calibrated* camera, as it would be for real photos.
cap = make_object_capture(5 if smoke else 24, width=width, height=height, K=K_true, dist=dist_true, seed=0)
cap_files = write_images(out / "capture_photos", cap["images"])
data, report = capture_dataset(cap_files, camera, tag_size=cap["tag_size"], tag_id=cap["tag_id"],
                               width=64 if smoke else 200, n_test=4 if smoke else 60,
                               center=(0.06, 0.0, 0.03), min_frames=5 if smoke else 20)
save_report(out / "capture_report.json", report)
index = {os.path.basename(f): i for i, f in enumerate(cap_files)}
rot_err, pos_err, true_pos, est_pos = [], [], [], []
for fr in report["frames"]:
    i = index[os.path.basename(fr["file"])]
    c2w = np.array(fr["c2w_opencv"])
    rot_err.append(float(rotation_error_deg(c2w[:3, :3], cap["c2w"][i][:3, :3])))
    pos_err.append(1000.0 * float(np.linalg.norm(c2w[:3, 3] - cap["c2w"][i][:3, 3])))
    true_pos.append(cap["c2w"][i][:3, 3])
    est_pos.append(c2w[:3, 3])
print(f"poses of {report['n_frames']} / {report['n_photos']} photos: rotation error median "
      f"{np.median(rot_err):.3f} deg (max {max(rot_err):.3f}), position error median {np.median(pos_err):.2f} mm "
      f"(max {max(pos_err):.2f}); tag reprojection RMS mean {report['reprojection_error_px']['mean']} px")
print("coverage:", json.dumps(report["coverage"]))
print("near/far:", round(report["near"], 3), round(report["far"], 3))
print("warnings:", report["warnings"] or "none")

fig, axes = plt.subplots(1, 4, figsize=(12, 2.6))
for ax, im in zip(axes, cap["images"]):
    ax.imshow(im)
    ax.axis("off")
fig.suptitle("object capture photos (tag 0 beside the object)")
fig.tight_layout()
fig.savefig(out / "capture_photos.png", dpi=100)

fig, axes = plt.subplots(1, 2, figsize=(9, 3.2))
axes[0].bar(range(len(rot_err)), rot_err)
axes[0].set_ylabel("rotation error (deg)")
axes[1].bar(range(len(pos_err)), pos_err, color="C1")
axes[1].set_ylabel("position error (mm)")
for ax in axes:
    ax.set_xlabel("frame")
    ax.grid(alpha=0.3, axis="y")
fig.suptitle("recovered poses against the ground truth")
fig.tight_layout()
fig.savefig(out / "pose_errors.png", dpi=100)

true_pos, est_pos = np.array(true_pos), np.array(est_pos)
fig = plt.figure(figsize=(5, 4.5))
ax = fig.add_subplot(projection="3d")
ax.scatter(*true_pos.T, s=40, facecolors="none", edgecolors="k", label="true")
ax.scatter(*est_pos.T, s=10, color="C3", label="recovered")
ax.scatter([0], [0], [0], marker="s", color="C0", label="tag (world origin)")
ax.set_xlabel("x (m)")
ax.set_ylabel("y (m)")
ax.set_zlabel("z (m)")
ax.legend(fontsize=8)
fig.tight_layout()
fig.savefig(out / "camera_positions.png", dpi=100)
print(f"wrote {out}")
