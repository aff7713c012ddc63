"""The first phases of a capture (:func:`~toolkit.calibration.capture.capture_dataset`): detect the
tag in every photo (:func:`detect_photos`), pose each photo from it and drop the poses that cannot be
right (:func:`pose_frames`), and replace flipped single-tag poses by their mirrored solution
(:func:`repair_flips`).

A pose is the camera-to-world of the photo (OpenCV axes) in the tag's frame (origin at its centre,
z out of the paper), or with a board in the board's frame. Every photo left out is named in
``skipped`` with its reason.

Example:
    >>> from toolkit.calibration.capture_settings import PhotoCamera, TagSettings
    >>> cam = PhotoCamera(K=np.eye(3), dist=np.zeros(5), size=(64, 48))
    >>> detect_photos([], cam, TagSettings(tag_size=0.1)).records
    []
"""

from __future__ import annotations

import os
import time
from dataclasses import dataclass, field, replace

import numpy as np

from .._checks import check_not_empty
from .capture_settings import PhotoCamera, TagSettings
from .photos import common_size, detect_in_photos
from .poses import TagPose, correct_flips, solve_board_pose, solve_tag_pose

__all__ = ["DetectedPhotos", "Frame", "PosedFrames", "detect_photos", "pose_frames", "repair_flips"]

#: The bar's floor is this many times the calibration's reprojection RMS per corner (scaled to the
#: photos' size). A 4-corner pose leaves 2 of its 8 coordinates as residual: under corner noise of
#: sigma per coordinate (a calibration's RMS is about sigma x sqrt(2)) its RMS is sigma x sqrt(chi2_2) / 2,
#: over this floor with a probability of about exp(-16).
NOISE_FACTOR = 2.0
#: The noise floor never goes below this (px): a detected corner is good to about a tenth of a pixel
#: at best, so a pose RMS under it says nothing against the pose, however clean the calibration was.
MIN_FLOOR_PX = 0.25
#: The bar's share of the tag's side is the median of the frames' reprojection RMS over their tag's
#: side plus this many robust standard deviations (1.4826 x the median absolute deviation).
SPREAD_K = 5.0
#: Below this many solved frames the spread is not measured and the share is :data:`DEFAULT_FRACTION`.
MIN_SPREAD_FRAMES = 5
#: The floor (px at 1000+ px photos, scaled down for smaller ones) when the camera records no RMS.
DEFAULT_FLOOR_PX = 2.0
DEFAULT_FRACTION = 0.015


@dataclass(frozen=True)
class DetectedPhotos:
    """The photos with the tag found: ``paths`` (every photo given, in capture order), ``records``
    (:func:`~toolkit.calibration.photos.detect_in_photos` records of the usable photos, all of one
    size), ``skipped`` (``{"file", "reason"}`` of the others), ``size`` (the photos' ``(W, H)``, None
    when no photo is usable), ``camera`` (K scaled to the photos' size) and ``seconds`` (detection)."""

    paths: list
    records: list
    skipped: list
    size: tuple | None
    camera: PhotoCamera
    seconds: float


@dataclass(frozen=True)
class Frame:
    """A posed photo: its detection ``record``, ``pose`` (:class:`~toolkit.calibration.poses.TagPose`),
    the tags' median side in pixels, how many tags posed it, and whether its flip was repaired."""

    record: dict
    pose: TagPose
    tag_side_px: float
    n_tags: int
    flip_corrected: bool = False

    @property
    def file(self) -> str:
        """The photo's file name."""
        return self.record["file"]


@dataclass(frozen=True)
class PosedFrames:
    """The posed ``frames`` in capture order, every photo ``skipped`` so far (in capture order),
    ``floor_px`` (the reprojection bar's floor at the photos' size), ``seconds`` (posing), the
    files whose flipped pose was replaced (``flipped``, by :func:`repair_flips`), the bar's share of
    the tag's side (``fraction_of_side``) and ``rule`` (both terms and where they come from)."""

    frames: list
    skipped: list
    floor_px: float
    seconds: float
    flipped: tuple = ()
    fraction_of_side: float = DEFAULT_FRACTION
    rule: dict = field(default_factory=dict)


def _camera_at_size(camera: PhotoCamera, size, records, skipped) -> tuple:
    """The camera scaled to photos of ``size`` (same aspect ratio: exact in the +0.5 convention), and
    the records it can pose; at another aspect ratio no record, each skipped with its reason."""
    if size is None or size == camera.size:
        return camera, records
    cam_w, cam_h = camera.size
    if abs(size[0] / size[1] - cam_w / cam_h) < 1e-3:
        K = camera.K.copy()
        K[:2] *= size[0] / cam_w
        rms = None if camera.rms_px is None else camera.rms_px * size[0] / cam_w
        return PhotoCamera(K=K, dist=camera.dist, size=tuple(size), rms_px=rms), records
    for r in records:
        skipped.append({"file": r["file"], "reason": f"image size {size[0]}x{size[1]} does not match the "
                                                     f"camera's {cam_w}x{cam_h} (other aspect ratio / rotated)"})
    return camera, []


