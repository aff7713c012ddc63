"""The last phases of a capture (:func:`~toolkit.calibration.capture.capture_dataset`): what the
report warns about (:func:`capture_warnings`), the dataset's arrays (:func:`dataset_arrays`) and the
JSON-ready report (:func:`capture_report`), all from the :class:`CaptureParts` the earlier phases made.

Example:
    >>> exposure_warning({"pairs": 0}) is None
    True
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np

from .capture_images import PackagedImages
from .capture_poses import DetectedPhotos, PosedFrames
from .capture_scene import SceneLayout
from .capture_settings import SplitSettings, TagSettings
from .poses import pose_outliers, rotation_error_deg

__all__ = ["GL_FLIP", "CaptureParts", "exposure_warning", "capture_warnings", "dataset_arrays", "capture_report"]

#: OpenCV camera axes -> OpenGL (Blender/NeRF) ones: ``c2w_opengl = c2w_opencv @ GL_FLIP``.
GL_FLIP = np.diag([1.0, -1.0, -1.0, 1.0])


@dataclass(frozen=True)
class CaptureParts:
    """What the phases of a capture made: the detected photos, the posed frames, the packaged
    images, the scene layout, and the photos' agreement on the floor
    (:func:`~toolkit.calibration.consistency.exposure_check`)."""

    detected: DetectedPhotos
    posed: PosedFrames
    images: PackagedImages
    layout: SceneLayout
    agreement: dict


def exposure_warning(agreement: dict) -> str | None:
    """The warning when neighbouring photos' exposure varies (``agreement`` from
    :func:`~toolkit.calibration.consistency.exposure_check`), else None."""
    if not agreement.get("exposure_varies"):
        return None
    return (f"the exposure varies between neighbouring photos: the same floor is "
            f"{100 * (np.exp(agreement['median_abs_log_gain']) - 1):.0f} % brighter or darker from one photo "
            f"to the next (median over {agreement['pairs']} photos, each against its nearest, "
            f"{agreement['median_camera_distance']:.3g} apart; judged on the {agreement['close_pairs']} "
            "closest): lock the exposure (a phone's AE/AF lock), or a NeRF fits each photo's brightness "
            "into the scene")


def _coverage_warnings(cov: dict, n: int, min_frames: int) -> list:
    """Too few frames, a narrow azimuth span or a gap in it, one height only."""
    warnings = []
    if n < min_frames:
        warnings.append(f"too few frames: {n} usable (aim for {min_frames}-60+, evenly around the object)")
    if cov["azimuth_spread_deg"] < 180:
        warnings.append(f"narrow coverage: the cameras span {cov['azimuth_spread_deg']:.0f} deg of azimuth; "
                        "walk all the way around the object")
    elif cov["largest_azimuth_gap_deg"] > 60:
        warnings.append(f"coverage gap: no photo over {cov['largest_azimuth_gap_deg']:.0f} deg of azimuth")
    if cov["elevation_max_deg"] - cov["elevation_min_deg"] < 10 and n >= 3:
        warnings.append("all photos from about the same height: vary the elevation for a better field")
    return warnings


def _outlier_warnings(frames, c2ws) -> list:
    """A frame whose pose differs from both neighbours' (saying so when its mirrored solution agrees)."""
    warnings = []
    for i, ang in pose_outliers(c2ws):
        f = frames[i]
        alt = f.pose.alt_c2w
        msg = f"frame {f.file}: its pose differs by {ang:.0f} deg from both neighbours"
        if alt is not None:
            nb = [j for j in (i - 1, i + 1) if 0 <= j < len(frames)]
            if min(float(rotation_error_deg(alt, c2ws[j])) for j in nb) < ang / 2:
                msg += " and IPPE's mirrored solution agrees with them (flipped pose: the tag is too small " \
                       "or seen too frontally)"
        warnings.append(msg + "; check it or remove the photo")
    return warnings


