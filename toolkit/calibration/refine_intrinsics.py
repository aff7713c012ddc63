"""Self-calibration over the calibration photos and the object photos' tags (``toolkit capture
--refine-intrinsics``): one bundle adjustment (``cv2.calibrateCameraExtended`` with
``CALIB_USE_INTRINSIC_GUESS``, seeded by camera.json) of the focal lengths, the principal point and
the distortion camera.json's model frees, over every calibration view (the sheet's tags as
``toolkit calibrate`` built them: its inferred layout, or each tag alone) and every object photo's
tag (its corners at the capture's tag size; one view each). The object photos' tags reach parts of
the frame the calibration sheet may never have; each such view adds the two constraints on the
intrinsics a planar homography carries.

Corners are in the toolkit convention (centres at +0.5) at camera.json's ``image_size``; object
photos of another size with the same aspect ratio are scaled to it.

Example:
    >>> views = CalibrationViews(obj=[], img=[], files=[])
    >>> views.n_corners
    0
"""

from __future__ import annotations

import os
from dataclasses import dataclass

import cv2
import numpy as np

from ..cameras import K_from_opencv, K_to_opencv, pixels_to_opencv
from .board import tag_object_points
from .calibrate import MODELS
from .photos import common_size, detect_in_photos, list_images
from .uncertainty import focal_uncertainty, intrinsics_std
from .undistort import distortion_validity

__all__ = ["CalibrationViews", "RefinedIntrinsics", "calibration_views", "object_views", "refine_intrinsics",
           "refined_camera", "refine_capture_camera"]

#: A tag is dropped from the joint fit (and the fit run again) when one of its corners reprojects
#: worse than ``max(OUTLIER_MIN_PX, OUTLIER_FACTOR x the median corner error)``, as ``toolkit calibrate`` does.
OUTLIER_MIN_PX = 2.0
OUTLIER_FACTOR = 5.0
#: A joint fit whose focal length moved by more than this fraction of camera.json's did not converge
#: (a seed whose distortion folds inside the frame sends the object tags' corners past the fold).
MAX_FOCAL_CHANGE = 0.25


@dataclass(frozen=True)
class CalibrationViews:
    """Planar target views for ``cv2.calibrateCamera``: per view its ``(n, 3)`` object points
    (``obj``, metres) and ``(n, 2)`` toolkit-convention pixel corners (``img``), and the photo each
    came from (``files``)."""

    obj: list
    img: list
    files: list

    @property
    def n_corners(self) -> int:
        """How many corners the views hold."""
        return int(sum(len(o) for o in self.obj))


def _board_of(camera: dict, name: str):
    """The calibration's target: ``(board or None, tag_size or None)`` as camera.json records it."""
    if camera.get("inferred_board"):
        return {int(k): np.asarray(v, dtype=np.float64) for k, v in camera["inferred_board"].items()}, None
    if camera.get("board"):
        raise ValueError(f"{name}: the camera was calibrated with --board, whose layout camera.json does not record; "
                         "recalibrate without --board to refine its intrinsics")
    size = camera.get("tag_size")
    if not (isinstance(size, (int, float)) and size > 0):
        raise ValueError(f"{name}: camera.json records no tag_size of its calibration sheet")
    return None, float(size)


def calibration_views(camera: dict, photos, progress: bool = False, name: str = "--calibration-photos") -> CalibrationViews:
    """The calibration's views, re-detected in ``photos`` (files and/or folders): only the photos
    camera.json lists (when it lists them), detected with its dictionary, posed on its target (the
    inferred sheet layout, or each tag of ``tag_size`` alone).

    Raises:
        ValueError: no photo, none camera.json was calibrated from, or photos of another size.

    Example:
        >>> calibration_views({"tag_size": 0.06, "image_size": (64, 48)}, [])
        Traceback (most recent call last):
        ...
        ValueError: --calibration-photos: no image files given
    """
    board, tag_size = _board_of(camera, name)
    paths = list_images(photos)
    if not paths:
        raise ValueError(f"{name}: no image files given")
    listed = {p["file"] for p in camera.get("photos", [])}
    if listed:
        paths = [p for p in paths if os.path.basename(p) in listed]
        if not paths:
            raise ValueError(f"{name}: none of its photos is one the camera was calibrated from ({len(listed)} listed)")
    records, skipped = detect_in_photos(paths, camera.get("dictionary", "DICT_4X4_50"), progress=progress)
    size, records = common_size(records, skipped)
    if size is not None and tuple(size) != tuple(camera["image_size"]):
        raise ValueError(f"{name}: the photos are {size[0]}x{size[1]}, the camera was calibrated at "
                         f"{camera['image_size'][0]}x{camera['image_size'][1]}")
    obj, img, files = [], [], []
    for r in records:
        dets = [d for d in r["detections"] if board is None or d.tag_id in board]
        if board is not None and dets:
            obj.append(np.concatenate([board[d.tag_id] for d in dets]))
            img.append(np.concatenate([d.corners for d in dets]))
            files.append(r["file"])
        elif board is None:
            for d in dets:
                obj.append(tag_object_points(tag_size)); img.append(np.asarray(d.corners)); files.append(r["file"])
    return CalibrationViews(obj=obj, img=img, files=files)


