"""How well a capture's photos agree with one another on the floor, with no model: a bound on what a NeRF can fit.

Every pair of training photos is compared on the floor they both see: photo ``j`` is warped into
photo ``i`` through the plane ``z = 0`` (the tag's plane, the floor a capture stands on) with the
packaged poses and K, and the two are compared on the pixels whose ray meets the floor within
``--max-distance`` of the camera, outside the scene box's footprint (the object and the page are
not on the floor), and inside photo ``j``. What differs there is pose error, the floor's departure
from the plane, view-dependent light (sheen), and exposure: no static model of a flat floor can fit
the photos better than they agree with one another. PSNR (plain, and after a Gaussian blur of both
photos, sigma 2 and 8 pixels; at sigma 8 also after the best per-channel gain of photo j, with the
mean ``|log gain|``: how much of the disagreement is brightness) is reported by the distance
between the two cameras.

Writes ``<out>/<tag>.md``.

Usage (from the repository root)::

    PYTHONPATH=$PWD python benchmarks/capture_photo_consistency.py mouse_200.npz --tag capture_mouse_photo_consistency
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]

BLURS = (0, 2, 8)
BINS_CM = (0, 3, 6, 10, 15, 25, 1000)


def pair_agreement(images, c2ws, K, aabb, max_distance: float = 1.0, margin: float = 0.02, min_overlap: float = 0.05):
    """``[(i, j, camera distance, overlap fraction, {sigma: PSNR})]`` for every ordered pair of photos sharing floor."""
    import cv2

    N, H, W, _ = images.shape
    u, v = np.meshgrid(np.arange(W) + 0.5, np.arange(H) + 0.5)
    pix = np.stack([u, v, np.ones_like(u)], -1).reshape(-1, 3)
    Kinv = np.linalg.inv(K)
    blurred = {s: [im if s == 0 else cv2.GaussianBlur(im, (0, 0), s) for im in images] for s in BLURS}
    out = []
    for i in range(N):
        dirs = (c2ws[i, :3, :3] @ (Kinv @ pix.T)).T
        o = c2ws[i, :3, 3]
        t = -o[2] / np.where(np.abs(dirs[:, 2]) > 1e-9, dirs[:, 2], -1e-9)
        X = o + t[:, None] * dirs
        floor = (dirs[:, 2] < 0) & (t > 0) & (t * np.linalg.norm(dirs, axis=1) < max_distance)
        floor &= ~((X[:, 0] > aabb[0] - margin) & (X[:, 0] < aabb[3] + margin) &
                   (X[:, 1] > aabb[1] - margin) & (X[:, 1] < aabb[4] + margin))
        for j in range(N):
            if j == i:
                continue
            w2c = np.linalg.inv(c2ws[j])
            q = (K @ ((w2c[:3, :3] @ X.T).T + w2c[:3, 3]).T).T
            z = np.where(np.abs(q[:, 2]) > 1e-9, q[:, 2], 1e-9)
            qu, qv = q[:, 0] / z, q[:, 1] / z
            ok = (floor & (q[:, 2] > 0) & (qu > 4) & (qu < W - 4) & (qv > 4) & (qv < H - 4)).reshape(H, W)
            if ok.mean() < min_overlap:
                continue
            mx, my = (qu - 0.5).reshape(H, W).astype(np.float32), (qv - 0.5).reshape(H, W).astype(np.float32)
            psnr = {}
            for s in BLURS:
                a, b = blurred[s][i][ok], cv2.remap(blurred[s][j], mx, my, cv2.INTER_LINEAR)[ok]
                psnr[s] = float(-10 * np.log10(max(float(((a - b) ** 2).mean()), 1e-12)))
                if s == BLURS[-1]:  # the best per-channel gain: how much is brightness (exposure, sheen)
                    gain = (a * b).sum(0) / np.maximum((b * b).sum(0), 1e-12)
                    psnr["gain"] = float(-10 * np.log10(max(float(((a - b * gain) ** 2).mean()), 1e-12)))
                    psnr["log_gain"] = float(np.abs(np.log(np.maximum(gain, 1e-6))).mean())
            out.append((i, j, float(np.linalg.norm(c2ws[i, :3, 3] - c2ws[j, :3, 3])), float(ok.mean()), psnr))
    return out


def main(argv=None) -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("data", help="a capture's .npz (toolkit capture: images_train, c2ws_train, K, aabb)")
    p.add_argument("--max-distance", type=float, default=1.0, help="floor points at most this far from the camera (world units)")
    p.add_argument("--out", default=str(ROOT / "benchmarks" / "results"))
    p.add_argument("--tag", default="capture_photo_consistency")
    args = p.parse_args(argv)
    d = np.load(args.data)
    images = d["images_train"].astype(np.float32) / 255.0
    pairs = pair_agreement(images, d["c2ws_train"].astype(np.float64), d["K"].astype(np.float64), d["aabb"], args.max_distance)
    lines = [f"# Photo-to-photo agreement on the floor: `{args.data}`", "",
             f"`PYTHONPATH=$PWD python benchmarks/capture_photo_consistency.py {' '.join(argv or sys.argv[1:])}`", "",
             f"{len(images)} training photos; each ordered pair that shares floor (at least 5 % of the frame, within "
             f"{args.max_distance:g} of the camera, outside the box's footprint), photo j warped into photo i through "
             "z = 0. PSNR in dB, mean over the pairs of each camera distance.", "",
             "| cameras apart | pairs | floor share | " + " | ".join(f"sigma {s}" for s in BLURS)
             + f" | sigma {BLURS[-1]}, gain | mean abs log gain |",
             "|---|---:|---:|" + "---:|" * (len(BLURS) + 2)]
    keys = (*BLURS, "gain")
    for lo, hi in zip(BINS_CM[:-1], BINS_CM[1:]):
        sel = [q for q in pairs if lo <= 100 * q[2] < hi]
        if sel:
            label = f"{lo}-{hi} cm" if hi < 1000 else f">= {lo} cm"
            lines.append(f"| {label} | {len(sel)} | {np.mean([q[3] for q in sel]):.2f} | "
                         + " | ".join(f"{np.mean([q[4][k] for q in sel]):.2f}" for k in keys)
                         + f" | {np.mean([q[4]['log_gain'] for q in sel]):.3f} |")
    nearest = {}
    for q in pairs:
        if q[0] not in nearest or q[2] < nearest[q[0]][2]:
            nearest[q[0]] = q
    sel = list(nearest.values())
    lines.append(f"| each photo's nearest | {len(sel)} | {np.mean([q[3] for q in sel]):.2f} | "
                 + " | ".join(f"{np.mean([q[4][k] for q in sel]):.2f}" for k in keys)
                 + f" | {np.mean([q[4]['log_gain'] for q in sel]):.3f} |")
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    (out / f"{args.tag}.md").write_text("\n".join(lines) + "\n")
    print("\n".join(lines))


if __name__ == "__main__":
    main()
