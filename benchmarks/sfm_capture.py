"""capture_mouse: today's tag capture against ``--poses sfm`` (pycolmap over all 54 object photos at
1024 px, exhaustive matching), then a fast training of each, side by side (one thread each).

Writes ``benchmarks/results/sfm_capture.md`` (registration, reprojection error, time per stage, the
tag-vs-SfM disagreement per frame, the two val PSNRs) and ``sfm_capture.csv`` (one row per frame).

    python benchmarks/sfm_capture.py --camera /tmp/camera.json --work /tmp/sfm_bench --minutes 5

``--reuse`` keeps captures already in ``--work``. ``--camera`` is made with ``toolkit calibrate ../shared/data/capture_mouse/calibration --tag-size
0.06`` when the file is absent. ``--minutes 0`` skips the training. Figures depend on the machine's
load (the committed ones were measured on 2 cores shared with other jobs).
"""

from __future__ import annotations

import argparse
import csv
import json
import os
import re
import subprocess
import sys
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
DATA = Path(os.environ.get("TOOLKIT_DATA", REPO.parent / "shared" / "data")) / "capture_mouse"
RESULTS = REPO / "benchmarks" / "results"


def _toolkit(*args, log=None):
    env = dict(os.environ, OMP_NUM_THREADS="1")
    cmd = [sys.executable, "-m", "toolkit", *args]
    out = open(log, "w") if log else subprocess.DEVNULL
    return subprocess.Popen(cmd, cwd=REPO, env=env, stdout=out, stderr=subprocess.STDOUT)


def _run(*args, log=None) -> float:
    t0 = time.perf_counter()
    if _toolkit(*args, log=log).wait() != 0:
        raise SystemExit(f"failed: toolkit {' '.join(args)} (see {log})")
    return time.perf_counter() - t0


def _seconds_printed(log: Path) -> float:
    """The capture's wall clock as ``toolkit capture`` printed it (``... in 58.5 s -> ...``)."""
    text = log.read_text()
    return float(re.search(r" in ([0-9.]+) s -> ", text).group(1))


def _captures(camera: str, work: Path, reuse: bool) -> dict:
    common = [str(DATA / "object"), "--camera", camera, "--tag-id", "0", "--tag-size", "0.1", "--width", "200"]
    extra = {"tag": [], "sfm": ["--poses", "sfm"]}
    for k, more in extra.items():
        if not (reuse and (work / f"{k}.report.json").is_file()):
            _run("capture", *common, *more, "--out", str(work / f"{k}.npz"), log=work / f"{k}.log")
    return {k: (json.load(open(work / f"{k}.report.json")), _seconds_printed(work / f"{k}.log")) for k in extra}


def _last_val_psnr(run: Path) -> float:
    rows = [r for r in csv.DictReader(open(run / "metrics.csv")) if r.get("val_psnr")]
    return float(rows[-1]["val_psnr"])


def _train(work: Path, minutes: float) -> dict:
    procs = {k: _toolkit("train", str(work / f"{k}.npz"), "--model", "fast", "--minutes", str(minutes),
                         "--val-every", "500", "--out", str(work / f"run_{k}"), "--overwrite", "--quiet")
             for k in ("tag", "sfm")}  # side by side: both see the same load
    for k, p in procs.items():
        if p.wait() != 0:
            raise SystemExit(f"training {k} failed")
    return {k: _last_val_psnr(work / f"run_{k}") for k in procs}


def _frame_rows(sfm_report: dict) -> list:
    rows = []
    for f in sfm_report["frames"]:
        d = f.get("tag_vs_sfm") or {}
        rows.append({"file": f["file"], "split": f["split"], "tag_posed": bool(d),
                     "rotation_deg": d.get("rotation_deg", ""), "position_mm": round(1000 * d["position_m"], 2) if d else "",
                     "flagged": d.get("flagged", "")})
    for n in sfm_report["sfm"]["unregistered"]:
        rows.append({"file": n, "split": "", "tag_posed": "", "rotation_deg": "", "position_mm": "", "flagged": "unregistered"})
    return rows


