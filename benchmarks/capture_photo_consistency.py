"""How well a capture's photos agree with one another on the floor, with no model: a bound on what a NeRF can fit.

Every pair of training photos is compared on the floor they both see: photo ``j`` is warped into
photo ``i`` through the plane ``z = 0`` (the tag's plane, the floor a capture stands on) with the
packaged poses and K, and the two are compared on the pixels whose ray meets the floor within
``--max-distance`` of the camera, outside the scene box's footprint (the object and the page are
not on the floor), and inside photo ``j``. What differs there is pose error, the floor's departure
from the plane, view-dependent light (sheen), and exposure: no static model of a flat floor can fit
the photos better than they agree with one another. PSNR (plain, and after a Gaussian blur of both
photos, sigma 2 and 8 pixels; at sigma 8 also after photo j's per-channel gain, the median ratio
of the two, with the mean ``|log gain|``: how much of the disagreement is brightness) is reported
by the distance between the two cameras.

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
    images = d["images_train"]
    rows = floor_agreement(images, d["c2ws_train"], d["K"], d["aabb"], blurs=BLURS, max_distance=args.max_distance, margin=0.02)
    lines = [f"# Photo-to-photo agreement on the floor: `{args.data}`", "",
             f"`PYTHONPATH=$PWD python benchmarks/capture_photo_consistency.py {' '.join(argv or sys.argv[1:])}`", "",
             f"{len(images)} training photos; each ordered pair that shares floor (at least 5 % of the frame, within "
             f"{args.max_distance:g} of the camera, outside the box's footprint), photo j warped into photo i through "
             "z = 0. PSNR in dB, mean over the pairs of each camera distance.", "",
             "| cameras apart | pairs | floor share | " + " | ".join(f"sigma {s}" for s in BLURS)
             + f" | sigma {BLURS[-1]}, gain | mean abs log gain |",
             "|---|---:|---:|" + "---:|" * (len(BLURS) + 2)]

    def row(label, sel):
        psnrs = [f"{np.mean([r['psnr'][s] for r in sel]):.2f}" for s in BLURS]
        return (f"| {label} | {len(sel)} | {np.mean([r['overlap'] for r in sel]):.2f} | " + " | ".join(psnrs)
                + f" | {np.mean([r['gain_psnr'] for r in sel]):.2f} | {np.nanmean([r['log_gain'] for r in sel]):.3f} |")

    for lo, hi in zip(BINS_CM[:-1], BINS_CM[1:]):
        sel = [r for r in rows if lo <= 100 * r["distance"] < hi]
        if sel:
            lines.append(row(f"{lo}-{hi} cm" if hi < 1000 else f">= {lo} cm", sel))
    nearest = {}
    for r in rows:
        if r["i"] not in nearest or r["distance"] < nearest[r["i"]]["distance"]:
            nearest[r["i"]] = r
    lines.append(row("each photo's nearest", list(nearest.values())))
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    (out / f"{args.tag}.md").write_text("\n".join(lines) + "\n")
    print("\n".join(lines))


if __name__ == "__main__":
    main()
