"""Camera calibration from photos of ArUco tags (``cv2.calibrateCamera``).

Pixel convention: the toolkit's (centres at +0.5) everywhere in this module's inputs and outputs;
:func:`calibrate_camera` converts to OpenCV's integer-centre convention right before
``cv2.calibrateCamera`` (corners - 0.5) and back right after it (cx, cy + 0.5). A camera.json
therefore holds K in the toolkit convention, at the photos' full resolution (EXIF orientation
applied).
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from typing import Sequence

import cv2
import numpy as np

from ..cameras import K_from_opencv, pixels_to_opencv
from .board import grid_board, infer_board, tag_object_points
from .camera_io import CAMERA_FORMAT
from .detection import TagDetection, get_dictionary
from .photos import _common_size, detect_in_photos, list_images

__all__ = ["CalibrationResult", "calibrate_camera", "calibrate_photos"]


@dataclass
class CalibrationResult:
    """Intrinsics from :func:`calibrate_camera`.

    Attributes:
        K: ``(3, 3)`` toolkit-convention intrinsics at ``image_size``.
        dist: ``(5,)`` OpenCV distortion ``(k1, k2, p1, p2, k3)``.
        image_size: ``(width, height)``.
        rms: reprojection RMS over all used corners, pixels.
        view_errors: RMS per view (one per photo with a board; one per photo over its tags otherwise).
        rvecs, tvecs: per-view extrinsics from OpenCV (w2c axis-angle and translation).

    Example:
        >>> r = CalibrationResult(np.eye(3), np.zeros(5), (4, 3), 0.1, [0.1])
        >>> r.image_size
        (4, 3)
    """

    K: np.ndarray
    dist: np.ndarray
    image_size: tuple
    rms: float
    view_errors: list
    rvecs: list = field(default_factory=list, repr=False)
    tvecs: list = field(default_factory=list, repr=False)
    dropped_tags: list = field(default_factory=list)


def _views(detections, tag_size, board):
    """Object/image point sets for calibrateCamera; returns (obj, img, owner photo index, tag ids per view)."""
    obj, img, owner, tags = [], [], [], []
    for i, dets in enumerate(detections):
        if board is not None:
            used = [d for d in dets if d.tag_id in board]
            if not used:
                continue
            obj.append(np.concatenate([board[d.tag_id] for d in used]).astype(np.float32))
            img.append(pixels_to_opencv(np.concatenate([d.corners for d in used])).astype(np.float32))
            owner.append(i)
            tags.append([d.tag_id for d in used])
        else:
            for d in dets:
                obj.append(tag_object_points(tag_size).astype(np.float32))
                img.append(pixels_to_opencv(d.corners).astype(np.float32))
                owner.append(i)
                tags.append([d.tag_id])
    return obj, img, owner, tags


def calibrate_camera(
    detections: Sequence[Sequence[TagDetection]],
    image_size: tuple,
    tag_size: float | None = None,
    board: dict | None = None,
    fix_k3: bool = True,
    reject_outliers: bool = True,
) -> CalibrationResult:
    """Run ``cv2.calibrateCamera`` on tag corners.

    Without ``board``, each detected tag is its own planar target of side ``tag_size`` (its four
    corners; any number of tags per photo). With ``board`` (``{tag_id: (4, 3) corners}``, e.g. from
    :func:`grid_board`), all the board's tags in a photo form one target, which constrains the
    intrinsics much better. Corners whose reprojection error exceeds ``max(2 px, 5 x median)``
    (misdetections) are dropped and the calibration is run again when ``reject_outliers``.

    Args:
        detections: per photo, its :class:`TagDetection` list (toolkit pixel convention).
        image_size: ``(width, height)`` of the photos.
        fix_k3: keep ``k3 = 0`` (recommended unless the lens is very wide).

    Returns:
        :class:`CalibrationResult`; ``view_errors[i]`` is photo ``i``'s RMS (NaN if it had no tag).

    Example:
        >>> from toolkit.calibration.synthetic import project_points, random_poses
        >>> K = np.array([[300.0, 0, 160], [0, 300, 120], [0, 0, 1]])
        >>> board = grid_board(3, 3, 0.04, 0.01)
        >>> dets = [[TagDetection(t, project_points(c, K, np.zeros(5), p)) for t, c in board.items()]
        ...         for p in random_poses(6, seed=2)]
        >>> r = calibrate_camera(dets, (320, 240), board=board)
        >>> r.K.round(1)[0], r.rms < 1e-3
        (array([300.,   0., 160.]), True)
    """
    if not (isinstance(image_size, (tuple, list)) and len(image_size) == 2 and all(int(v) > 0 for v in image_size)):
        raise ValueError(f"image_size must be (width, height), got {image_size!r}")
    if board is None and not (isinstance(tag_size, (int, float)) and tag_size > 0):
        raise ValueError(f"tag_size must be a positive number of metres when no board is given, got {tag_size!r}")
    if board is not None and (not isinstance(board, dict) or not board):
        raise ValueError("board must be a non-empty {tag_id: (4, 3) corners} dict")
    detections = [list(d) for d in detections]
    obj, img, owner, tags = _views(detections, tag_size, board)
    min_views = 3 if board is not None else 6
    if len(obj) < min_views:
        raise ValueError(
            f"detections: only {len(obj)} usable target views; calibration needs at least {min_views} "
            f"({'photos showing the board' if board is not None else 'tag detections'})")
    width, height = int(image_size[0]), int(image_size[1])
    flags = cv2.CALIB_FIX_K3 if fix_k3 else 0
    crit = (cv2.TERM_CRITERIA_COUNT + cv2.TERM_CRITERIA_EPS, 200, 1e-12)
    dropped = []

    def run(obj, img):
        return cv2.calibrateCamera(obj, img, (width, height), None, None, flags=flags, criteria=crit)

    rms, Kc, dist, rvecs, tvecs = run(obj, img)
    if reject_outliers:
        errs = []
        for o, p, r, t in zip(obj, img, rvecs, tvecs):
            proj, _ = cv2.projectPoints(o, r, t, Kc, dist)
            errs.append(np.linalg.norm(proj.reshape(-1, 2) - p.reshape(-1, 2), axis=1))
        allerr = np.concatenate(errs)
        thr = max(2.0, 5.0 * float(np.median(allerr)))
        if (allerr > thr).any():
            obj2, img2, owner2, tags2 = [], [], [], []
            for o, p, e, ow, tg in zip(obj, img, errs, owner, tags):
                # drop whole tags (4 corners) with a bad corner
                keep_tag = [(e[4 * k:4 * k + 4] <= thr).all() for k in range(len(tg))]
                for k, ok in enumerate(keep_tag):
                    if not ok:
                        dropped.append({"photo": ow, "tag_id": int(tg[k]), "error_px": float(e[4 * k:4 * k + 4].max())})
                if any(keep_tag):
                    m = np.repeat(np.array(keep_tag), 4)
                    obj2.append(o[m]); img2.append(p[m]); owner2.append(ow)
                    tags2.append([t for t, ok in zip(tg, keep_tag) if ok])
            if len(obj2) >= min_views:
                obj, img, owner, tags = obj2, img2, owner2, tags2
                rms, Kc, dist, rvecs, tvecs = run(obj, img)
    # per-photo RMS
    sq = np.zeros(len(detections)); cnt = np.zeros(len(detections))
    for o, p, r, t, ow in zip(obj, img, rvecs, tvecs, owner):
        proj, _ = cv2.projectPoints(o, r, t, Kc, dist)
        e2 = ((proj.reshape(-1, 2) - p.reshape(-1, 2)) ** 2).sum(1)
        sq[ow] += e2.sum(); cnt[ow] += len(e2)
    with np.errstate(invalid="ignore", divide="ignore"):
        view_errors = np.sqrt(sq / cnt)
    K = K_from_opencv(Kc)
    return CalibrationResult(K, np.asarray(dist, dtype=np.float64).reshape(-1)[:5], (width, height), float(rms),
                             [float(v) for v in view_errors], list(rvecs), list(tvecs), dropped)


def calibrate_photos(
    photos,
    tag_size: float | None = None,
    dictionary: str = "DICT_4X4_50",
    board: dict | None = None,
    max_side: int | None = 2000,
    min_sharpness: float = 0.1,
    fix_k3: bool = True,
    progress: bool = False,
    infer_layout: bool = True,
) -> dict:
    """Calibrate from photo files or folders: detect, calibrate, and describe the result.

    Without ``board``, every tag is first its own 4-corner target; then, when ``infer_layout`` and
    the photos show several tags together, the tags are assumed to lie on one rigid flat sheet,
    its layout is inferred (:func:`infer_board`) and the calibration is run again with it (kept
    only if its RMS stays below ``max(1 px, 3 x`` the per-tag RMS)). On the synthetic set this
    takes the principal-point error from about 8 px to about 0.5 px. Pass ``infer_layout=False``
    for tags that are not on one sheet.

    Returns:
        the camera.json content (see :func:`save_camera`): ``K`` (3x3, toolkit convention, full
        resolution), ``dist``, ``image_size`` ``[W, H]``, ``rms_px``, ``photos`` (per photo: file,
        tags, rms_px), ``skipped`` (file, reason), ``dictionary``, timings.

    Raises:
        ValueError: no photo, or no usable photo (with the reasons).

    Example:
        >>> calibrate_photos([], tag_size=0.05)
        Traceback (most recent call last):
        ...
        ValueError: photos: no image files given
    """
    paths = list_images(photos)
    if not paths:
        raise ValueError("photos: no image files given")
    if board is None and not (isinstance(tag_size, (int, float)) and tag_size > 0):
        raise ValueError(f"tag_size must be a positive number of metres, got {tag_size!r}")
    get_dictionary(dictionary)
    t0 = time.perf_counter()
    records, skipped = detect_in_photos(paths, dictionary, max_side, min_sharpness, progress=progress)
    t1 = time.perf_counter()
    size, records = _common_size(records, skipped)
    if board is not None:
        for r in list(records):
            if not any(d.tag_id in board for d in r["detections"]):
                records.remove(r)
                skipped.append({"file": r["file"], "reason": "none of its tags belongs to the board"})
    min_needed = 3 if board is not None else 2
    if len(records) < min_needed:
        why = "; ".join(f"{s['file']}: {s['reason']}" for s in skipped[:5])
        raise ValueError(f"photos: {len(records)} usable photo(s) out of {len(paths)}, calibration needs at least "
                         f"{min_needed}" + (f" (skipped: {why})" if why else ""))
    dets = [r["detections"] for r in records]
    try:
        res = calibrate_camera(dets, size, tag_size=tag_size, board=board, fix_k3=fix_k3)
    except ValueError as exc:
        raise ValueError(f"photos: {exc}") from None
    target = "board" if board is not None else "per-tag"
    inferred = None
    if board is None and infer_layout and sum(len(d) >= 2 for d in dets) >= 3:
        try:
            cand, res2 = None, None
            K_i, d_i = res.K, res.dist
            for _ in range(2):
                cand = infer_board(dets, K_i, d_i, float(tag_size))
                if len(cand) < 2:
                    break
                res2 = calibrate_camera(dets, size, board=cand, fix_k3=fix_k3)
                K_i, d_i = res2.K, res2.dist
            if res2 is not None and res2.rms < max(1.0, 3.0 * res.rms) and len(cand) >= 2:
                res, target, inferred = res2, "inferred-board", cand
        except ValueError:
            pass
    t2 = time.perf_counter()
    per_photo = []
    for r, e in zip(records, res.view_errors):
        per_photo.append({"file": r["file"], "tags": [d.tag_id for d in r["detections"]],
                          "rms_px": None if not np.isfinite(e) else round(e, 4), "sharpness": round(r["sharpness"], 3)})
    dropped = [{"file": records[d["photo"]]["file"], "tag_id": d["tag_id"], "error_px": round(d["error_px"], 2)}
               for d in res.dropped_tags]
    n = len(paths)
    return {
        "format": CAMERA_FORMAT,
        "pixel_convention": "pixel centres at +0.5 (pixel (i, j) covers [i, i+1] x [j, j+1]); "
                            "OpenCV's cx, cy are these minus 0.5",
        "K": res.K.tolist(),
        "dist": res.dist.tolist(),
        "image_size": [int(size[0]), int(size[1])],
        "rms_px": round(res.rms, 4),
        "dictionary": dictionary if isinstance(dictionary, str) else str(dictionary),
        "tag_size": tag_size,
        "board": board is not None,
        "target": target,
        "photos": per_photo,
        "dropped_tags": dropped,
        "skipped": skipped,
        **({"inferred_board": {str(k): np.round(v, 6).tolist() for k, v in inferred.items()}} if inferred else {}),
        "timing_s_per_photo": {"detect": round((t1 - t0) / n, 4), "calibrate": round((t2 - t1) / n, 4)},
    }