def detect_photos(paths, camera: PhotoCamera, tag: TagSettings, progress: bool = False) -> DetectedPhotos:
    """Detect ``tag``'s tags in every photo of ``paths`` and keep the photos of the most common size,
    with ``camera``'s K scaled to it (photos of another aspect ratio are skipped).

    Example:
        >>> from toolkit.calibration.capture_settings import PhotoCamera, TagSettings
        >>> cam = PhotoCamera(K=np.eye(3), dist=np.zeros(5), size=(64, 48))
        >>> detect_photos([], cam, TagSettings(tag_size=0.1)).size is None
        True
    """
    paths = list(paths)
    t0 = time.perf_counter()
    records, skipped = detect_in_photos(paths, tag.dictionary, tag.max_side, tag.min_sharpness,
                                        tag_ids=tag.wanted_ids, progress=progress)
    seconds = time.perf_counter() - t0
    size, records = common_size(records, skipped)
    camera, records = _camera_at_size(camera, size, records, skipped)
    return DetectedPhotos(paths=paths, records=records, skipped=skipped, size=size, camera=camera, seconds=seconds)


def _solve_pose(record, tag: TagSettings, camera: PhotoCamera) -> TagPose:
    """The photo's pose from every visible tag of the board, or from the one tag."""
    dets = record["detections"]
    if tag.board is not None:
        return solve_board_pose(dets, tag.board, camera.K, camera.dist)
    return solve_tag_pose(dets[0].corners, camera.K, camera.dist, float(tag.tag_size))




def _bar_rule(solved, tag: TagSettings, camera: PhotoCamera, size) -> dict:
    """The reprojection bar ``max(floor_px, fraction_of_tag_side x side)`` and where each term comes
    from: the floor from ``--max-error``, else the camera's corner noise (:data:`NOISE_FACTOR` x its
    calibration RMS), else :data:`DEFAULT_FLOOR_PX`; the share from ``--max-error-frac``, else the
    spread of this capture's own relative errors (``median + SPREAD_K x 1.4826 x MAD`` of RMS / side)."""
    scale = min(1.0, max(size) / 1000.0) if size is not None else 1.0
    if tag.max_error_px is not None:
        floor, floor_from = tag.max_error_px * scale, "--max-error"
    elif camera.rms_px is not None:
        floor = max(MIN_FLOOR_PX, NOISE_FACTOR * camera.rms_px)
        floor_from = f"{NOISE_FACTOR:g} x the calibration's RMS per corner (at least {MIN_FLOOR_PX:g} px)"
    else:
        floor, floor_from = DEFAULT_FLOOR_PX * scale, "default (the camera records no calibration RMS)"
    rho = np.array([pose.error_px / side for _, pose, side, _ in solved if pose.c2w[2, 3] > 0])
    if tag.max_error_frac is not None:
        frac, frac_from = tag.max_error_frac, "--max-error-frac"
    elif len(rho) >= MIN_SPREAD_FRAMES:
        med = float(np.median(rho))
        frac = med + SPREAD_K * 1.4826 * float(np.median(np.abs(rho - med)))
        frac_from = f"median + {SPREAD_K:g} x 1.4826 x MAD of the {len(rho)} frames' RMS / tag side"
    else:
        frac, frac_from = DEFAULT_FRACTION, f"default (fewer than {MIN_SPREAD_FRAMES} frames to measure a spread)"
    return {"floor_px": float(floor), "fraction_of_tag_side": float(frac), "floor_from": floor_from,
            "fraction_from": frac_from}


def _rejection(pose: TagPose, n_tags: int, side_px: float, floor_px: float, frac: float) -> str | None:
    """Why a pose cannot be right (its reprojection error is over the bar, or the camera is below
    the tag's plane), or None."""
    bar = max(floor_px, frac * side_px)
    if pose.error_px > bar:
        what = f"the {n_tags} tags' corners" if n_tags > 1 else "the tag"
        return (f"reprojection error of {what} {pose.error_px:.2f} px > {bar:.2f} px (max({floor_px:.2f} px, "
                f"{frac:.3g} x the tag's {side_px:.0f} px side): misdetected, blurred or bent tag)")
    if pose.c2w[2, 3] <= 0:
        return "camera below the tag's plane (flipped pose)"
    return None


