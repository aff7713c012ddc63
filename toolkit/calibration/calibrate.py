"""Camera calibration from photos of ArUco tags (``cv2.calibrateCamera``) and camera.json I/O.

Pixel convention: the toolkit's (centres at +0.5) everywhere in this module's inputs and outputs;
:func:`calibrate_camera` converts to OpenCV's integer-centre convention right before
``cv2.calibrateCamera`` (corners - 0.5) and back right after it (cx, cy + 0.5). A camera.json
therefore holds K in the toolkit convention, at the photos' full resolution (EXIF orientation
applied).
"""

from __future__ import annotations

import json
import os
import time
from dataclasses import dataclass, field
from typing import Sequence

import cv2
import numpy as np

from .detection import TagDetection, detect_tags, identify_dictionary, list_images, read_image, sharpness

__all__ = [
    "tag_object_points",
    "grid_board",
    "load_board",
    "CalibrationResult",
    "calibrate_camera",
    "calibrate_photos",
    "save_camera",
    "load_camera",
    "detect_in_photos",
    "infer_board",
]

CAMERA_FORMAT = "toolkit-camera-v1"


def tag_object_points(tag_size: float, center=(0.0, 0.0, 0.0)) -> np.ndarray:
    """The ``(4, 3)`` corners of a square tag of side ``tag_size`` in its own frame (x right, y up,
    z out of the paper), in ArUco order TL, TR, BR, BL: the order ``SOLVEPNP_IPPE_SQUARE`` expects.

    Example:
        >>> tag_object_points(2.0)
        array([[-1.,  1.,  0.],
               [ 1.,  1.,  0.],
               [ 1., -1.,  0.],
               [-1., -1.,  0.]])
    """
    if not (isinstance(tag_size, (int, float)) and tag_size > 0):
        raise ValueError(f"tag_size must be a positive number of metres, got {tag_size!r}")
    h = tag_size / 2.0
    return np.array([[-h, h, 0.0], [h, h, 0.0], [h, -h, 0.0], [-h, -h, 0.0]]) + np.asarray(center, dtype=np.float64)


def grid_board(markers_x: int, markers_y: int, marker_size: float, separation: float, first_id: int = 0) -> dict:
    """Corners of a grid of tags (ids row-major from the top-left), centred at the origin.

    Returns:
        ``{tag_id: (4, 3) corners}`` in metres, ArUco corner order; the sheet is in ``z = 0``.

    Example:
        >>> b = grid_board(2, 1, 0.04, 0.01)
        >>> sorted(b), b[0][0].round(3).tolist()
        ([0, 1], [-0.045, 0.02, 0.0])
    """
    for name, v in (("markers_x", markers_x), ("markers_y", markers_y)):
        if not isinstance(v, int) or v < 1:
            raise ValueError(f"{name} must be a positive integer, got {v!r}")
    if not marker_size > 0 or not separation >= 0:
        raise ValueError(f"marker_size must be > 0 and separation >= 0, got {marker_size!r}, {separation!r}")
    pitch = marker_size + separation
    wx, wy = markers_x * pitch + separation, markers_y * pitch + separation
    out, tid = {}, first_id
    for r in range(markers_y):
        for c in range(markers_x):
            cx = -wx / 2 + separation + c * pitch + marker_size / 2
            cy = wy / 2 - separation - r * pitch - marker_size / 2
            out[tid] = tag_object_points(marker_size, (cx, cy, 0.0))
            tid += 1
    return out


