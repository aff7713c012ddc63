"""How well subsets of capture_mouse's calibration photos pin the focal length, and whether the
calibration's warnings (``toolkit.calibration.uncertainty``) tell the bad fits from the good ones.

The photos are detected once; then the whole folder (46 photos, the reference), its first 10 and
first 20 photos (as shot) and ``--seeds`` seeded draws of 10 and of 20 (``random.Random(seed)``
over the sorted names) are each calibrated as ``toolkit calibrate`` does
(``calibrate_records``). For each: fx, fy, cx, cy, the standard deviations OpenCV reports, the
focal length's relative std, the principal point's offset from the frame's centre, the error of
fx against the 46-photo fit and against the focal length the EXIF implies (35 mm equivalent), and
the warnings the calibration gave. A fit is called bad when its fx is more than ``--bad`` (a
fraction) from the 46-photo fit's.

Writes ``<out>/calibration_uncertainty.csv`` and ``<out>/calibration_uncertainty.md``.

Usage (from the repository root)::

    OMP_NUM_THREADS=1 PYTHONPATH=$PWD python benchmarks/calibration_uncertainty.py \\
        --data ../shared/data/capture_mouse/calibration --out benchmarks/results
"""

from __future__ import annotations

import argparse
import csv
import os
import platform
import random
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

COLUMNS = ["subset", "photos", "target", "model", "fx", "fy", "cx", "cy", "fx_std", "fy_std", "focal_rel_std_pct",
           "centre_offset_pct", "max_tilt_deg", "fx_err_vs_all_pct", "fx_err_vs_exif_pct", "err_over_std", "bad", "warned",
           "warnings", "seconds"]


def exif_focal_px(path, width, height):
    """The focal length in pixels the EXIF's 35 mm-equivalent focal implies (None without one)."""
    from PIL import Image

    with Image.open(path) as im:
        f35 = im.getexif().get_ifd(0x8769).get(0xA405)
    return float(f35) / 43.27 * (width ** 2 + height ** 2) ** 0.5 if f35 else None


def subsets(n_photos: int, seeds: int):
    """``(name, indices)``: all, the first 10 and 20, and seeded draws of 10 and 20."""
    yield "all", list(range(n_photos))
    for n in (10, 20):
        yield f"first {n}", list(range(n))
        for seed in range(1, seeds + 1):
            yield f"{n}, seed {seed}", sorted(random.Random(seed).sample(range(n_photos), n))


def row(name, cam, seconds, fx_all, fx_exif, bad_frac):
    """One CSV row of a calibration."""
    from toolkit.calibration.uncertainty import MAX_CENTRE_OFFSET, MAX_FOCAL_STD, MIN_TILT_DEG

    K, std = cam["K"], cam["K_std"]
    fx = K[0][0]
    err = (fx - fx_all) / fx_all
    ours = [w for w in cam["warnings"] if "cannot pin the focal" in w or w.startswith("the principal point (")]
    warned = []
    if cam["focal_rel_std"] is None or cam["focal_rel_std"] > MAX_FOCAL_STD:
        warned.append("std")
    if cam["principal_point_offset"] > MAX_CENTRE_OFFSET:
        warned.append("centre")
    if cam["max_tilt_deg"] < MIN_TILT_DEG:
        warned.append("tilt")
    return {"subset": name, "photos": len(cam["photos"]), "target": cam["target"], "model": cam["distortion_model"],
            "fx": round(fx, 1), "fy": round(K[1][1], 1), "cx": round(K[0][2], 1), "cy": round(K[1][2], 1),
            "fx_std": round(std["fx"], 1), "fy_std": round(std["fy"], 1),
            "focal_rel_std_pct": round(100 * (cam["focal_rel_std"] or float("nan")), 2),
            "centre_offset_pct": round(100 * cam["principal_point_offset"], 1), "max_tilt_deg": cam["max_tilt_deg"],
            "fx_err_vs_all_pct": round(100 * err, 1),
            "fx_err_vs_exif_pct": round(100 * (fx - fx_exif) / fx_exif, 1) if fx_exif else "",
            "err_over_std": round(abs(fx - fx_all) / std["fx"], 1) if std["fx"] > 0 else "",
            "bad": abs(err) > bad_frac, "warned": "+".join(warned) or "no", "warnings": " | ".join(ours),
            "seconds": round(seconds, 1)}


