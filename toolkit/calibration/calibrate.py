"""Camera calibration from photos of ArUco tags (``cv2.calibrateCameraExtended``).

Pixel convention: the toolkit's (centres at +0.5) everywhere in this module's inputs and outputs;
:func:`calibrate_camera` converts to OpenCV's integer-centre convention right before
``cv2.calibrateCameraExtended`` (corners - 0.5) and back right after it (cx, cy + 0.5). A camera.json
therefore holds K in the toolkit convention, at the photos' full resolution (EXIF orientation
applied).
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from typing import Sequence

import cv2
import numpy as np

from .._checks import check_not_empty, check_positive_number
from ..cameras import K_from_opencv, K_to_opencv, pixels_to_opencv
from .board import grid_board, infer_board, refine_board, tag_object_points
from .camera_io import CAMERA_FORMAT
from .detection import TagDetection, get_dictionary
from .photos import common_size, detect_in_photos, duplicate_warning, list_images, unique_photos
from .uncertainty import MAX_FOCAL_STD, centre_offset, focal_uncertainty, intrinsics_std, tilt_check, view_tilts
from .undistort import distortion_validity
from .video import DEFAULT_MAX_FRAMES, extracted_frames

__all__ = ["MODELS", "CalibrationResult", "calibrate_camera", "held_out_error", "compare_models", "choose_model",
           "calibrate_photos", "calibrate_video", "calibrate_records"]


@dataclass
class CalibrationResult:
    """Intrinsics from :func:`calibrate_camera`.

    Attributes:
        K: ``(3, 3)`` toolkit-convention intrinsics at ``image_size``.
        dist: ``(5,)`` OpenCV distortion ``(k1, k2, p1, p2, k3)`` (``(8,)`` for the rational model).
        image_size: ``(width, height)``.
        rms: reprojection RMS over all used corners, pixels.
        view_errors: RMS per view (one per photo with a board; one per photo over its tags otherwise).
        rvecs, tvecs: per-view extrinsics from OpenCV (w2c axis-angle and translation).
        dropped_tags: tags rejected as outliers; model: the distortion model (:data:`MODELS`);
        view_owner: the photo index of each view.
        std_intrinsics: OpenCV's standard deviations of ``(fx, fy, cx, cy, k1, k2, p1, p2, k3, k4, k5, k6,
        s1..s4, taux, tauy)`` (zero for a fixed parameter); :func:`~toolkit.calibration.uncertainty.intrinsics_std`
        names them.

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
    model: str = "k1k2"
    view_owner: list = field(default_factory=list, repr=False)
    std_intrinsics: np.ndarray = field(default_factory=lambda: np.zeros(18), repr=False)