def object_views(frames, tag_size: float | None, board: dict | None, scale: float = 1.0) -> CalibrationViews:
    """One view per posed object photo (``frames``: :class:`~toolkit.calibration.capture_poses.Frame`):
    its tag's four corners at ``tag_size`` (with ``board``, every visible tag of the board), the
    pixel corners multiplied by ``scale`` (the camera's width over the photos').

    Example:
        >>> object_views([], 0.1, None).obj
        []
    """
    obj, img, files = [], [], []
    for f in frames:
        dets = f.record["detections"]
        if board is not None:
            dets = [d for d in dets if d.tag_id in board]
            obj.append(np.concatenate([np.asarray(board[d.tag_id], dtype=np.float64) for d in dets]))
        else:
            dets = dets[:1]
            obj.append(tag_object_points(float(tag_size)))
        img.append(np.concatenate([np.asarray(d.corners, dtype=np.float64) for d in dets]) * scale)
        files.append(f.file)
    return CalibrationViews(obj=obj, img=img, files=files)


@dataclass(frozen=True)
class RefinedIntrinsics:
    """The joint fit: ``K`` (toolkit convention) and ``dist`` at ``image_size``, their standard
    deviations (``K_std`` ``{fx, fy, cx, cy}``, ``dist_std``), the RMS over the calibration views'
    corners and over the object views' (``rms_calibration_px``, ``rms_object_px``), and the tags
    dropped as outliers (``dropped``: ``{"file", "error_px"}``)."""

    K: np.ndarray
    dist: np.ndarray
    K_std: dict
    dist_std: list
    image_size: tuple
    model: str
    rms_calibration_px: float
    rms_object_px: float
    n_calibration_views: int
    n_object_views: int
    dropped: list


def _fit(obj, img, size, K, dist, flags):
    """One ``calibrateCameraExtended`` run: ``(Kc, dist, std, per-corner errors per view)``."""
    crit = (cv2.TERM_CRITERIA_COUNT + cv2.TERM_CRITERIA_EPS, 200, 1e-12)
    o = [np.asarray(v, dtype=np.float32) for v in obj]
    p = [pixels_to_opencv(v).astype(np.float32) for v in img]
    try:
        _, Kc, d, rvecs, tvecs, std, _, _ = cv2.calibrateCameraExtended(o, p, size, K_to_opencv(K).copy(),
                                                                         dist.copy(), flags=flags, criteria=crit)
    except cv2.error as exc:
        raise ValueError(f"refine-intrinsics: the joint fit failed and did not converge "
                         f"({str(exc).strip().splitlines()[-1]})") from None
    errs = [np.linalg.norm(cv2.projectPoints(oo, r, t, Kc, d)[0].reshape(-1, 2) - pp.reshape(-1, 2), axis=1)
            for oo, pp, r, t in zip(o, p, rvecs, tvecs)]
    return Kc, np.asarray(d, dtype=np.float64).reshape(-1), np.asarray(std, dtype=np.float64).reshape(-1), errs


def _drop_outliers(views: list, errs: list) -> tuple:
    """The views without their outlier tags (4 corners each) and the dropped tags."""
    flat = np.concatenate(errs)
    thr = max(OUTLIER_MIN_PX, OUTLIER_FACTOR * float(np.median(flat)))
    kept, dropped = [], []
    for (o, p, f, group), e in zip(views, errs):
        keep = np.repeat([(e[k:k + 4] <= thr).all() for k in range(0, len(e), 4)], 4)
        dropped += [{"file": f, "error_px": round(float(e[k:k + 4].max()), 2)}
                    for k in range(0, len(e), 4) if not keep[k]]
        if keep.any():
            kept.append((o[keep], p[keep], f, group))
    return kept, dropped


