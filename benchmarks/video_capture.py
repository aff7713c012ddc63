"""capture_mouse as a phone video: a video made from the 54 object photos (ordered by name, 600 x 800,
three frames per photo blurred by Gaussians of 0, 1.5 and 3 px in turn, 30 fps, stored sideways with a
display rotation of -90 degrees as a portrait phone video is), captured by ``toolkit capture VIDEO``
and, beside it, the photos themselves by ``toolkit capture PHOTOS``.

Writes ``<out>/video_capture.md`` and ``.json``: the frames decoded, kept and posed, whether each
kept frame is the photo's sharp one (the ground truth of the video's making), the skipped frames
with their reasons, and the times (``time.perf_counter``, one thread; the machine may be shared).
With ``--runs PHOTOS_RUN VIDEO_RUN`` (two ``toolkit train`` folders, repeatable) it adds their last val PSNR.

Usage (from the repository root; PyAV installed, ``pip install -e ".[video]"``)::

    OMP_NUM_THREADS=1 PYTHONPATH=$PWD python benchmarks/video_capture.py --camera camera.json \\
        --data ../shared/data/capture_mouse --work-dir /tmp/video_bench --out benchmarks/results
"""

from __future__ import annotations

import argparse
import contextlib
import csv
import io
import json
import os
import platform
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))


def _last_val(run) -> dict:
    """The run's last val PSNR and the step it was reached at (``metrics.csv``)."""
    with open(Path(run) / "metrics.csv") as f:
        rows = [r for r in csv.DictReader(f) if r.get("val_psnr")]
    return {"run": str(run), "val_psnr": float(rows[-1]["val_psnr"]), "step": int(rows[-1]["step"]),
            "seconds": float(rows[-1]["seconds"])} if rows else {"run": str(run)}


def _pose_agreement(rv: dict, rp: dict, source: dict) -> dict:
    """Each video frame's tag pose against its photo's (rotation degrees, position mm), and the val photos."""
    import numpy as np

    from toolkit.calibration.poses import rotation_error_deg

    photo = {f["file"]: np.array(f["c2w_opencv"]) for f in rp["frames"]}
    rot, pos = [], []
    for f in rv["frames"]:
        a, b = np.array(f["c2w_opencv"]), photo[source[f["file"]]]
        rot.append(float(rotation_error_deg(a, b)))
        pos.append(1000 * float(np.linalg.norm(a[:3, 3] - b[:3, 3])))

    def stats(v):
        return {"median": round(float(np.median(v)), 3), "p90": round(float(np.percentile(v, 90)), 3),
                "max": round(float(np.max(v)), 3)}

    return {"pose_vs_photo": {"rotation_deg": stats(rot), "position_mm": stats(pos)},
            "val_photos_video": [source[f["file"]] for f in rv["frames"] if f["split"] == "val"],
            "val_photos": [f["file"] for f in rp["frames"] if f["split"] == "val"]}


def run_toolkit(argv) -> tuple:
    """A ``toolkit`` command in-process: ``(seconds, stdout)``; raises on a non-zero exit."""
    from toolkit.cli import main

    out = io.StringIO()
    t0 = time.perf_counter()
    with contextlib.redirect_stdout(out):
        rc = main([str(a) for a in argv])
    if rc != 0:
        raise SystemExit(f"toolkit {argv[0]} failed ({rc}): {out.getvalue()}")
    return time.perf_counter() - t0, out.getvalue()


