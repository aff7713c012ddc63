"""Tagless structure-from-motion on capture_mouse (issue 31): the object photos with the tag blacked
out, captured with ``--poses sfm`` (no tag: the world from the reconstruction alone), validated on the
tagged capture's val photos. Results: benchmarks/results/sfm_tagless.md.

    python benchmarks/sfm_tagless.py blackout /work/shared/data/capture_mouse/object /tmp/tagless_photos
    toolkit capture /tmp/tagless_photos --camera CAMERA.json --tag-size 0.1 --poses sfm --out /tmp/tagless.npz
    python benchmarks/sfm_tagless.py val-split /tmp/tagless.npz /tmp/tagless_val.npz \\
        IMG_4537.jpg IMG_4547.jpg IMG_4557.jpg IMG_4567.jpg IMG_4580.jpg
    toolkit train /tmp/tagless_val.npz --model fast --minutes 5 --val-every 500 --out /tmp/RUN --quiet

    python benchmarks/sfm_tagless.py reframe /tmp/tagless_val.npz TAGGED_SFM.npz /tmp/tagless_reframed.npz
    python benchmarks/sfm_tagless.py masked-psnr /tmp/tagless_val.npz RUN/checkpoint.pt TAGGED_SFM.npz TAGGED_RUN/checkpoint.pt

``blackout``: full-size upright copies with a black polygon over every detected tag (grown by a
quarter of its side each way, in the tag's plane), re-detected to check no tag is left. ``val-split``: the dataset with
its val frames the named photos (a tagless capture cannot know the tag capture's val photos; the
frames are moved between the splits by the report's file names, nothing else changes).
``reframe``: the tagless dataset's images, intrinsics and poses, put into the tagged capture's world
(its box, near/far, test orbit and background settings): a similarity fitted to the camera centres,
each frame matched to the tagged frame whose image is nearest. It separates what the framing costs
from what the blacked-out tag costs. ``masked-psnr``: each run's val PSNR over all pixels and over
the pixels where the two datasets' val photos agree (the blacked-out patch and a 3-px margin left out).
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


#: the blacked-out square in the tag's own plane, in tag sides (the tag is [0, 1]^2): a quarter of a side more each way
GROWN_SQUARE = np.array([[-0.25, -0.25], [1.25, -0.25], [1.25, 1.25], [-0.25, 1.25]], dtype=np.float32)


def black_out_tags(image: np.ndarray, dictionary: str = "DICT_4X4_50", detect_side: int = 2000) -> tuple:
    """``image`` with every detected tag blacked out, and how many there were (detected on a copy
    of ``detect_side`` px, the corners scaled back: exact in the +0.5 pixel convention). The patch is
    :data:`GROWN_SQUARE` mapped through the tag's homography, so every photo blacks out the same
    square of the floor (grown in the image instead, about the corners' centroid, it covers a
    different part of the floor in each photo)."""
    s = min(1.0, detect_side / max(image.shape[:2]))
    small = cv2.resize(image, None, fx=s, fy=s, interpolation=cv2.INTER_AREA) if s < 1 else image
    dets = detect_tags(small, dictionary)
    out = image.copy()
    unit = np.array([[0, 0], [1, 0], [1, 1], [0, 1]], dtype=np.float32)
    for det in dets:
        corners = (det.corners / s - 0.5).astype(np.float32)  # TL, TR, BR, BL, OpenCV pixels
        H = cv2.getPerspectiveTransform(unit, corners)
        patch = cv2.perspectiveTransform(GROWN_SQUARE[None], H)[0]
        cv2.fillPoly(out, [np.round(patch).astype(np.int32)], (0, 0, 0))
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


def _matched(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """For each image of ``a`` ``(N, H, W, 3)``, the index of the nearest image of ``b`` (mean absolute difference)."""
    fa, fb = a.reshape(len(a), -1).astype(np.float32), b.reshape(len(b), -1).astype(np.float32)
    return np.array([int(np.argmin(np.abs(fb - x).mean(1))) for x in fa])


def reframe(src: str, tagged: str, dst: str) -> None:
    from toolkit.calibration.sfm_align import align_similarity, apply_similarity

    data, ref = dict(np.load(src)), dict(np.load(tagged))
    cams, ref_cams = [], []
    for split in ("train", "val"):
        idx = _matched(data[f"images_{split}"], ref[f"images_{split}"])
        if len(set(idx.tolist())) != len(idx):
            sys.exit(f"error: the {split} images of {src} and {tagged} do not match one to one")
        cams.append(data[f"c2ws_{split}"][:, :3, 3])
        ref_cams.append(ref[f"c2ws_{split}"][idx][:, :3, 3])
    sim = align_similarity(np.concatenate(cams), np.concatenate(ref_cams))
    out = dict(data)
    for split in ("train", "val"):
        out[f"c2ws_{split}"] = apply_similarity(sim, data[f"c2ws_{split}"]).astype(np.float32)
    out["points_xyz"] = sim(data["points_xyz"]).astype(np.float32)
    for k in ("c2ws_test", "near", "far", "aabb", "background_model"):
        out[k] = ref[k]
    np.savez_compressed(dst, **out)
    print(f"{dst}: scale {sim.scale:.4f}, {int(sim.inliers.sum())} of {len(sim.inliers)} cameras inliers, "
          f"residual {1000 * sim.rms:.2f} mm")


def masked_psnr(tagless: str, tagless_ckpt: str, tagged: str, tagged_ckpt: str) -> None:
    import torch

    from toolkit.data import load_dataset
    from toolkit.pipelines.render import model_from_checkpoint

    torch.set_num_threads(1)
    runs = []
    for data, ckpt in ((tagless, tagless_ckpt), (tagged, tagged_ckpt)):
        ds = load_dataset(data)
        model, _ = model_from_checkpoint(ckpt)
        with torch.no_grad():
            pred = [model.render_image(ds.val.cameras, i, ds.near, ds.far, ("rgb",))["rgb"].numpy()
                    for i in range(len(ds.val.cameras))]
        runs.append((ds.val.images.numpy(), np.stack(pred)))
    order = _matched(runs[0][0], runs[1][0])
    gt_b, pred_b = runs[1][0][order], runs[1][1][order]
    for i, (ga, gb) in enumerate(zip(runs[0][0], gt_b)):
        patch = cv2.dilate((np.abs(ga - gb).max(-1) > 0.25).astype(np.uint8), np.ones((7, 7), np.uint8)) > 0
        cells = [f"view {i}: patch {100 * patch.mean():.1f} % of the pixels"]
        for name, gt, pred in (("tagless", ga, runs[0][1][i]), ("tagged", gb, pred_b[i])):
            err = ((pred - gt) ** 2).mean(-1)
            cells.append(f"{name} all {-10 * np.log10(err.mean()):.2f} outside the patch {-10 * np.log10(err[~patch].mean()):.2f}")
        print("; ".join(cells))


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
    r = sub.add_parser("reframe")
    r.add_argument("src")
    r.add_argument("tagged")
    r.add_argument("dst")
    m = sub.add_parser("masked-psnr")
    for name in ("tagless", "tagless_ckpt", "tagged", "tagged_ckpt"):
        m.add_argument(name)
    a = p.parse_args(argv)
    if a.cmd == "blackout":
        blackout(a.src, a.dst)
    elif a.cmd == "reframe":
        reframe(a.src, a.tagged, a.dst)
    elif a.cmd == "masked-psnr":
        masked_psnr(a.tagless, a.tagless_ckpt, a.tagged, a.tagged_ckpt)
    else:
        val_split(a.src, a.dst, a.val)
    return 0


if __name__ == "__main__":
    sys.exit(main())