def _markdown(reports: dict, psnr: dict, minutes: float, rows: list, args) -> str:
    tag, sfm = reports["tag"][0], reports["sfm"][0]
    s, chk = sfm["sfm"], sfm["sfm"]["tag_vs_sfm"]
    val = [sorted(f["file"] for f in r["frames"] if f["split"] == "val") for r in (tag, sfm)]
    lines = [
        "# capture_mouse: tag poses against structure-from-motion poses", "",
        f"Command: `python benchmarks/sfm_capture.py --camera {args.camera} --work {args.work} --minutes {minutes:g}`",
        "(2 cores shared with other jobs: the timings vary with the load).", "",
        "| | tag (today) | sfm |", "|---|---|---|",
        f"| frames used | {tag['n_frames']} of {tag['n_photos']} | {sfm['n_frames']} of {sfm['n_photos']} "
        f"({s['registered']} registered) |",
        f"| capture wall clock (s) | {reports['tag'][1]:.0f} | {reports['sfm'][1]:.0f} (extract {s['seconds']['extract']:.0f}, "
        f"match {s['seconds']['match']:.0f}, map {s['seconds']['map']:.0f}) |",
        f"| reprojection error (px) | tag corners mean {tag['reprojection_error_px']['mean']} | "
        f"{s['mean_reprojection_error_px']} at {s['work_size'][0]}x{s['work_size'][1]} ({s['n_points']} points) |",
        f"| focal at the photo (px) | {tag['camera']['K_photo'][0][0]:.1f} | {s['K_photo'][0][0]:.1f} ({s['camera_model']}) |",
        f"| val photos | {', '.join(val[0])} | {'same' if val[0] == val[1] else ', '.join(val[1])} |",
    ]
    if psnr:
        lines.append(f"| fast {minutes:g} min val PSNR (dB) | {psnr['tag']:.2f} | {psnr['sfm']:.2f} |")
    lines += ["", f"Tag vs SfM after the alignment by the tag's {s['alignment']['method']} over {chk['n']} frames: "
              f"rotation median {chk['rotation_deg']['median']} deg, p90 {chk['rotation_deg']['p90']}, max "
              f"{chk['rotation_deg']['max']}; position median {1000 * chk['position_m']['median']:.1f} mm, p90 "
              f"{1000 * chk['position_m']['p90']:.1f}, max {1000 * chk['position_m']['max']:.1f}; flagged beyond "
              f"{chk['bound']['rotation_deg']} deg / {1000 * chk['bound']['position_m']:g} mm: "
              f"{', '.join(chk['flagged']) or 'none'}.", "",
              "| file | split | rotation deg | position mm | flagged |", "|---|---|---|---|---|"]
    lines += [f"| {r['file']} | {r['split']} | {r['rotation_deg']} | {r['position_mm']} | {r['flagged']} |" for r in rows]
    return "\n".join(lines) + "\n"


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--camera", default="/tmp/camera.json")
    ap.add_argument("--work", default="/tmp/sfm_bench")
    ap.add_argument("--minutes", type=float, default=5.0)
    ap.add_argument("--reuse", action="store_true", help="keep the captures already in --work (their .log too)")
    args = ap.parse_args(argv)
    if not (DATA / "object").is_dir():
        raise SystemExit(f"capture_mouse not found at {DATA} (set TOOLKIT_DATA)")
    work = Path(args.work)
    work.mkdir(parents=True, exist_ok=True)
    if not os.path.isfile(args.camera):
        _run("calibrate", str(DATA / "calibration"), "--tag-size", "0.06", "--out", args.camera, log=work / "calib.log")
    reports = _captures(args.camera, work, args.reuse)
    psnr = _train(work, args.minutes) if args.minutes > 0 else {}
    rows = _frame_rows(reports["sfm"][0])
    RESULTS.mkdir(parents=True, exist_ok=True)
    with open(RESULTS / "sfm_capture.csv", "w", newline="") as fh:
        w = csv.DictWriter(fh, fieldnames=list(rows[0]))
        w.writeheader()
        w.writerows(rows)
    (RESULTS / "sfm_capture.md").write_text(_markdown(reports, psnr, args.minutes, rows, args))
    print((RESULTS / "sfm_capture.md").read_text())
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
