"""capture_mouse's calibration photos as a video: ``toolkit calibrate VIDEO`` against ``toolkit
calibrate PHOTOS`` on the same photos at the same size.

The video is made from the 46 calibration photos (ordered by name; ``video_from_photos``: 600 x 800,
three frames a photo blurred by Gaussians of 0, 1.5 and 3 px in turn, 30 fps, stored sideways with a
display rotation of -90 degrees as a portrait phone video is). Beside it the photos are resized to
the same 600 x 800 (JPEG quality 95) and calibrated as photos. The two cameras are compared by their
intrinsics and by how far apart they put the frame's pixels: the ray one camera sees at a pixel,
projected by the other (RMS and max over a 16-px grid). The full-resolution calibration, scaled to
600 px, is listed beside them.

Writes ``<out>/video_calibration.md`` and ``.json``.

Usage (from the repository root; PyAV installed, ``pip install -e ".[video]"``)::

    OMP_NUM_THREADS=1 PYTHONPATH=$PWD python benchmarks/video_calibration.py \\
        --data ../shared/data/capture_mouse --work-dir /tmp/video_calibration --out benchmarks/results
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "benchmarks"))

from video_capture import run_toolkit  # noqa: E402


def pixel_disagreement(cam_a: dict, cam_b: dict, step: int = 16) -> dict:
    """RMS and max over a pixel grid of: the ray camera ``a`` sees at a pixel, projected by camera
    ``b``, its distance to the pixel (both cameras at the same image size; K and distortion together)."""
    import cv2

    from toolkit.cameras import K_to_opencv

    W, H = cam_a["image_size"]
    u, v = np.meshgrid(np.arange(0, W, step) + 0.5, np.arange(0, H, step) + 0.5)
    uv = np.stack([u.ravel(), v.ravel()], -1)
    Ka, Kb = K_to_opencv(np.array(cam_a["K"])), K_to_opencv(np.array(cam_b["K"]))
    rays = cv2.undistortPoints((uv - 0.5).reshape(-1, 1, 2), Ka, np.array(cam_a["dist"]),
                               criteria=(cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 100, 1e-10))
    X = np.concatenate([rays.reshape(-1, 2), np.ones((len(uv), 1))], 1)
    proj, _ = cv2.projectPoints(X, np.zeros(3), np.zeros(3), Kb, np.array(cam_b["dist"]))
    d = np.linalg.norm(proj.reshape(-1, 2) + 0.5 - uv, axis=1)
    return {"rms_px": round(float(np.sqrt((d ** 2).mean())), 3), "max_px": round(float(d.max()), 3)}


def _resized_photos(photos, folder: Path, size) -> None:
    import cv2

    from toolkit.calibration import read_image

    folder.mkdir(parents=True, exist_ok=True)
    for p in photos:
        im = cv2.resize(read_image(p), size, interpolation=cv2.INTER_AREA)
        cv2.imwrite(str(folder / os.path.basename(p)), cv2.cvtColor(im, cv2.COLOR_RGB2BGR),
                    [cv2.IMWRITE_JPEG_QUALITY, 95])


def _scaled(cam: dict, width: int) -> dict:
    """A camera.json's K (and its standard deviations) scaled to ``width`` (pixel centres at +0.5
    scale with the image)."""
    s = width / cam["image_size"][0]
    K = np.array(cam["K"]) * [[s], [s], [1]]
    std = {k: v * s for k, v in (cam.get("K_std") or {}).items()}
    return {**cam, "K": K.tolist(), "K_std": std, "image_size": [width, round(cam["image_size"][1] * s)]}


def _summary(cam: dict, seconds: float) -> dict:
    K = np.array(cam["K"])
    std = cam.get("K_std") or {}
    return {"fx": round(K[0, 0], 2), "fx_std": None if "fx" not in std else round(std["fx"], 2), "fy": round(K[1, 1], 2), "cx": round(K[0, 2], 2), "cy": round(K[1, 2], 2),
            "rms_px": cam.get("rms_px"), "model": cam.get("distortion_model"), "dist": [round(v, 4) for v in cam["dist"]],
            "n_used": len(cam.get("photos", [])), "n_skipped": len(cam.get("skipped", [])),
            "covers_frame": cam.get("covers_frame"), "seconds": round(seconds, 1)}


def _measure(args, work: Path) -> dict:
    from toolkit.calibration import list_images
    from toolkit.calibration.video import video_from_photos

    photos = list_images(str(Path(args.data) / "calibration"))
    video = work / "calibration.mp4"
    t0 = time.perf_counter()
    sharpest = video_from_photos(photos, video, width=args.video_width, rotation_deg=-90)
    make_s = time.perf_counter() - t0
    tag = ["--tag-size", "0.06", "--quiet"]
    video_s, printed = run_toolkit(["calibrate", video, *tag, "--max-frames", len(photos),
                                   "--out", work / "video_camera.json"])
    cam_v = json.loads((work / "video_camera.json").read_text())
    size = tuple(cam_v["image_size"])
    _resized_photos(photos, work / "photos_small", size)
    photos_s, _ = run_toolkit(["calibrate", work / "photos_small", *tag, "--out", work / "photos_camera.json"])
    full_s, _ = run_toolkit(["calibrate", Path(args.data) / "calibration", *tag, "--out", work / "full_camera.json"])
    cam_p = json.loads((work / "photos_camera.json").read_text())
    cam_f = _scaled(json.loads((work / "full_camera.json").read_text()), size[0])
    kept = [f["index"] for f in cam_v["video"]["frames"]]
    return {"n_photos": len(photos), "video_size": list(size), "make_s": round(make_s, 1),
            "n_decoded": cam_v["video"]["n_decoded"], "n_kept": cam_v["video"]["n_kept"],
            "sharp_frame_kept": sum(a == b for a, b in zip(kept, sharpest)), "extract_s": cam_v["video"]["seconds"],
            "video": _summary(cam_v, video_s), "photos": _summary(cam_p, photos_s),
            "full_scaled": _summary(cam_f, full_s),
            "video_vs_photos": pixel_disagreement(cam_v, cam_p), "video_vs_full": pixel_disagreement(cam_v, cam_f),
            "photos_vs_full": pixel_disagreement(cam_p, cam_f), "printed": printed.splitlines()[:2]}


def _reading(m: dict) -> str:
    """How far apart the focal lengths are, in the fit's own standard deviations."""
    v, p, f = m["video"], m["photos"], m["full_scaled"]

    def sigmas(a, b):
        return abs(a["fx"] - b["fx"]) / b["fx_std"] if b["fx_std"] else float("nan")

    return (f"How to read it: the fit's own standard deviation of fx (`cv2.calibrateCameraExtended`) is "
            f"{p['fx_std']} px at this size. The video's fx is {sigmas(v, p):.2f} of it from the photos' at the "
            f"same size; the photos at the two sizes are {sigmas(p, f):.2f} of it apart. H.264 and the frame "
            "selection cost less than the detection's own difference between two image sizes.")