def _pose_warnings(posed: PosedFrames) -> list:
    """Repaired flips and ambiguous poses."""
    warnings = []
    if posed.flipped:
        warnings.append(f"{len(posed.flipped)} flipped pose(s) replaced by IPPE's mirrored solution, which agrees with "
                        f"the neighbouring frames: {', '.join(posed.flipped[:5])} (photograph the tag larger / more "
                        "obliquely)")
    ambiguous = [f.file for f in posed.frames if f.pose.ambiguity > 0.5]
    if ambiguous:
        warnings.append(f"{len(ambiguous)} frame(s) with an ambiguous (possibly flipped) tag pose: "
                        f"{', '.join(ambiguous[:5])}")
    return warnings


def capture_warnings(parts: CaptureParts, min_frames: int) -> list:
    """Everything the report warns about, in this order: the lens model, the exposure, the
    coverage, the poses, and too many photos skipped."""
    skipped, n_photos = parts.posed.skipped, len(parts.detected.paths)
    exposure = exposure_warning(parts.agreement)
    warnings = list(parts.images.warnings) + ([exposure] if exposure else [])
    warnings += _coverage_warnings(parts.layout.coverage, len(parts.posed.frames), min_frames)
    warnings += _outlier_warnings(parts.posed.frames, parts.layout.c2ws)
    warnings += _pose_warnings(parts.posed)
    if skipped and len(skipped) > n_photos / 3:
        warnings.append(f"{len(skipped)} of {n_photos} photos skipped")
    return warnings


def dataset_arrays(parts: CaptureParts) -> dict:
    """The npz arrays of the dataset (see :mod:`toolkit.calibration.capture` for the keys)."""
    images, lay = parts.images.images, parts.layout
    K = parts.images.K
    W, H = parts.images.size
    return {
        "images_train": np.stack([images[i] for i in lay.train]).astype(np.uint8),
        "c2ws_train": lay.c2ws[lay.train].astype(np.float32),
        "images_val": (np.stack([images[i] for i in lay.val]).astype(np.uint8) if lay.val
                       else np.zeros((0, H, W, 3), np.uint8)),
        "c2ws_val": (lay.c2ws[lay.val] if lay.val else np.zeros((0, 4, 4))).astype(np.float32),
        "c2ws_test": np.asarray(lay.c2ws_test, dtype=np.float32),
        "focal": np.float32(K[0, 0]),
        "K": K.astype(np.float32),
        "near": np.float32(lay.near),
        "far": np.float32(lay.far),
        "aabb": np.asarray(lay.box["aabb"], dtype=np.float32),
        # a real capture sees the floor and the room beyond any box: models learn the room as a
        # contracted voxel field and the floor (the tag's plane) as a texture (benchmarks/results/capture_mouse_history.md)
        "background_model": np.array("room"),
        # phone photos differ in exposure and carry their tag's pose error: a view-dependent term
        # fits those instead of the scene (benchmarks/results/capture_mouse_history.md)
        "view_dependence": np.array(False),
        # and the fast model's grids learn at 0.3 of its lr: at the preset's, the val PSNR peaks
        # early and falls while the grids fit those differences (benchmarks/results/capture_mouse_history.md)
        "grid_lr_scale": np.float32(0.3),
    }


def _rounded(value, digits: int):
    """``value`` rounded, None where there is none (a frame posed without a tag: NaN or None)."""
    return None if value is None or not np.isfinite(value) else round(float(value), digits)


def _frame_reports(posed: PosedFrames, lay: SceneLayout) -> list:
    """One entry per frame: its split, pose quality, tag, coverage angles and camera-to-world."""
    split_of = {i: "train" for i in lay.train}
    split_of.update({i: "val" for i in lay.val})
    cov = lay.coverage
    return [{
        "file": f.file,
        "split": split_of[i],
        "reprojection_error_px": _rounded(f.pose.error_px, 4),
        "pose_ambiguity": _rounded(f.pose.ambiguity, 4),
        "flip_corrected": bool(f.flip_corrected),
        "tag_side_px": _rounded(f.tag_side_px, 1),
        "tags_used": f.n_tags,
        "sharpness": _rounded(f.record["sharpness"], 3),
        "azimuth_deg": cov["azimuth_deg"][i],
        "elevation_deg": cov["elevation_deg"][i],
        "distance": round(float(lay.distances[i]), 5),
        "c2w_opencv": np.round(f.pose.c2w, 6).tolist(),
        "c2w_opengl": np.round(f.pose.c2w @ GL_FLIP, 6).tolist(),
    } for i, f in enumerate(posed.frames)]