def load_board(path: str | os.PathLike) -> dict:
    """Read a board layout JSON: either a grid
    ``{"markers_x": 5, "markers_y": 4, "marker_size": 0.04, "separation": 0.012, "first_id": 0}``
    (the layout of :func:`grid_board`) or explicit corners ``{"tags": {"7": [[x, y, z], x4], ...}}``.

    Example:
        >>> import tempfile
        >>> p = os.path.join(tempfile.mkdtemp(), "b.json")
        >>> _ = open(p, "w").write('{"markers_x": 2, "markers_y": 2, "marker_size": 0.04, "separation": 0.01}')
        >>> sorted(load_board(p))
        [0, 1, 2, 3]
    """
    try:
        with open(path) as f:
            spec = json.load(f)
    except (OSError, json.JSONDecodeError) as exc:
        raise ValueError(f"board {os.fspath(path)!r} could not be read as JSON: {exc}") from None
    if "tags" in spec:
        out = {}
        for k, v in spec["tags"].items():
            c = np.asarray(v, dtype=np.float64)
            if c.shape != (4, 3):
                raise ValueError(f"board {os.fspath(path)!r}: tag {k} needs 4 corners of 3 coordinates, got {c.shape}")
            out[int(k)] = c
        return out
    try:
        return grid_board(int(spec["markers_x"]), int(spec["markers_y"]), float(spec["marker_size"]),
                          float(spec.get("separation", 0.0)), int(spec.get("first_id", 0)))
    except KeyError as exc:
        raise ValueError(f"board {os.fspath(path)!r} lacks the key {exc}; see toolkit.calibration.load_board") from None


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
            img.append(np.concatenate([d.corners for d in used]).astype(np.float32) - 0.5)  # -> OpenCV centres
            owner.append(i)
            tags.append([d.tag_id for d in used])
        else:
            for d in dets:
                obj.append(tag_object_points(tag_size).astype(np.float32))
                img.append(d.corners.astype(np.float32) - 0.5)  # -> OpenCV centres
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
    K = np.asarray(Kc, dtype=np.float64).copy()
    K[0, 2] += 0.5  # OpenCV integer-centre -> toolkit +0.5 convention
    K[1, 2] += 0.5
    return CalibrationResult(K, np.asarray(dist, dtype=np.float64).reshape(-1)[:5], (width, height), float(rms),
                             [float(v) for v in view_errors], list(rvecs), list(tvecs), dropped)


def infer_board(detections: Sequence[Sequence[TagDetection]], K, dist, tag_size: float, min_photos: int = 2) -> dict:
    """Infer the layout of tags printed on one rigid flat sheet from photos that show several of them.

    Each tag's pose is solved in each photo (with a first calibration ``K``, ``dist``); the corners
    of every tag are expressed in the frame of the most often seen (reference) tag, the median over
    the photos is taken and flattened onto the reference's plane ``z = 0``. Tags seen together with
    the reference in fewer than ``min_photos`` photos are left out.

    Returns:
        ``{tag_id: (4, 3) corners}`` (the reference tag centred at the origin), usable as ``board``.

    Example:
        >>> from toolkit.calibration.synthetic import project_points, random_poses
        >>> K = np.array([[300.0, 0, 160], [0, 300, 120], [0, 0, 1]])
        >>> true = grid_board(2, 1, 0.04, 0.01)
        >>> dets = [[TagDetection(t, project_points(c, K, np.zeros(5), p)) for t, c in true.items()]
        ...         for p in random_poses(3, seed=2)]
        >>> b = infer_board(dets, K, np.zeros(5), 0.04)
        >>> np.allclose(b[1] - b[0], true[1] - true[0], atol=1e-6)
        True
    """
    from collections import Counter

    from .poses import solve_tag_pose

    counts = Counter(d.tag_id for dets in detections for d in dets)
    if not counts:
        raise ValueError("detections: no tag detected in any photo")
    ref = counts.most_common(1)[0][0]
    obj = tag_object_points(tag_size)
    objh = np.c_[obj, np.ones(4)]
    acc: dict = {}
    for dets in detections:
        by = {d.tag_id: d for d in dets}
        if ref not in by or len(by) < 2:
            continue
        T_ref = solve_tag_pose(by[ref].corners, K, dist, tag_size).w2c
        inv_ref = np.linalg.inv(T_ref)
        for t, d in by.items():
            if t != ref:
                T_t = solve_tag_pose(d.corners, K, dist, tag_size).w2c
                acc.setdefault(t, []).append((inv_ref @ T_t @ objh.T).T[:, :3])
    board = {ref: obj}
    for t, cs in acc.items():
        if len(cs) >= min_photos:
            c = np.median(np.stack(cs), axis=0)
            c[:, 2] = 0.0
            board[t] = c
    return board


