"""Tagless structure-from-motion on capture_mouse (issue 31): the object photos with the tag blacked
out, captured with ``--poses sfm`` (no tag: the world from the reconstruction alone), validated on the
tagged capture's val photos. Results: benchmarks/results/sfm_tagless.md.

    python benchmarks/sfm_tagless.py blackout /work/shared/data/capture_mouse/object /tmp/tagless_photos
    toolkit capture /tmp/tagless_photos --camera CAMERA.json --tag-size 0.1 --poses sfm --out /tmp/tagless.npz
    python benchmarks/sfm_tagless.py val-split /tmp/tagless.npz /tmp/tagless_val.npz \\
        IMG_4537.jpg IMG_4547.jpg IMG_4557.jpg IMG_4567.jpg IMG_4580.jpg
    toolkit train /tmp/tagless_val.npz --model fast --minutes 5 --val-every 500 --out /tmp/RUN --quiet

``blackout``: full-size upright copies with a black polygon over every detected tag (grown by a
quarter of its side each way), re-detected to check no tag is left. ``val-split``: the dataset with
its val frames the named photos (a tagless capture cannot know the tag capture's val photos; the
frames are moved between the splits by the report's file names, nothing else changes).
"""

from __future__ import annotations

import argparse
import json
import os
import sys

import cv2
import numpy as np

from toolkit.calibration import list_images, read_image
from toolkit.calibration.detection import detect_tags
from toolkit.calibration.commands import report_path_for


def black_out_tags(image: np.ndarray, dictionary: str = "DICT_4X4_50", detect_side: int = 2000) -> tuple:
    """``image`` with every detected tag blacked out, and how many there were (detected on a copy
    of ``detect_side`` px, the corners scaled back: exact in the +0.5 pixel convention)."""
    s = min(1.0, detect_side / max(image.shape[:2]))
    small = cv2.resize(image, None, fx=s, fy=s, interpolation=cv2.INTER_AREA) if s < 1 else image
    dets = detect_tags(small, dictionary)
    out = image.copy()
    for det in dets:
        corners = det.corners / s
        c = corners.mean(0)
        cv2.fillPoly(out, [np.round(c + 1.5 * (corners - c) - 0.5).astype(np.int32)], (0, 0, 0))
    return out, len(dets)


def blackout(src: str, dst: str) -> None:
    os.makedirs(dst, exist_ok=True)
    for p in list_images(src):
        out, n = black_out_tags(read_image(p))
        left = len(detect_tags(cv2.resize(out, None, fx=0.5, fy=0.5, interpolation=cv2.INTER_AREA), "DICT_4X4_50"))
        cv2.imwrite(os.path.join(dst, os.path.basename(p)), cv2.cvtColor(out, cv2.COLOR_RGB2BGR),
                    [cv2.IMWRITE_JPEG_QUALITY, 95])
        print(f"{os.path.basename(p)}: {n} tag(s) blacked out, {left} left", flush=True)


def val_split(src: str, dst: str, val_names: list) -> None:
    report = json.load(open(report_path_for(src)))
    data = dict(np.load(src))
    frames = [f for f in report["frames"] if f["split"] == "train"] + [f for f in report["frames"] if f["split"] == "val"]
    images = np.concatenate([data["images_train"], data["images_val"]])
    c2ws = np.concatenate([data["c2ws_train"], data["c2ws_val"]])
    missing = sorted(set(val_names) - {f["file"] for f in frames})
    if missing:
        sys.exit(f"error: {src}: not among the captured frames: {', '.join(missing)}")
    is_val = np.array([f["file"] in set(val_names) for f in frames])
    order = np.argsort([report["frames"].index(f) for f in frames], kind="stable")  # capture order
    is_val, images, c2ws = is_val[order], images[order], c2ws[order]
    data.update(images_train=images[~is_val], c2ws_train=c2ws[~is_val], images_val=images[is_val], c2ws_val=c2ws[is_val])
    np.savez_compressed(dst, **data)
    print(f"{dst}: {int((~is_val).sum())} train, {int(is_val.sum())} val ({', '.join(val_names)})")


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    sub = p.add_subparsers(dest="cmd", required=True)
    b = sub.add_parser("blackout")
    b.add_argument("src")
    b.add_argument("dst")
    v = sub.add_parser("val-split")
    v.add_argument("src")
    v.add_argument("dst")
    v.add_argument("val", nargs="+")
    a = p.parse_args(argv)
    if a.cmd == "blackout":
        blackout(a.src, a.dst)
    else:
        val_split(a.src, a.dst, a.val)
    return 0


if __name__ == "__main__":
    sys.exit(main())