def _measure(args, work: Path) -> dict:
    from toolkit.calibration import list_images
    from toolkit.calibration.video import video_from_photos, video_info

    photos = list_images(str(Path(args.data) / "object"))
    video = work / "capture_mouse.mp4"
    t0 = time.perf_counter()
    sharpest = video_from_photos(photos, video, width=args.video_width, rotation_deg=-90)
    make_s = time.perf_counter() - t0
    common = ["--camera", args.camera, "--tag-id", "0", "--tag-size", "0.1", "--width", str(args.width), "--quiet"]
    video_s, video_out = run_toolkit(["capture", video, *common, "--out", work / "video.npz"])
    photos_s, _ = run_toolkit(["capture", Path(args.data) / "object", *common, "--out", work / "photos.npz"])
    rv = json.loads((work / "video.report.json").read_text())
    rp = json.loads((work / "photos.report.json").read_text())
    kept = [f["index"] for f in rv["video"]["frames"]]
    source = {f["file"]: os.path.basename(photos[f["index"] // 3]) for f in rv["video"]["frames"]}
    return {**_pose_agreement(rv, rp, source),
        "video": {"file": str(video), "bytes": video.stat().st_size, **video_info(video), "make_s": round(make_s, 1)},
        "n_photos": len(photos), "n_decoded": rv["video"]["n_decoded"], "n_kept": rv["video"]["n_kept"],
        "window": rv["video"]["window"], "sharp_frame_kept": sum(a == b for a, b in zip(kept, sharpest)),
        "video_posed": rv["n_frames"], "photos_posed": rp["n_frames"],
        "video_skipped": [{"file": s["file"], "photo": source.get(s["file"]), "reason": s["reason"]}
                          for s in rv["skipped"]],
        "photos_skipped": [s["file"] for s in rp["skipped"]],
        "extract_s": rv["video"]["seconds"], "video_capture_s": round(video_s, 1), "photos_capture_s": round(photos_s, 1),
        "video_reprojection_px": rv["reprojection_error_px"], "photos_reprojection_px": rp["reprojection_error_px"],
        "printed": video_out.splitlines()[0],
    }


def _markdown(m: dict, args) -> str:
    lines = [
        "# capture_mouse as a phone video", "",
        f"The video is made from the {m['n_photos']} object photos (`toolkit.calibration.video.video_from_photos`: "
        f"{args.video_width} px wide, 3 frames a photo blurred by 0 / 1.5 / 3 px in turn, 30 fps, stored sideways "
        "with a -90 degree display rotation); no real phone video of this scene is at hand.", "",
        "```bash",
        "OMP_NUM_THREADS=1 PYTHONPATH=$PWD python benchmarks/video_capture.py --camera CAMERA.json "
        f"--data {args.data} --work-dir {args.work_dir} --out {args.out}",
        "```", "",
        f"CAMERA.json: `toolkit calibrate {args.data}/calibration --tag-size 0.06 --out CAMERA.json`. "
        f"Machine: {platform.processor() or platform.machine()}, {os.cpu_count()} cores, shared with other "
        "jobs while measured (times are wall clock under that load).", "",
        "| | video | photos |", "|---|---|---|",
        f"| frames decoded / kept | {m['n_decoded']} / {m['n_kept']} (windows of {m['window']}) | {m['n_photos']} photos |",
        f"| kept frame = the photo's sharp frame | {m['sharp_frame_kept']} of {m['n_kept']} | |",
        f"| posed | {m['video_posed']} of {m['n_kept']} | {m['photos_posed']} of {m['n_photos']} |",
        f"| tag reprojection RMS, mean / max px | {m['video_reprojection_px']['mean']} / "
        f"{m['video_reprojection_px']['max']} | {m['photos_reprojection_px']['mean']} / {m['photos_reprojection_px']['max']} |",
        f"| extraction (decode, sharpness, JPEGs) | {m['extract_s']} s | |",
        f"| `toolkit capture`, whole | {m['video_capture_s']} s | {m['photos_capture_s']} s |", "",
        f"Making the video took {m['video']['make_s']} s ({m['video']['bytes'] / 1e6:.1f} MB). Skipped video frames: "
        + "; ".join(f"{s['file']} ({s['photo']}): {s['reason']}" for s in m["video_skipped"])
        + f". The photo capture skips {', '.join(m['photos_skipped'])}.", "",
        f"`toolkit capture` printed: `{m['printed']}`", "",
        "Each video frame's tag pose against its photo's: rotation "
        f"{m['pose_vs_photo']['rotation_deg']['median']} deg median (p90 {m['pose_vs_photo']['rotation_deg']['p90']}, "
        f"max {m['pose_vs_photo']['rotation_deg']['max']}), position {m['pose_vs_photo']['position_mm']['median']} mm "
        f"median (p90 {m['pose_vs_photo']['position_mm']['p90']}, max {m['pose_vs_photo']['position_mm']['max']}). "
        f"Val photos: video {', '.join(m['val_photos_video'])}; photos {', '.join(m['val_photos'])}.", "",
        "How to read it: the frames are 600 x 800 where the photos are 1512 x 2016, so the video's capture "
        "detects on 6x fewer pixels (hence most of its speed) and its reprojection RMS is in smaller pixels "
        "(about 2.5x larger each); it says nothing of a better pose. The val images of the video's dataset are "
        "the same photos' frames after H.264 and a 600-px downscale, not the photos' own pixels.",
    ]
    if "runs" in m:
        r = m["runs"]
        lines += ["", "## Training, 5 minutes, fast model, side by side", "",
                  "```bash",
                  "OMP_NUM_THREADS=1 python -m toolkit train WORK/photos.npz --model fast --minutes 5 --val-every 500 "
                  "--out RUN_PHOTOS --quiet &",
                  "OMP_NUM_THREADS=1 python -m toolkit train WORK/video.npz --model fast --minutes 5 --val-every 500 "
                  "--out RUN_VIDEO --quiet",
                  "```", "",
                  "Each pair ran at the same time (one thread each) on a machine other jobs shared: the steps "
                  "reached in the 5 minutes say how loaded it was (the photos' 20.6 dB of docs/capture.md was "
                  "measured with the machine to itself). The runs were trained on datasets made by the same two "
                  "`toolkit capture` commands as above.", "",
                  "| pair | photos: val PSNR (last), steps | video: val PSNR (last), steps |", "|---|---|---|"]
        lines += [f"| {i + 1} | {a.get('val_psnr')} dB, {a.get('step')} | {b.get('val_psnr')} dB, {b.get('step')} |"
                  for i, (a, b) in enumerate(r)]
    return "\n".join(lines) + "\n"


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--data", default=str(ROOT.parent / "shared" / "data" / "capture_mouse"))
    p.add_argument("--camera", required=True, help="camera.json of the capture_mouse calibration")
    p.add_argument("--out", default=str(ROOT / "benchmarks" / "results"))
    p.add_argument("--work-dir", default="/tmp/video_bench")
    p.add_argument("--width", type=int, default=200, help="the datasets' image width")
    p.add_argument("--video-width", type=int, default=600)
    p.add_argument("--runs", nargs=2, action="append", metavar=("PHOTOS_RUN", "VIDEO_RUN"),
                   help="two toolkit train folders run side by side (repeat for more pairs)")
    args = p.parse_args(argv)
    import torch

    torch.set_num_threads(1)
    work = Path(args.work_dir)
    work.mkdir(parents=True, exist_ok=True)
    m = _measure(args, work)
    if args.runs:
        m["runs"] = [(_last_val(a), _last_val(b)) for a, b in args.runs]
    os.makedirs(args.out, exist_ok=True)
    Path(args.out, "video_capture.json").write_text(json.dumps(m, indent=2) + "\n")
    Path(args.out, "video_capture.md").write_text(_markdown(m, args))
    print(_markdown(m, args))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