def write_markdown(path, rows, args, detect_s, fx_exif, machine):
    """The table, the bars and which fits they flag."""
    from toolkit.calibration.uncertainty import MAX_CENTRE_OFFSET, MAX_FOCAL_STD, MIN_TILT_DEG

    bad = [r for r in rows if r["bad"]]
    good = [r for r in rows if not r["bad"]]
    missed = [r["subset"] for r in bad if r["warned"] == "no"]
    flagged_good = [r["subset"] for r in good if r["warned"] != "no"]
    cols = COLUMNS[:-2]
    lines = [
        "# Calibration uncertainty on capture_mouse subsets", "",
        f"`benchmarks/calibration_uncertainty.py` on {machine}. Reproduce:", "",
        "```bash",
        f"OMP_NUM_THREADS=1 PYTHONPATH=$PWD python benchmarks/calibration_uncertainty.py --data {args.data} "
        f"--out {args.out} --seeds {args.seeds}",
        "```", "",
        f"Detection of all photos once: {detect_s:.1f} s. EXIF focal (35 mm equivalent): "
        f"{fx_exif:.1f} px." if fx_exif else f"Detection of all photos once: {detect_s:.1f} s. No EXIF focal.", "",
        f"Bars: relative std of the focal length above {100 * MAX_FOCAL_STD:g} % (`MAX_FOCAL_STD`), principal "
        f"point farther than {100 * MAX_CENTRE_OFFSET:g} % of the frame's side from its centre "
        f"(`MAX_CENTRE_OFFSET`), every view within {MIN_TILT_DEG:g} degrees of face-on (`MIN_TILT_DEG`). A fit is bad when fx is more than {100 * args.bad:g} % from the "
        f"{rows[0]['photos']}-photo fit's.", "",
        "| " + " | ".join(cols) + " |", "|" + "---|" * len(cols),
        *("| " + " | ".join(str(r[c]) for c in cols) + " |" for r in rows), "",
        f"Bad fits: {len(bad)} of {len(rows)}; bad fits without a warning: {', '.join(missed) or 'none'}; "
        f"good fits with a warning: {', '.join(flagged_good) or 'none'}.", "",
        "Reading: the reprojection RMS is no guide (every subset fits its photos to a fraction of a pixel). "
        "Where the sheet's layout cannot be inferred from the subset (target per-tag), each 6 cm tag is a "
        "4-point target of its own and the focal length trades against each tag's distance: the std of fx "
        "grows to several per cent, or, when the fit settles in a wrong minimum, the std stays small while "
        "the principal point drifts far from the frame's centre. The two bars are relative (a fraction of "
        "fx, a fraction of the frame's side), so they hold for any resolution or lens; the good fits "
        "flagged are subsets whose fx landed near the truth by chance while their std says the photos did "
        "not determine it. The tilt bar does not fire here (every subset has tilted views); it covers the "
        "face-on case where OpenCV's std is no measure (tests/calibration/test_calibration_uncertainty.py).", "",
        "The warnings named above (the distortion's folding warning, which most subsets also get, left out):", "",
        *(f"* {r['subset']}: {r['warnings']}" for r in rows if r["warnings"]), "",
    ]
    Path(path).write_text("\n".join(lines))


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--data", default=str(ROOT.parent / "shared" / "data" / "capture_mouse" / "calibration"))
    p.add_argument("--out", default=str(ROOT / "benchmarks" / "results"))
    p.add_argument("--tag-size", type=float, default=0.06)
    p.add_argument("--seeds", type=int, default=5)
    p.add_argument("--bad", type=float, default=0.05, help="fx error (fraction of the all-photo fit's) called bad")
    args = p.parse_args(argv)
    from toolkit.calibration.calibrate import calibrate_records
    from toolkit.calibration.photos import detect_in_photos, list_images

    if not os.path.isdir(args.data):
        print(f"error: {args.data} not found", file=sys.stderr)
        return 2
    paths = list_images(args.data)
    t0 = time.perf_counter()
    records, skipped = detect_in_photos(paths)
    detect_s = time.perf_counter() - t0
    rows, fx_all, fx_exif = [], None, None
    for name, idx in subsets(len(records), args.seeds):
        t0 = time.perf_counter()
        cam = calibrate_records([records[i] for i in idx], [], len(idx), tag_size=args.tag_size)
        seconds = time.perf_counter() - t0
        if fx_all is None:
            fx_all = cam["K"][0][0]
            fx_exif = exif_focal_px(paths[0], *cam["image_size"])
        rows.append(row(name, cam, seconds, fx_all, fx_exif, args.bad))
        print(", ".join(f"{k}={v}" for k, v in rows[-1].items() if k != "warnings"), flush=True)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    with open(out / "calibration_uncertainty.csv", "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=COLUMNS)
        w.writeheader()
        w.writerows(rows)
    machine = f"{platform.machine()}, {os.cpu_count()} cores, OMP_NUM_THREADS={os.environ.get('OMP_NUM_THREADS', 'unset')}"
    write_markdown(out / "calibration_uncertainty.md", rows, args, detect_s, fx_exif, machine)
    print(f"-> {out / 'calibration_uncertainty.md'}, {out / 'calibration_uncertainty.csv'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
