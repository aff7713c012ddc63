"""The capture path on the real capture_mouse photos (iPhone 13 Pro, 1512 x 2016 upright): calibrate
from the whole calibration/ folder (46 photos of a sheet of six 6 cm DICT_4X4_50 tags), then package
object/ (54 photos of a mouse beside a 10 cm tag 0) at width 200.

Prints and writes ``<out>/capture_mouse_calibration.md`` and ``.json``: each candidate distortion
model's training RMS, 5-fold held-out error over the photos, intrinsics and whether it is one-to-one
over the frame; the chosen model and why; the frames posed out of 54 and every skip's reason; the
scene box and near/far; timings (``time.perf_counter``, one thread); and the focal length the photos'
EXIF implies (35 mm equivalent), as an independent check.

Usage (from the repository root)::

    OMP_NUM_THREADS=1 PYTHONPATH=$PWD python benchmarks/capture_mouse_calibration.py \\
        --data ../shared/data/capture_mouse --out benchmarks/results --work-dir /tmp/capture_mouse_bench
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))


def _exif_focal_px(path, width, height):
    from PIL import Image

    with Image.open(path) as im:
        ex = im.getexif().get_ifd(0x8769)
    f35 = ex.get(0xA405)
    return None if not f35 else round(float(f35) / 43.27 * (width ** 2 + height ** 2) ** 0.5, 1), f35


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--data", default=str(ROOT.parent / "shared" / "data" / "capture_mouse"))
    p.add_argument("--out", default=str(ROOT / "benchmarks" / "results"))
    p.add_argument("--work-dir", default="/tmp/capture_mouse_bench")
    p.add_argument("--width", type=int, default=200)
    args = p.parse_args(argv)
    import torch

    torch.set_num_threads(1)
    from toolkit.calibration import calibrate_photos, capture_dataset, list_images, save_camera, save_dataset, \
        save_report

    data = Path(args.data)
    if not (data / "calibration").is_dir():
        print(f"error: {data}/calibration not found", file=sys.stderr)
        return 2
    work = Path(args.work_dir)
    work.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    cam = calibrate_photos(str(data / "calibration"), tag_size=0.06)
    t_cal = time.perf_counter() - t0
    save_camera(work / "camera.json", cam)
    t0 = time.perf_counter()
    ds, rep = capture_dataset(str(data / "object"), cam, tag_size=0.1, tag_id=0, width=args.width)
    t_cap = time.perf_counter() - t0
    save_dataset(work / "data.npz", ds)
    save_report(work / "data.report.json", rep)
    first = list_images(str(data / "calibration"))[0]
    exif = _exif_focal_px(first, *cam["image_size"])
    sel = cam.get("model_selection") or {}
    result = {
        "machine": f"{platform.machine()}, {os.cpu_count()} cores, one thread, torch {torch.__version__}",
        "calibration": {
            "photos": len(cam["photos"]), "skipped": cam["skipped"], "target": cam["target"],
            "layout_refined": cam.get("layout_refined"), "warnings": cam["warnings"],
            "candidates": sel.get("candidates"), "chosen": cam["distortion_model"], "reason": sel.get("reason"),
            "K": cam["K"], "dist": cam["dist"], "rms_px": cam["rms_px"], "valid_radius_px": cam["valid_radius_px"],
            "frame_radius_px": cam["frame_radius_px"], "covers_frame": cam["covers_frame"],
            "exif_focal_px": exif[0] if exif else None, "exif_f35_mm": exif[1] if exif else None,
            "seconds": round(t_cal, 2),
        },
        "capture": {
            "photos": rep["n_photos"], "posed": rep["n_frames"], "skipped": rep["skipped"],
            "image_size": rep["image_size"], "K": rep["K"], "scene_box": rep["scene_box"], "near": rep["near"],
            "far": rep["far"], "reprojection_error_px": rep["reprojection_error_px"],
            "max_error_rule": rep["max_error_rule"], "warnings": rep["warnings"], "coverage": rep["coverage"],
            "timing_s_per_photo": rep["timing_s_per_photo"], "seconds": round(t_cap, 2),
        },
    }
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    (out / "capture_mouse_calibration.json").write_text(json.dumps(result, indent=2))
    lines = ["# capture_mouse: calibration and capture", "",
             f"`benchmarks/capture_mouse_calibration.py` on {result['machine']}.", "",
             f"## Calibration ({len(cam['photos'])} photos, {t_cal:.1f} s, target {cam['target']}, "
             f"layout re-measured: {cam.get('layout_refined')})", ""]
    lines += [f"* warning: {w}" for w in cam["warnings"]] + [""]
    if sel:
        lines += ["| model | RMS px | held-out px (5-fold) | fx | fy | cx | cy | dist | one-to-one over the frame |",
                  "|---|---|---|---|---|---|---|---|---|"]
        for c in sel["candidates"]:
            K = c["K"]
            lines.append(f"| {c['model']} | {c['rms_px']:.3f} | {c['held_out_px']:.3f} | {K[0][0]:.1f} | {K[1][1]:.1f} "
                         f"| {K[0][2]:.1f} | {K[1][2]:.1f} | {', '.join(f'{v:.4g}' for v in c['dist'])} | "
                         f"{'yes' if c['covers_frame'] else 'no: folds %.0f px from the principal point' % c['valid_radius_px']} |")
        lines += ["", f"Chosen: {sel['reason']}.", ""]
    K = cam["K"]
    lines += [f"Result: fx {K[0][0]:.1f}, fy {K[1][1]:.1f}, cx {K[0][2]:.1f}, cy {K[1][2]:.1f}, dist "
              f"{[round(v, 4) for v in cam['dist']]}, RMS {cam['rms_px']:.3f} px; "
              f"EXIF focal (35 mm equivalent {exif[1] if exif else '?'} mm): {exif[0] if exif else '?'} px.", "",
              f"## Capture ({rep['n_frames']} of {rep['n_photos']} photos posed, {t_cap:.1f} s)", "",
              f"Reprojection bar: max({rep['max_error_rule']['floor_px']} px, "
              f"{rep['max_error_rule']['fraction_of_tag_side']} x tag side); tag reprojection RMS mean "
              f"{rep['reprojection_error_px']['mean']} px, max {rep['reprojection_error_px']['max']} px.", ""]
    lines += [f"* skipped {s['file']}: {s['reason']}" for s in rep["skipped"]] + [""]
    b = rep["scene_box"]
    lines += [f"Scene box `aabb` [{', '.join(f'{v:.3f}' for v in b['aabb'])}] m, near {rep['near']:.3f}, "
              f"far {rep['far']:.3f}: {b['method']}.", ""]
    lines += [f"* warning: {w}" for w in rep["warnings"]] + [""]
    lines += [f"Timing per photo: {rep['timing_s_per_photo']}", ""]
    text = "\n".join(lines)
    (out / "capture_mouse_calibration.md").write_text(text)
    print(text)
    return 0


if __name__ == "__main__":
    sys.exit(main())
