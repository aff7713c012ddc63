"""How well a capture's photos agree with one another on the floor, with no model: a bound on what a NeRF can fit.

Every pair of training photos is compared on the floor they both see: photo ``j`` is warped into
photo ``i`` through the plane ``z = 0`` (the tag's plane, the floor a capture stands on) with the
packaged poses and K, and the two are compared on the pixels whose ray meets the floor within
``--max-distance`` of the camera, outside the scene box's footprint (the object and the page are
not on the floor), and inside photo ``j``. What differs there is pose error, the floor's departure
from the plane, view-dependent light (sheen), and exposure: no static model of a flat floor can fit
the photos better than they agree with one another. PSNR (plain, and after a Gaussian blur of both
photos, sigma 2 and 8 pixels; at sigma 8 also after photo j's per-channel gain (the median ratio of the two) of photo j, with the
mean ``|log gain|``: how much of the disagreement is brightness) is reported by the distance
between the two cameras.

Writes ``<out>/<tag>.md``. The comparison is :func:`toolkit.calibration.consistency.floor_agreement`
(``toolkit capture`` reports each photo against its nearest neighbour with it).

Usage (from the repository root)::

    PYTHONPATH=$PWD python benchmarks/capture_photo_consistency.py mouse_200.npz --tag capture_mouse_photo_consistency
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from toolkit.calibration.consistency import floor_agreement  # noqa: E402

BLURS = (0, 2, 8)
BINS_CM = (0, 3, 6, 10, 15, 25, 1000)


def main(argv=None) -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("data", help="a capture's .npz (toolkit capture: images_train, c2ws_train, K, aabb)")
    p.add_argument("--max-distance", type=float, default=1.0, help="floor points at most this far from the camera (world units)")
    p.add_argument("--out", default=str(ROOT / "benchmarks" / "results"))
    p.add_argument("--tag", default="capture_photo_consistency")
    args = p.parse_args(argv)
    d = np.load(args.data)
    images = d["images_train"].astype(np.float32) / 255.0
    rows = floor_agreement(images, d["c2ws_train"], d["K"], d["aabb"], blurs=BLURS, max_distance=args.max_distance, margin=0.02)
    pairs = [(r["i"], r["j"], r["distance"], r["overlap"], {**r["psnr"], "gain": r["gain_psnr"], "log_gain": r["log_gain"]})
             for r in rows]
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
                         + f" | {np.nanmean([q[4]['log_gain'] for q in sel]):.3f} |")
    nearest = {}
    for q in pairs:
        if q[0] not in nearest or q[2] < nearest[q[0]][2]:
            nearest[q[0]] = q
    sel = list(nearest.values())
    lines.append(f"| each photo's nearest | {len(sel)} | {np.mean([q[3] for q in sel]):.2f} | "
                 + " | ".join(f"{np.mean([q[4][k] for q in sel]):.2f}" for k in keys)
                 + f" | {np.nanmean([q[4]['log_gain'] for q in sel]):.3f} |")
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    (out / f"{args.tag}.md").write_text("\n".join(lines) + "\n")
    print("\n".join(lines))


if __name__ == "__main__":
    main()