def detect_in_photos(paths, dictionary="DICT_4X4_50", max_side=2000, min_sharpness=0.1, tag_ids=None,
                     progress=False, keep_images=False):
    """Read and detect every photo. Returns ``(records, skipped)``.

    ``records``: list of dicts ``{"file", "path", "size": (W, H), "detections": [TagDetection],
    "sharpness", "image"}`` (``image`` only with ``keep_images``, else None: phone photos are big) for photos with at least one tag (of ``tag_ids``, if given) that is sharp enough;
    ``skipped``: ``[{"file", "reason"}]`` for the others (unreadable, no tag, another dictionary,
    blurry). Never raises for a bad photo.

    Example:
        >>> records, skipped = detect_in_photos([])
        >>> records, skipped
        ([], [])
    """
    from tqdm import tqdm

    records, skipped = [], []
    it = tqdm(paths, desc="detect", unit="photo", disable=not progress)
    for p in it:
        name = os.path.basename(p)
        try:
            image = read_image(p)
        except ValueError as exc:
            skipped.append({"file": name, "reason": f"unreadable: {exc}"})
            continue
        dets = detect_tags(image, dictionary, max_side=max_side)
        if tag_ids is not None:
            dets = [d for d in dets if d.tag_id in tag_ids]
        if not dets:
            other = identify_dictionary(image, exclude=dictionary) if dictionary is not None else None
            if other is not None:
                reason = f"no {dictionary} tag found, but the photo has {other} tags (use --dictionary {other})"
            elif tag_ids is not None:
                reason = f"tag {sorted(tag_ids)[0] if len(tag_ids) == 1 else sorted(tag_ids)} not detected " \
                         f"(not in view, occluded, too blurry or too small)"
            else:
                reason = f"no {dictionary} tag detected (no tag in view, too blurry, too small or too dark)"
            skipped.append({"file": name, "reason": reason})
            continue
        scores = [sharpness(image, d.corners) for d in dets]
        score = float(np.median(scores))
        if score < min_sharpness:
            skipped.append({"file": name, "reason": f"blurry: tag sharpness {score:.3f} < {min_sharpness} "
                                                    f"(corners would be inaccurate)"})
            continue
        records.append({"file": name, "path": p, "size": (image.shape[1], image.shape[0]), "detections": dets,
                        "sharpness": score, "image": image if keep_images else None})
    return records, skipped


def _common_size(records, skipped):
    sizes = {}
    for r in records:
        sizes[r["size"]] = sizes.get(r["size"], 0) + 1
    if not sizes:
        return None, records
    size = max(sizes, key=sizes.get)
    keep = []
    for r in records:
        if r["size"] == size:
            keep.append(r)
        elif r["size"] == (size[1], size[0]):
            skipped.append({"file": r["file"], "reason": f"rotated relative to the other photos ({r['size'][0]}x"
                                                         f"{r['size'][1]} vs {size[0]}x{size[1]}); one camera.json "
                                                         "holds one orientation"})
        else:
            skipped.append({"file": r["file"], "reason": f"image size {r['size'][0]}x{r['size'][1]} differs from "
                                                         f"the others' {size[0]}x{size[1]}"})
    return size, keep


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
    from .detection import get_dictionary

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


def save_camera(path: str | os.PathLike, camera: dict) -> None:
    """Write a camera dict (from :func:`calibrate_photos`, or with at least ``K``, ``dist``, ``image_size``) as JSON.

    Example:
        >>> import tempfile
        >>> p = os.path.join(tempfile.mkdtemp(), "camera.json")
        >>> save_camera(p, {"K": np.eye(3), "dist": np.zeros(5), "image_size": [4, 3]})
        >>> load_camera(p)["image_size"]
        (4, 3)
    """
    for k in ("K", "dist", "image_size"):
        if k not in camera:
            raise ValueError(f"camera must have the key {k!r}")
    out = {k: (v.tolist() if isinstance(v, np.ndarray) else v) for k, v in camera.items()}
    out.setdefault("format", CAMERA_FORMAT)
    with open(path, "w") as f:
        json.dump(out, f, indent=2)


def load_camera(path: str | os.PathLike) -> dict:
    """Read a camera.json. Returns a dict with ``K`` ``(3, 3)`` float64 (toolkit convention),
    ``dist`` ``(n,)`` float64, ``image_size`` ``(W, H)``, plus the file's other fields.

    Example:
        >>> load_camera("/nonexistent.json")
        Traceback (most recent call last):
        ...
        ValueError: camera '/nonexistent.json' could not be read: No such file or directory
    """
    try:
        with open(path) as f:
            cam = json.load(f)
    except OSError as exc:
        raise ValueError(f"camera {os.fspath(path)!r} could not be read: {exc.strerror}") from None
    except json.JSONDecodeError as exc:
        raise ValueError(f"camera {os.fspath(path)!r} is not valid JSON: {exc}") from None
    try:
        K = np.asarray(cam["K"], dtype=np.float64)
        dist = np.asarray(cam["dist"], dtype=np.float64).reshape(-1)
        size = tuple(int(v) for v in cam["image_size"])
    except (KeyError, TypeError, ValueError) as exc:
        raise ValueError(f"camera {os.fspath(path)!r} lacks a valid K, dist or image_size ({exc})") from None
    if K.shape != (3, 3) or dist.shape[0] not in (4, 5, 8, 12, 14) or len(size) != 2:
        raise ValueError(f"camera {os.fspath(path)!r}: K must be 3x3, dist 4/5/8/12/14 numbers, image_size [W, H]")
    cam.update(K=K, dist=dist, image_size=size)
    return cam