def _check_converged(K0, K, dist, size) -> None:
    """Refuse a joint fit that ran away: the focal moved by more than :data:`MAX_FOCAL_CHANGE`, or
    the distortion folds inside the frame."""
    change = float(K[0, 0] / K0[0, 0] - 1)
    why = None
    if not abs(change) <= MAX_FOCAL_CHANGE:
        why = f"moved the focal length by {100 * change:+.0f} % ({K0[0, 0]:.1f} -> {K[0, 0]:.1f} px)"
    elif not distortion_validity(K, dist, *size)["covers_frame"]:
        why = "gave a distortion that folds back inside the frame"
    if why:
        raise ValueError(f"refine-intrinsics: the joint fit {why}: it did not converge (check that camera.json's "
                         "distortion covers the frame, covers_frame); capture without --refine-intrinsics")


def refine_intrinsics(camera: dict, calibration: CalibrationViews, objects: CalibrationViews) -> RefinedIntrinsics:
    """Refine ``camera``'s K and distortion (its ``distortion_model``'s free coefficients, seeded by
    its values) over the ``calibration`` and ``objects`` views in one bundle adjustment; tags with a
    corner over ``max(2 px, 5 x median)`` are dropped and the fit run again.

    Raises:
        ValueError: fewer than 3 views in all, or a fit that did not converge (the focal moved by more
            than :data:`MAX_FOCAL_CHANGE`, or the distortion folds inside the frame).

    Example:
        >>> from toolkit.calibration.synthetic import project_points, random_poses
        >>> K = np.array([[300.0, 0, 160], [0, 300, 120], [0, 0, 1]])
        >>> tag = tag_object_points(0.05)
        >>> views = CalibrationViews([tag] * 8, [project_points(tag, K, np.zeros(5), c) for c in random_poses(8)],
        ...                          ["a"] * 8)
        >>> cam = {"K": K * [[1.03], [1.03], [1]], "dist": np.zeros(5), "image_size": (320, 240), "distortion_model": "k1"}
        >>> r = refine_intrinsics(cam, views, CalibrationViews([], [], []))
        >>> round(float(r.K[0, 0]), 1), r.rms_calibration_px < 1e-3
        (300.0, True)
    """
    views = [(np.asarray(o, np.float64), np.asarray(p, np.float64), f, "cal")
             for o, p, f in zip(calibration.obj, calibration.img, calibration.files)]
    views += [(np.asarray(o, np.float64), np.asarray(p, np.float64), f, "obj")
              for o, p, f in zip(objects.obj, objects.img, objects.files)]
    if len(views) < 3:
        raise ValueError(f"refine-intrinsics: {len(views)} view(s), the joint fit needs at least 3")
    model = camera.get("distortion_model", "k1k2")
    flags = MODELS.get(model, MODELS["k1k2"]) | cv2.CALIB_USE_INTRINSIC_GUESS
    dist0 = np.zeros(8 if model == "rational" else 5)
    given = np.asarray(camera["dist"], dtype=np.float64).reshape(-1)[:dist0.size]
    dist0[:given.size] = given
    size = tuple(int(v) for v in camera["image_size"])
    K0 = np.asarray(camera["K"], dtype=np.float64)
    Kc, dist, std, errs = _fit([v[0] for v in views], [v[1] for v in views], size, K0, dist0, flags)
    _check_converged(K0, K_from_opencv(Kc), dist[:dist0.size], size)
    views, dropped = _drop_outliers(views, errs)
    if dropped:
        Kc, dist, std, errs = _fit([v[0] for v in views], [v[1] for v in views], size, K_from_opencv(Kc), dist, flags)

    def rms(group):
        e = [x for v, x in zip(views, errs) if v[3] == group]
        return float(np.sqrt(np.mean(np.concatenate(e) ** 2))) if e else float("nan")

    _check_converged(K0, K_from_opencv(Kc), dist[:dist0.size], size)
    spread = intrinsics_std(std, dist0.size)
    return RefinedIntrinsics(K=K_from_opencv(Kc), dist=dist[:dist0.size], K_std=spread["K_std"],
                             dist_std=spread["dist_std"], image_size=size, model=model,
                             rms_calibration_px=rms("cal"), rms_object_px=rms("obj"),
                             n_calibration_views=sum(v[3] == "cal" for v in views),
                             n_object_views=sum(v[3] == "obj" for v in views), dropped=dropped)