def _conventions(tag: TagSettings) -> dict:
    world = ("tag frame: origin at the tag centre, x right / y up along the printed tag, z out of the paper"
             if tag.board is None else "the board's frame (its layout file's coordinates), z out of the paper")
    return {"world": world,
            "c2w": "npz c2ws use OpenCV camera axes (x right, y down, z forward); c2w_opengl = c2w_opencv @ "
                   "diag(1, -1, -1, 1)",
            "pixels": "K uses pixel centres at +0.5"}


def _tag_entry(tag: TagSettings) -> dict:
    if tag.board is None:
        return {"id": tag.tag_id, "size_m": tag.tag_size, "dictionary": tag.dictionary}
    return {"board_ids": sorted(int(k) for k in tag.board), "dictionary": tag.dictionary,
            "posed_from": "every visible tag of the board (solve_board_pose)"}


def _undistortion_entry(im: PackagedImages) -> dict:
    ucam, validity = im.undistorted, im.validity
    return {
        "undistorted": ucam is not None,
        "alpha": im.alpha if ucam is not None else None,
        "work_size": list(im.work_size),
        "K_work": np.round(im.K_work, 4).tolist(),
        "valid_fraction": round(ucam["valid_fraction"], 4) if ucam is not None else 1.0,
        "model_valid_radius_px": round(validity["valid_radius_px"], 1) if validity is not None else None,
        "model_covers_frame": validity["covers_frame"] if validity is not None else True,
    }


def _timing(parts: CaptureParts, started: float) -> dict:
    n_photos = len(parts.detected.paths)
    return {"detect": round(parts.detected.seconds / n_photos, 4),
            "pose": round(parts.posed.seconds / max(1, len(parts.detected.records)), 5),
            "undistort_resize": round(parts.images.seconds / len(parts.posed.frames), 4),
            "total": round((time.perf_counter() - started) / n_photos, 4)}


def capture_report(parts: CaptureParts, tag: TagSettings, split: SplitSettings, warnings: list,
                   started: float) -> dict:
    """The JSON-ready capture report (format ``toolkit-capture-report-v1``); ``started`` is the
    ``time.perf_counter()`` the capture began at (for the timings per photo)."""
    det, posed, lay, im = parts.detected, parts.posed, parts.layout, parts.images
    errors = [f.pose.error_px for f in posed.frames if np.isfinite(f.pose.error_px)] or [float("nan")]
    return {
        "format": "toolkit-capture-report-v1",
        "conventions": _conventions(tag),
        "tag": _tag_entry(tag),
        "camera": {"K_photo": det.camera.K.tolist(), "dist": det.camera.dist.tolist(), "photo_size": list(det.size)},
        "undistortion": _undistortion_entry(im),
        "scene_box": lay.box,
        # each photo against its nearest neighbour on the floor, warped through z = 0 (toolkit.calibration.consistency)
        "photo_agreement": parts.agreement,
        "max_error_rule": {"floor_px": round(posed.floor_px, 3), "fraction_of_tag_side": round(posed.fraction_of_side, 5),
                           **{k: v for k, v in posed.rule.items() if k.endswith("_from")}},
        "image_size": list(im.size),
        "K": im.K.tolist(),
        "focal": float(im.K[0, 0]),
        "n_photos": len(det.paths),
        "n_frames": len(posed.frames),
        "n_train": len(lay.train),
        "n_val": len(lay.val),
        "n_test": int(split.n_test),
        "frames": _frame_reports(posed, lay),
        "skipped": posed.skipped,
        "reprojection_error_px": {"mean": _rounded(np.mean(errors), 4), "max": _rounded(np.max(errors), 4)},
        "coverage": {k: v for k, v in lay.coverage.items() if k not in ("azimuth_deg", "elevation_deg")},
        "center": list(split.center),
        "near": float(lay.near),
        "far": float(lay.far),
        "warnings": warnings,
        "timing_s_per_photo": _timing(parts, started),
    }