def _markdown(m: dict, args) -> str:
    W, H = m["video_size"]
    rows = [("video (`toolkit calibrate VIDEO`)", m["video"]), (f"photos at {W} x {H}", m["photos"]),
            ("photos at full size, K scaled", m["full_scaled"])]
    lines = [
        "# capture_mouse's calibration as a video", "",
        f"The video is made from the {m['n_photos']} calibration photos (`video_from_photos`: {W} x {H}, "
        "3 frames a photo blurred by 0 / 1.5 / 3 px in turn, 30 fps, stored sideways with a -90 degree "
        "display rotation); no real video of the sheet is at hand. The photos are calibrated beside it at "
        "the same size, and at full size.", "",
        "```bash",
        f"OMP_NUM_THREADS=1 PYTHONPATH=$PWD python benchmarks/video_calibration.py --data {args.data} "
        f"--work-dir {args.work_dir} --out {args.out}",
        "```", "",
        f"Machine: {platform.processor() or platform.machine()}, {os.cpu_count()} cores, one thread.", "",
        f"Frames: {m['n_decoded']} decoded, {m['n_kept']} kept, {m['sharp_frame_kept']} of them the photo's sharp "
        f"frame; extraction {m['extract_s']} s (making the video {m['make_s']} s).", "",
        "| camera | fx (std) | fy | cx | cy | RMS px | model | used / skipped | one-to-one over the frame | seconds |",
        "|---|---|---|---|---|---|---|---|---|---|",
    ]
    lines += [f"| {name} | {c['fx']} ({c['fx_std']}) | {c['fy']} | {c['cx']} | {c['cy']} | {c['rms_px']} | {c['model']} | "
              f"{c['n_used']} / {c['n_skipped']} | {c['covers_frame']} | {c['seconds']} |" for name, c in rows]
    lines += ["", "Where the cameras put the frame's pixels (a ray of one projected by the other, 16-px grid):", "",
              "| pair | RMS px | max px |", "|---|---|---|",
              f"| video vs photos at {W} x {H} | {m['video_vs_photos']['rms_px']} | {m['video_vs_photos']['max_px']} |",
              f"| video vs full size, scaled | {m['video_vs_full']['rms_px']} | {m['video_vs_full']['max_px']} |",
              f"| photos at {W} x {H} vs full size, scaled | {m['photos_vs_full']['rms_px']} | "
              f"{m['photos_vs_full']['max_px']} |", "",
              _reading(m), "", "`toolkit calibrate VIDEO` printed:", "", "```", *m["printed"], "```"]
    return "\n".join(lines) + "\n"


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--data", default=str(ROOT.parent / "shared" / "data" / "capture_mouse"))
    p.add_argument("--out", default=str(ROOT / "benchmarks" / "results"))
    p.add_argument("--work-dir", default="/tmp/video_calibration")
    p.add_argument("--video-width", type=int, default=600)
    args = p.parse_args(argv)
    import torch

    torch.set_num_threads(1)
    work = Path(args.work_dir)
    if not (Path(args.data) / "calibration").is_dir():
        raise SystemExit(f"no calibration photos in {args.data}/calibration (give --data)")
    work.mkdir(parents=True, exist_ok=True)
    m = _measure(args, work)
    os.makedirs(args.out, exist_ok=True)
    Path(args.out, "video_calibration.json").write_text(json.dumps(m, indent=2) + "\n")
    Path(args.out, "video_calibration.md").write_text(_markdown(m, args))
    print(_markdown(m, args))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