def refined_camera(camera: dict, refined: RefinedIntrinsics) -> dict:
    """camera.json content for the refined intrinsics: ``camera``'s fields with ``K``, ``dist``, their
    standard deviations, the focal's relative std and where the model is one-to-one replaced, the
    first fit's model comparison removed, and ``refinement`` (the K it started from and the fit's RMS).

    Example:
        >>> r = RefinedIntrinsics(np.diag([310.0, 310, 1]) + [[0, 0, 160], [0, 0, 120], [0, 0, 0]], np.zeros(5),
        ...                       {"fx": 1.0, "fy": 1.0, "cx": 1.0, "cy": 1.0}, [0.0] * 5, (320, 240), "k1",
        ...                       0.3, 0.2, 10, 5, [])
        >>> cam = refined_camera({"K": np.eye(3), "dist": np.zeros(5), "image_size": [320, 240]}, r)
        >>> cam["K"][0][0], cam["refinement"]["object_views"], cam["covers_frame"]
        (310.0, 5, True)
    """
    W, H = refined.image_size
    validity = distortion_validity(refined.K, refined.dist, W, H)
    out = {k: v for k, v in camera.items() if k not in ("model_selection", "warnings")}
    out.update(
        K=refined.K.tolist(), dist=refined.dist.tolist(), K_std=refined.K_std, dist_std=refined.dist_std,
        focal_rel_std=focal_uncertainty(refined.K, refined.K_std)["rel_std"],
        rms_px=round(refined.rms_calibration_px, 4), valid_radius=round(validity["valid_radius"], 5),
        valid_radius_px=round(validity["valid_radius_px"], 1), covers_frame=validity["covers_frame"],
        refinement={"K_before": np.asarray(camera["K"], dtype=np.float64).tolist(),
                    "K_std_before": camera.get("K_std"), "distortion_model": refined.model,
                    "rms_calibration_px": round(refined.rms_calibration_px, 4),
                    "rms_object_px": round(refined.rms_object_px, 4),
                    "calibration_views": refined.n_calibration_views, "object_views": refined.n_object_views,
                    "dropped_tags": refined.dropped})
    return out


def _pooled_rms(frames, scale: float = 1.0) -> float:
    """The RMS over every corner of the frames' tag poses (each frame's ``error_px`` is its corners' RMS)."""
    if not frames:
        return float("nan")
    return float(np.sqrt(np.mean([(scale * f.pose.error_px) ** 2 for f in frames])))


def refine_capture_camera(camera: dict, calibration_photos, detected, frames, tag, progress: bool = False) -> tuple:
    """The capture's step of ``--refine-intrinsics``: :func:`refine_intrinsics` over ``camera``'s
    calibration photos (re-detected in ``calibration_photos``) and the object photos' posed
    ``frames``, at camera.json's size. Returns ``(photo_camera, report)``: the refined
    :class:`~toolkit.calibration.capture_settings.PhotoCamera` scaled to the object photos' size
    (``detected.size``), and the report's entry (K before and after with their std, the object tags'
    RMS, the refined camera.json content under ``camera``).

    Example:
        >>> refine_capture_camera({"K": np.eye(3), "dist": np.zeros(5), "image_size": [64, 48]}, [], None, [], None)
        Traceback (most recent call last):
        ...
        ValueError: camera: camera.json records no tag_size of its calibration sheet
    """
    from .capture_settings import PhotoCamera

    _board_of(camera, "camera")
    cal = calibration_views(camera, calibration_photos, progress=progress)
    scale = float(camera["image_size"][0]) / float(detected.size[0])
    refined = refine_intrinsics(camera, cal, object_views(frames, tag.tag_size, tag.board, scale))
    K = refined.K.copy()
    K[:2] /= scale
    photo = PhotoCamera(K=K, dist=refined.dist, size=tuple(detected.size), rms_px=refined.rms_calibration_px / scale)
    K0 = np.asarray(camera["K"], dtype=np.float64)
    report = {"K_before": np.round(K0, 3).tolist(), "K_std_before": camera.get("K_std"),
              "dist_before": np.round(np.asarray(camera["dist"], dtype=np.float64), 5).tolist(),
              "K": np.round(refined.K, 3).tolist(), "K_std": refined.K_std, "dist": np.round(refined.dist, 5).tolist(),
              "focal_change": round(float(refined.K[0, 0] / K0[0, 0] - 1), 5),
              "image_size": list(refined.image_size), "distortion_model": refined.model,
              "rms_calibration_px": round(refined.rms_calibration_px, 4),
              "rms_object_joint_px": round(refined.rms_object_px, 4),
              "object_tag_rms_before_px": round(_pooled_rms(frames, scale), 4),
              "calibration_views": refined.n_calibration_views, "object_views": refined.n_object_views,
              "dropped_tags": refined.dropped, "camera": refined_camera(camera, refined)}
    return photo, report