#: OpenCV flags of each distortion model a calibration can fit (k3 of the 5-term model fixed at 0
#: unless named; ``rational`` adds k3..k6: ``r (1 + k1 r^2 + k2 r^4 + k3 r^6) / (1 + k4 r^2 + k5 r^4 + k6 r^6)``).
MODELS = {
    "k1": cv2.CALIB_FIX_K2 | cv2.CALIB_FIX_K3,
    "k1k2": cv2.CALIB_FIX_K3,
    "k1k2k3": 0,
    "rational": cv2.CALIB_RATIONAL_MODEL,
}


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
    model: str | None = None,
    init: tuple | None = None,
) -> CalibrationResult:
    """Run ``cv2.calibrateCameraExtended`` on tag corners (the fit, its parameters' standard deviations
    and each view's RMS).

    Without ``board``, each detected tag is its own planar target of side ``tag_size`` (its four
    corners; any number of tags per photo). With ``board`` (``{tag_id: (4, 3) corners}``, e.g. from
    :func:`grid_board`), all the board's tags in a photo form one target, which constrains the
    intrinsics much better. Corners whose reprojection error exceeds ``max(2 px, 5 x median)``
    (misdetections) are dropped and the calibration is run again when ``reject_outliers``.

    Args:
        detections: per photo, its :class:`TagDetection` list (toolkit pixel convention).
        image_size: ``(width, height)`` of the photos.
        fix_k3: keep ``k3 = 0`` (recommended unless the lens is very wide).
        model: a distortion model of :data:`MODELS` (``"k1"``, ``"k1k2"``, ``"k1k2k3"``, ``"rational"``);
            overrides ``fix_k3``. Default: ``"k1k2"`` (``"k1k2k3"`` with ``fix_k3=False``).
        init: ``(K, dist)`` starting intrinsics (toolkit convention; only K is used, the distortion
            starts at 0); needed for a non-flat board
            (one is computed from the board flattened onto ``z = 0`` otherwise).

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
    model = model if model is not None else ("k1k2" if fix_k3 else "k1k2k3")
    if model not in MODELS:
        raise ValueError(f"model must be one of {', '.join(MODELS)}, got {model!r}")
    flags = MODELS[model]
    crit = (cv2.TERM_CRITERIA_COUNT + cv2.TERM_CRITERIA_EPS, 200, 1e-12)
    dropped = []
    planar = board is None or all(np.allclose(np.asarray(c)[:, 2], 0.0) for c in board.values())
    if init is None and not planar:
        flat = {k: np.c_[np.asarray(c)[:, :2], np.zeros(4)] for k, c in board.items()}
        r0 = calibrate_camera(detections, image_size, board=flat, model=model, reject_outliers=False)
        init = (r0.K, r0.dist)
    if init is not None:
        K0 = K_to_opencv(init[0])
        d0 = np.zeros(8 if model == "rational" else 5)  # K only: a fixed coefficient would keep its start value
        flags |= cv2.CALIB_USE_INTRINSIC_GUESS

    def run(obj, img):
        K_start, d_start = (K0.copy(), d0.copy()) if init is not None else (None, None)
        rms, Kc, dist, rvecs, tvecs, std, _, per_view = cv2.calibrateCameraExtended(
            obj, img, (width, height), K_start, d_start, flags=flags, criteria=crit)
        return rms, Kc, dist, rvecs, tvecs, std, per_view

    rms, Kc, dist, rvecs, tvecs, std, per_view = run(obj, img)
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
                rms, Kc, dist, rvecs, tvecs, std, per_view = run(obj, img)
    # per-photo RMS from OpenCV's per-view RMS (a photo may hold several views: one per tag)
    sq = np.zeros(len(detections)); cnt = np.zeros(len(detections))
    for o, e, ow in zip(obj, np.asarray(per_view, dtype=np.float64).reshape(-1), owner):
        sq[ow] += e * e * len(o); cnt[ow] += len(o)
    with np.errstate(invalid="ignore", divide="ignore"):
        view_errors = np.sqrt(sq / cnt)
    K = K_from_opencv(Kc)
    n_coef = 8 if model == "rational" else 5
    return CalibrationResult(K, np.asarray(dist, dtype=np.float64).reshape(-1)[:n_coef], (width, height), float(rms),
                             [float(v) for v in view_errors], list(rvecs), list(tvecs), dropped, model,
                             list(owner), np.asarray(std, dtype=np.float64).reshape(-1))


def held_out_error(detections, image_size, tag_size=None, board=None, model="k1k2", folds: int = 5,
                   init=None) -> float:
    """Reprojection RMS (pixels) on photos left out of the calibration, ``folds``-fold over the photos.

    Photo ``i`` is held out in fold ``i % folds``: the camera is calibrated on the other photos, then
    each held-out view's pose alone is fitted (``cv2.solvePnP`` + LM, intrinsics fixed) and its
    corners' errors are pooled. A model that bends to the calibration photos' noise, or extrapolates
    wildly, scores worse here than its training RMS suggests.

    Args:
        detections: per photo, its :class:`TagDetection` list; image_size ``(W, H)``; ``tag_size`` /
        ``board`` and ``model`` as for :func:`calibrate_camera`.

    Returns:
        the pooled RMS over every held-out corner, pixels.

    Example:
        >>> from toolkit.calibration.synthetic import project_points, random_poses
        >>> K = np.array([[300.0, 0, 160], [0, 300, 120], [0, 0, 1]])
        >>> board = grid_board(3, 3, 0.04, 0.01)
        >>> dets = [[TagDetection(t, project_points(c, K, np.zeros(5), p)) for t, c in board.items()]
        ...         for p in random_poses(8, seed=2)]
        >>> held_out_error(dets, (320, 240), board=board, folds=4) < 1e-3
        True
    """
    detections = [list(d) for d in detections]
    if not isinstance(folds, int) or folds < 2:
        raise ValueError(f"folds must be an integer >= 2, got {folds!r}")
    used = [i for i, d in enumerate(detections) if d]
    sq, cnt = 0.0, 0
    for f in range(folds):
        test = [i for k, i in enumerate(used) if k % folds == f]
        if not test:
            continue
        train = [d if i not in test else [] for i, d in enumerate(detections)]
        res = calibrate_camera(train, image_size, tag_size=tag_size, board=board, model=model, init=init)
        Kc = K_to_opencv(res.K)
        obj, img, _, _ = _views([detections[i] for i in test], tag_size, board)
        for o, p in zip(obj, img):
            ok, rvec, tvec = cv2.solvePnP(o, p, Kc, res.dist, flags=cv2.SOLVEPNP_IPPE if len(o) == 4 else
                                          cv2.SOLVEPNP_ITERATIVE)
            if not ok:
                continue
            rvec, tvec = cv2.solvePnPRefineLM(o, p, Kc, res.dist, rvec, tvec)
            proj, _ = cv2.projectPoints(o, rvec, tvec, Kc, res.dist)
            e2 = ((proj.reshape(-1, 2) - p.reshape(-1, 2)) ** 2).sum(1)
            sq += float(e2.sum())
            cnt += len(e2)
    if cnt == 0:
        raise ValueError("detections: no held-out view could be posed")
    return float(np.sqrt(sq / cnt))


def compare_models(detections, image_size, tag_size=None, board=None, models=("k1", "k1k2", "rational"),
                   folds: int = 5, init=None) -> list:
    """Fit each distortion model of ``models`` and describe it: training RMS, held-out error
    (:func:`held_out_error`), intrinsics, and where the model holds (:func:`distortion_validity`).

    Returns:
        one dict per model: ``model``, ``rms_px``, ``held_out_px``, ``K`` (3x3 list), ``dist``,
        ``valid_radius``, ``valid_radius_px``, ``covers_frame``, and ``result`` (the
        :class:`CalibrationResult`, not JSON).

    Example:
        >>> from toolkit.calibration.synthetic import project_points, random_poses
        >>> K = np.array([[300.0, 0, 160], [0, 300, 120], [0, 0, 1]])
        >>> board = grid_board(3, 3, 0.04, 0.01)
        >>> dets = [[TagDetection(t, project_points(c, K, np.array([-0.1, 0, 0, 0, 0]), p)) for t, c in board.items()]
        ...         for p in random_poses(8, seed=2)]
        >>> [(c["model"], c["held_out_px"] < 0.01) for c in compare_models(dets, (320, 240), board=board, models=("k1",))]
        [('k1', True)]
    """
    out = []
    W, H = int(image_size[0]), int(image_size[1])
    for m in models:
        res = calibrate_camera(detections, image_size, tag_size=tag_size, board=board, model=m, init=init)
        val = distortion_validity(res.K, res.dist, W, H)
        try:
            ho = held_out_error(detections, image_size, tag_size, board, m, folds, init)
        except ValueError:
            ho = float("nan")
        out.append({"model": m, "rms_px": round(res.rms, 4), "held_out_px": round(ho, 4),
                    "K": np.round(res.K, 3).tolist(), "dist": np.round(res.dist, 6).tolist(),
                    "valid_radius": round(val["valid_radius"], 4), "valid_radius_px": round(val["valid_radius_px"], 1),
                    "covers_frame": val["covers_frame"], "result": res})
    return out


def choose_model(candidates: list, simpler_within: float = 0.02) -> tuple:
    """Pick among :func:`compare_models` candidates: those one-to-one over the whole frame first,
    then the lowest held-out error; a simpler model (earlier in the list) within ``simpler_within``
    (relative) of the best held-out error is preferred. Returns ``(candidate, reason)``.

    Example:
        >>> c = [{"model": "k1", "held_out_px": 1.35, "covers_frame": True},
        ...      {"model": "k1k2", "held_out_px": 1.30, "covers_frame": False}]
        >>> choose_model(c)[0]["model"]
        'k1'
    """
    if not candidates:
        raise ValueError("candidates: nothing to choose from")
    ok = [c for c in candidates if c["covers_frame"] and np.isfinite(c["held_out_px"])]
    folding = [c["model"] for c in candidates if not c["covers_frame"]]
    if not ok:
        best = max(candidates, key=lambda c: c.get("valid_radius", 0.0))
        return best, (f"every model folds inside the frame; {best['model']} holds the farthest out "
                      f"(to {best.get('valid_radius_px', float('nan')):.0f} px from the principal point); "
                      "photograph the sheet in the image corners too")
    top = min(c["held_out_px"] for c in ok)
    pick = next(c for c in ok if c["held_out_px"] <= top * (1 + simpler_within))
    why = f"{pick['model']}: lowest held-out error ({pick['held_out_px']:.3f} px) among the models one-to-one " \
          f"over the whole frame"
    if pick["held_out_px"] > top:
        why = f"{pick['model']}: the simplest model one-to-one over the whole frame within " \
              f"{100 * simpler_within:.0f} % of the lowest held-out error ({top:.3f} px)"
    if folding:
        why += f"; rejected because they fold inside the frame: {', '.join(folding)}"
    return pick, why


def _usable_records(records, skipped, board, n_photos: int) -> tuple:
    """``(size, records)``: the photos of the most common size (with a board, only those showing
    one of its tags), the others appended to ``skipped``; too few for a calibration is an error."""
    size, records = common_size(records, skipped)
    if board is not None:
        for r in list(records):
            if not any(d.tag_id in board for d in r["detections"]):
                records.remove(r)
                skipped.append({"file": r["file"], "reason": "none of its tags belongs to the board"})
    min_needed = 3 if board is not None else 2
    if len(records) < min_needed:
        why = "; ".join(f"{s['file']}: {s['reason']}" for s in skipped[:5])
        raise ValueError(f"photos: {len(records)} usable photo(s) out of {n_photos}, calibration needs at least "
                         f"{min_needed}" + (f" (skipped: {why})" if why else ""))
    return size, records


def _inferred_layout(dets, size, res, tag_size, model: str):
    """``(result, layout)`` of a calibration on the sheet layout inferred from the photos (twice:
    the second inference uses the first one's intrinsics), or None when no layout is found or its
    RMS is not below ``max(1 px, 3 x`` the per-tag RMS)."""
    try:
        cand, res2 = None, None
        K_i, d_i = res.K, res.dist
        for _ in range(2):
            cand = infer_board(dets, K_i, d_i, float(tag_size))
            if len(cand) < 2:
                break
            res2 = calibrate_camera(dets, size, board=cand, model=model)
            K_i, d_i = res2.K, res2.dist
        if res2 is not None and res2.rms < max(1.0, 3.0 * res.rms) and len(cand) >= 2:
            return res2, cand
    except ValueError:
        pass
    return None


def _view_w2cs(res, n_photos: int) -> list:
    """Each photo's world-to-camera ``(4, 4)`` from a calibration's per-view rvecs/tvecs."""
    w2cs = [None] * n_photos
    for rv, tv, ow in zip(res.rvecs, res.tvecs, res.view_owner):
        w2cs[ow] = np.eye(4)
        w2cs[ow][:3, :3] = cv2.Rodrigues(rv)[0]
        w2cs[ow][:3, 3] = np.asarray(tv).reshape(3)
    return w2cs


def _refined_layout(dets, size, layout, res, model: str):
    """``(result, layout)`` with the sheet's real shape (every corner triangulated from the posed
    photos, recalibrated, up to three times while the RMS falls), or None unless that lowers the
    RMS by more than 20 % (only when the layout was a real error source)."""
    best, best_layout, cur = res, layout, layout
    for _ in range(3):
        cur = refine_board(dets, cur, best.K, best.dist, _view_w2cs(best, len(dets)))
        try:
            r3 = calibrate_camera(dets, size, board=cur, model=model, init=(best.K, best.dist))
        except (ValueError, cv2.error):
            break
        if not r3.rms < best.rms:
            break
        best, best_layout = r3, cur
    return (best, best_layout) if best.rms < 0.8 * res.rms else None


def _one_to_one_model(res, dets, size, tag_size, board, model: str, folds: int, init) -> tuple:
    """``(result, validity, warnings, selection)``: when the fitted distortion folds back inside
    the frame, a warning, and with ``model="auto"`` the models refitted and chosen by held-out
    error (``selection`` says how; None when no comparison ran)."""
    W, H = int(size[0]), int(size[1])
    validity = distortion_validity(res.K, res.dist, W, H)
    if validity["covers_frame"]:
        return res, validity, [], None
    warnings = [
        f"the fitted distortion ({res.model}: k1 {res.dist[0]:.3f}, k2 {res.dist[1]:.3f}) folds back inside the frame: "
        f"it is one-to-one only up to {validity['valid_radius_px']:.0f} px from the principal point, the farthest "
        f"corner is {validity['frame_radius_px']:.0f} px away (the photos do not constrain the image's outer "
        "part: photograph the sheet in the corners of the frame too)"
        + ("; refitting other models, chosen by held-out error" if model == "auto" else "")]
    if model != "auto":
        return res, validity, warnings, None
    try:
        cands = compare_models(dets, size, tag_size, board, ("k1", "k1k2", "rational"), folds=folds, init=init)
    except (ValueError, cv2.error) as exc:
        warnings.append(f"model comparison failed ({exc}); keeping {res.model}")
        return res, validity, warnings, None
    pick, why = choose_model(cands)
    res = pick["result"]
    validity = distortion_validity(res.K, res.dist, W, H)
    selection = {"chosen": pick["model"], "reason": why, "folds": folds,
                 "candidates": [{k: v for k, v in c.items() if k != "result"} for c in cands]}
    if not validity["covers_frame"]:
        warnings.append(f"the chosen model {pick['model']} still folds inside the frame; the modelled "
                        f"area ends {validity['valid_radius_px']:.0f} px from the principal point")
    return res, validity, warnings, selection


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
    model: str = "auto",
    refine_layout: bool = True,
    folds: int = 5,
    max_focal_std: float = MAX_FOCAL_STD,
) -> dict:
    """Calibrate from photo files or folders: detect, calibrate, and describe the result.

    Without ``board``, every tag is first its own 4-corner target; then, when ``infer_layout`` and
    the photos show several tags together, the tags are assumed to lie on one rigid flat sheet,
    its layout is inferred (:func:`infer_board`) and the calibration is run again with it (kept
    only if its RMS stays below ``max(1 px, 3 x`` the per-tag RMS)): the whole sheet constrains the
    principal point far better than its tags one by one (the bars it meets:
    ``tests/calibration/test_calibration_calibrate.py``). Pass ``infer_layout=False``
    for tags that are not on one sheet. An inferred layout is then re-measured (:func:`refine_board`:
    every corner triangulated from the posed photos, a bent sheet's real shape) and kept when that
    lowers the RMS by more than 20 %.

    The fitted distortion is checked to be one-to-one over the whole frame
    (:func:`~toolkit.calibration.undistort.distortion_validity`). When it folds back inside the frame
    (``model="auto"``), a warning is recorded and the models ``k1``, ``k1k2`` and ``rational`` are
    refitted and compared by ``folds``-fold held-out error over the photos (:func:`compare_models`,
    :func:`choose_model`). ``model`` names one of :data:`MODELS` to fit only that one.

    The fit's standard deviations (``cv2.calibrateCameraExtended``) are kept; a focal length whose
    relative std exceeds ``max_focal_std``, a principal point far from the frame's centre, or views
    all nearly face-on, get a
    warning naming the figure (:mod:`toolkit.calibration.uncertainty`). A photo named twice, or
    two files with the same bytes, is used once, with a warning.

    Returns:
        the camera.json content (see :func:`save_camera`): ``K`` (3x3, toolkit convention, full
        resolution), ``dist``, ``image_size`` ``[W, H]``, ``rms_px``, ``distortion_model``,
        ``valid_radius`` (normalized undistorted radius up to which the model is one-to-one),
        ``valid_radius_px`` (the same limit in photo pixels from the principal point),
        ``covers_frame``, ``K_std`` (``fx, fy, cx, cy``, pixels), ``dist_std`` (one per coefficient),
        ``focal_rel_std``, ``principal_point_offset`` (fraction of the side), ``max_tilt_deg``, ``model_selection``
        (when the first fit folded: every candidate's RMS, held-out error, intrinsics and validity, the chosen one and why), ``warnings``, ``photos``
        (per photo: file, tags, rms_px), ``skipped`` (file, reason), ``duplicates`` (file, same_as),
        ``dictionary``, timings.

    Raises:
        ValueError: no photo, or no usable photo (with the reasons).

    Example:
        >>> calibrate_photos([], tag_size=0.05)
        Traceback (most recent call last):
        ...
        ValueError: photos: no image files given
    """
    if model != "auto" and model not in MODELS:
        raise ValueError(f"model must be 'auto' or one of {', '.join(MODELS)}, got {model!r}")
    paths, duplicates = unique_photos(check_not_empty("photos", list_images(photos), "no image files given"))
    if board is None:
        check_positive_number("tag_size", tag_size)
    get_dictionary(dictionary)
    t0 = time.perf_counter()
    records, skipped = detect_in_photos(paths, dictionary, max_side, min_sharpness, progress=progress)
    t1 = time.perf_counter()
    cam = calibrate_records(records, skipped, len(paths) + len(duplicates), tag_size=tag_size, board=board,
                            fix_k3=fix_k3, infer_layout=infer_layout, model=model, refine_layout=refine_layout,
                            folds=folds, max_focal_std=max_focal_std)
    n = len(paths)
    cam.update(dictionary=dictionary if isinstance(dictionary, str) else str(dictionary), duplicates=duplicates,
               warnings=[duplicate_warning(d) for d in duplicates] + cam["warnings"],
               timing_s_per_photo={"detect": round((t1 - t0) / n, 4),
                                   "calibrate": round((time.perf_counter() - t1) / n, 4)})
    return cam


def calibrate_video(video, frames_dir, max_frames: int = DEFAULT_MAX_FRAMES, progress: bool = False,
                    **options) -> dict:
    """:func:`calibrate_photos` of a video of the tags: the sharpest frame of each window, upright,
    written to ``frames_dir`` as JPEGs (:func:`~toolkit.calibration.video.extracted_frames`, at most
    ``max_frames``; the folder is filled only when the calibration succeeds), then calibrated like
    photos (``options``: :func:`calibrate_photos`'s ``tag_size``, ``board``, ``model``, ...).

    Returns:
        the camera.json content, with ``video`` (the kept frames in order, their source index, time
        and sharpness, the rotation applied: :meth:`~toolkit.calibration.video.VideoFrames.report`).

    Raises:
        ValueError: a bad ``frames_dir``, an unreadable video, or what :func:`calibrate_photos` raises;
        ImportError: PyAV is not installed (how to install it).

    Example:
        >>> import os, tempfile
        >>> d = tempfile.mkdtemp(); _ = open(os.path.join(d, "notes.txt"), "w").write("mine")
        >>> calibrate_video("sheet.mp4", d, tag_size=0.06)
        Traceback (most recent call last):
        ...
        ValueError: frames folder '...' holds files that are not extracted frames (notes.txt): give another --frames-dir
    """
    with extracted_frames(video, frames_dir, max_frames=max_frames, progress=progress) as frames:
        cam = calibrate_photos(frames.paths, progress=progress, **options)
    cam["video"] = frames.report(video, frames_dir)
    return cam


def _fit(dets, size, tag_size, board, fix_k3, infer_layout, model, refine_layout, folds) -> tuple:
    """The calibration :func:`calibrate_records` describes: ``(result, validity, warnings, selection,
    target, inferred layout or None, refined)``."""
    first_model = model if model != "auto" else ("k1k2" if fix_k3 else "k1k2k3")
    try:
        res = calibrate_camera(dets, size, tag_size=tag_size, board=board, fix_k3=fix_k3, model=first_model)
    except ValueError as exc:
        raise ValueError(f"photos: {exc}") from None
    target = "board" if board is not None else "per-tag"
    inferred = None
    if board is None and infer_layout and sum(len(d) >= 2 for d in dets) >= 3:
        found = _inferred_layout(dets, size, res, tag_size, first_model)
        if found is not None:
            (res, inferred), target = found, "inferred-board"
    init, refined = None, False
    if inferred is not None and refine_layout:
        better = _refined_layout(dets, size, inferred, res, first_model)
        if better is not None:
            (res, inferred), refined, init = better, True, (better[0].K, better[0].dist)
    used_board = board if board is not None else inferred
    res, validity, warnings, selection = _one_to_one_model(res, dets, size, tag_size if used_board is None else None,
                                                           used_board, model, folds, init)
    return res, validity, warnings, selection, target, inferred, refined


def calibrate_records(records, skipped, n_photos: int, tag_size: float | None = None, board: dict | None = None,
                      fix_k3: bool = True, infer_layout: bool = True, model: str = "auto",
                      refine_layout: bool = True, folds: int = 5, max_focal_std: float = MAX_FOCAL_STD) -> dict:
    """:func:`calibrate_photos` after the detection: calibrate from the ``records`` of
    :func:`~toolkit.calibration.photos.detect_in_photos` (``skipped`` is extended with the photos
    left out; ``n_photos`` counts the photos given) and return the camera.json content. Calibrating
    several subsets of one detection this way skips re-reading the photos.

    Example:
        >>> calibrate_records([], [], 0, tag_size=0.05)
        Traceback (most recent call last):
        ...
        ValueError: photos: 0 usable photo(s) out of 0, calibration needs at least 2
    """
    if model != "auto" and model not in MODELS:
        raise ValueError(f"model must be 'auto' or one of {', '.join(MODELS)}, got {model!r}")
    skipped = list(skipped)
    size, records = _usable_records(records, skipped, board, n_photos)
    dets = [r["detections"] for r in records]
    res, validity, warnings, selection, target, inferred, refined = _fit(
        dets, size, tag_size, board, fix_k3, infer_layout, model, refine_layout, folds)
    spread = intrinsics_std(res.std_intrinsics, len(res.dist))
    focal = focal_uncertainty(res.K, spread["K_std"], max_focal_std)
    centre = centre_offset(res.K, size)
    tilt = tilt_check(view_tilts(res.rvecs))
    per_photo = [{"file": r["file"], "tags": [d.tag_id for d in r["detections"]],
                  "rms_px": None if not np.isfinite(e) else round(e, 4), "sharpness": round(r["sharpness"], 3)}
                 for r, e in zip(records, res.view_errors)]
    dropped = [{"file": records[d["photo"]]["file"], "tag_id": d["tag_id"], "error_px": round(d["error_px"], 2)}
               for d in res.dropped_tags]
    return {
        "format": CAMERA_FORMAT,
        "pixel_convention": "pixel centres at +0.5 (pixel (i, j) covers [i, i+1] x [j, j+1]); "
                            "OpenCV's cx, cy are these minus 0.5",
        "K": res.K.tolist(), "dist": res.dist.tolist(), **spread, "focal_rel_std": focal["rel_std"],
        "principal_point_offset": centre["offset"], "max_tilt_deg": tilt["max_tilt_deg"],
        "image_size": [int(size[0]), int(size[1])],
        "rms_px": round(res.rms, 4),
        "distortion_model": res.model,
        "valid_radius": round(validity["valid_radius"], 5),
        "valid_radius_px": round(validity["valid_radius_px"], 1),
        "frame_radius_px": round(validity["frame_radius_px"], 1),
        "covers_frame": validity["covers_frame"],
        **({"model_selection": selection} if selection else {}),
        "warnings": [w for w in (focal["warning"], centre["warning"], tilt["warning"]) if w] + warnings,
        "tag_size": tag_size, "board": board is not None, "target": target,
        "photos": per_photo, "dropped_tags": dropped, "skipped": skipped,
        **({"inferred_board": {str(k): np.round(v, 6).tolist() for k, v in inferred.items()},
            "layout_refined": refined} if inferred else {}),
    }