def _none_usable(skipped, n_photos: int, tag: TagSettings) -> str:
    """The error's text when no photo could be posed: the first photos' reasons."""
    why = "; ".join(f"{s['file']}: {s['reason']}" for s in skipped[:8])
    more = f" (and {len(skipped) - 8} more)" if len(skipped) > 8 else ""
    return f"no usable photo among {n_photos} (tag {tag.tag_id} of {tag.dictionary}): {why}{more}"


def pose_frames(detected: DetectedPhotos, tag: TagSettings) -> PosedFrames:
    """Pose every detected photo and keep the poses that can be right: reprojection RMS within
    ``max(floor, fraction x the tag's side)`` and the camera above the tag's plane. The floor is
    the camera's own corner noise (:data:`NOISE_FACTOR` x its calibration RMS at the photos' size;
    ``tag.max_error_px``, scaled down for photos under 1000 px, when given), the fraction the spread
    of this capture's own errors relative to the tag's side (``median + SPREAD_K x 1.4826 x MAD``;
    ``tag.max_error_frac`` when given): a noisier camera, a bent tag or a lens model that fits the
    photos worse widen the bar by as much as they raise every frame's error, a misdetection stands out.

    Raises:
        ValueError: no photo could be posed (with every photo's reason).

    Example:
        >>> from toolkit.calibration.capture_settings import PhotoCamera, TagSettings
        >>> cam = PhotoCamera(K=np.eye(3), dist=np.zeros(5), size=(64, 48))
        >>> skipped = [{"file": "a.jpg", "reason": "blurry"}]
        >>> pose_frames(DetectedPhotos(["a.jpg"], [], skipped, None, cam, 0.0), TagSettings(tag_size=0.1))
        Traceback (most recent call last):
        ...
        ValueError: photos: no usable photo among 1 (tag 0 of DICT_4X4_50): a.jpg: blurry
    """
    t0 = time.perf_counter()
    frames, skipped, solved = [], list(detected.skipped), []
    for r in detected.records:
        dets = r["detections"]
        try:
            solved.append((r, _solve_pose(r, tag, detected.camera), float(np.median([d.side_px() for d in dets])),
                           len(dets)))
        except ValueError as exc:
            skipped.append({"file": r["file"], "reason": f"pose failed: {exc}"})
    rule = _bar_rule(solved, tag, detected.camera, detected.size)
    for r, pose, side_px, n_tags in solved:
        reason = _rejection(pose, n_tags, side_px, rule["floor_px"], rule["fraction_of_tag_side"])
        if reason is not None:
            skipped.append({"file": r["file"], "reason": reason})
            continue
        frames.append(Frame(record=r, pose=pose, tag_side_px=side_px, n_tags=n_tags))
    seconds = time.perf_counter() - t0
    order = {os.path.basename(p): i for i, p in enumerate(detected.paths)}
    skipped.sort(key=lambda s: order.get(s["file"], 0))
    check_not_empty("photos", frames, _none_usable(skipped, len(detected.paths), tag))
    frames.sort(key=lambda f: order[f.file])
    return PosedFrames(frames=frames, skipped=skipped, floor_px=rule["floor_px"], seconds=seconds,
                       fraction_of_side=rule["fraction_of_tag_side"], rule=rule)


def repair_flips(posed: PosedFrames, tag: TagSettings, camera: PhotoCamera) -> PosedFrames:
    """Replace a frame's pose by IPPE's mirrored solution when that one agrees with the neighbouring
    frames and the chosen one does not (:func:`~toolkit.calibration.poses.correct_flips`); single-tag
    poses with ``tag.fix_flips`` only, else ``posed`` unchanged.

    Example:
        >>> from toolkit.calibration.capture_settings import TagSettings
        >>> posed = PosedFrames(frames=[], skipped=[], floor_px=2.0, seconds=0.0)
        >>> repair_flips(posed, TagSettings(tag_size=0.1, fix_flips=False), None) is posed
        True
    """
    if not tag.fix_flips or tag.board is not None:
        return posed
    frames = posed.frames
    bar = max(posed.floor_px, posed.fraction_of_side * float(np.median([f.tag_side_px for f in frames])))
    new_poses, idx = correct_flips([f.pose for f in frames], [f.record["detections"][0].corners for f in frames],
                                   camera.K, camera.dist, float(tag.tag_size), bar)
    fixed = list(frames)
    for i in idx:
        fixed[i] = replace(frames[i], pose=new_poses[i], flip_corrected=True)
    return replace(posed, frames=fixed, flipped=tuple(frames[i].file for i in idx))
