"""Turn photos of an object beside an ArUco tag into a CS180-layout NeRF dataset plus a report.

Per photo: detect the tag, solve its pose (IPPE_SQUARE + LM; with a ``board``, from every visible
tag of the sheet: :func:`~toolkit.calibration.poses.solve_board_pose`), invert to camera-to-world
(OpenCV axes, world = the tag's frame: origin at its centre, z out of the paper; with a board, the
board's frame), downscale to about twice
the packaged width, undistort by the forward map into a new pinhole K (``alpha`` 0: no black
pixel), resize to the requested width (K scaled). Then split train/val, add a test orbit, find the
scene box (:func:`scene_box`) with near/far that fit it, and the angular coverage.

The npz keys: ``images_train`` (N, H, W, 3) uint8, ``c2ws_train`` (N, 4, 4) float32,
``images_val``, ``c2ws_val``, ``c2ws_test`` (M, 4, 4), ``focal`` (fx at the packaged resolution),
and the optional ``K`` (3, 3) float32 (toolkit pixel convention, centres at +0.5), ``near``,
``far`` (float32 scalars), ``aabb`` (6 float32: ``[xmin, ymin, zmin, xmax, ymax, zmax]``, world units),
``background_model`` (``"room"``: outside the box, a contracted 3D room whose rays going down end
on the floor z = 0; see :class:`toolkit.fields.ContractedBackground`), ``view_dependence``
(``False``: models train diffuse colour; ``--set view_sh_degree=2`` still turns the fast model's
view grid on), ``grid_lr_scale`` (0.3: the fast model's lr relative to its preset's; ``--set
grid_lr_scale=1`` restores it).
"""

from __future__ import annotations

import json
import os
import time

import cv2
import numpy as np

from .._atomic import atomic_path
from .camera_io import load_camera
from .consistency import exposure_check
from .detection import get_dictionary
from .photos import common_size, detect_in_photos, list_images, read_image
from .poses import correct_flips, pose_outliers, rotation_error_deg, solve_board_pose, solve_tag_pose
from .undistort import distortion_validity, resize, undistort, undistort_camera

__all__ = ["capture_dataset", "save_dataset", "save_report", "coverage", "near_far", "scene_box", "split_indices",
           "pose_outliers"]  # pose_outliers lives in .poses, re-exported here

GL_FLIP = np.diag([1.0, -1.0, -1.0, 1.0])


def split_indices(n: int, val_fraction: float = 0.1) -> tuple:
    """Deterministic train/val split of ``n`` ordered frames: every k-th frame (k = 1/val_fraction)
    goes to val, spread over the sequence; at least one val frame when ``n >= 2``.

    Returns:
        ``(train_indices, val_indices)`` as sorted lists.

    Example:
        >>> split_indices(10, 0.2)
        ([0, 1, 3, 4, 5, 6, 8, 9], [2, 7])
    """
    if not isinstance(n, int) or n < 1:
        raise ValueError(f"n must be a positive integer, got {n!r}")
    if not 0.0 <= val_fraction < 1.0:
        raise ValueError(f"val_fraction must lie in [0, 1), got {val_fraction!r}")
    if n < 2 or val_fraction == 0:
        return list(range(n)), []
    n_val = max(1, int(round(n * val_fraction)))
    k = n / n_val
    val = sorted({min(n - 1, int(k * i + k / 2)) for i in range(n_val)})
    return [i for i in range(n) if i not in val], val


def coverage(positions, center=(0.0, 0.0, 0.0)) -> dict:
    """Angular coverage of camera ``positions`` ``(N, 3)`` around ``center`` (world z up).

    Returns:
        dict: ``azimuth_deg`` (per camera), ``elevation_deg`` (per camera), ``azimuth_spread_deg``
        (360 minus the largest gap between neighbouring azimuths), ``largest_azimuth_gap_deg``,
        ``elevation_min_deg``, ``elevation_max_deg``, ``distance_min``, ``distance_max``.

    Example:
        >>> c = coverage(np.array([[1.0, 0, 1], [0, 1, 1], [-1, 0, 1], [0, -1, 1]]))
        >>> c["azimuth_spread_deg"], c["largest_azimuth_gap_deg"], c["elevation_min_deg"]
        (270.0, 90.0, 45.0)
    """
    p = np.asarray(positions, dtype=np.float64).reshape(-1, 3) - np.asarray(center, dtype=np.float64)
    if p.shape[0] == 0:
        raise ValueError("positions must hold at least one camera")
    d = np.linalg.norm(p, axis=1)
    az = np.degrees(np.arctan2(p[:, 1], p[:, 0])) % 360.0
    el = np.degrees(np.arcsin(np.clip(p[:, 2] / np.maximum(d, 1e-12), -1, 1)))
    s = np.sort(az)
    gaps = np.diff(np.concatenate([s, [s[0] + 360.0]]))
    gap = float(gaps.max())
    return {
        "azimuth_deg": [round(float(a), 2) for a in az],
        "elevation_deg": [round(float(e), 2) for e in el],
        "azimuth_spread_deg": round(360.0 - gap, 2),
        "largest_azimuth_gap_deg": round(gap, 2),
        "elevation_min_deg": round(float(el.min()), 2),
        "elevation_max_deg": round(float(el.max()), 2),
        "distance_min": round(float(d.min()), 5),
        "distance_max": round(float(d.max()), 5),
    }


def near_far(positions, center=(0.0, 0.0, 0.0), object_radius: float | None = None) -> tuple:
    """Near/far bounds for the rays: the scene is taken as a ball of ``object_radius`` around
    ``center`` (default: 0.75 x the median camera distance, generous so the ground near the object
    fits): ``near = max(d_min - r, 0.05 d_min)``, ``far = d_max + r``.

    Example:
        >>> near_far(np.array([[0.0, 0, 1.0], [0, 0, 2.0]]), object_radius=0.5)
        (0.5, 2.5)
    """
    p = np.asarray(positions, dtype=np.float64).reshape(-1, 3) - np.asarray(center, dtype=np.float64)
    if p.shape[0] == 0:
        raise ValueError("positions must hold at least one camera")
    d = np.linalg.norm(p, axis=1)
    r = 0.75 * float(np.median(d)) if object_radius is None else float(object_radius)
    if not r > 0:
        raise ValueError(f"object_radius must be positive, got {object_radius!r}")
    near = max(float(d.min()) - r, 0.05 * float(d.min()))
    return round(near, 6), round(float(d.max()) + r, 6)


def _point_nearest_axes(c2ws) -> np.ndarray:
    """Least-squares point nearest every camera's optical axis (the point the photos are aimed at)."""
    A = np.zeros((3, 3))
    b = np.zeros(3)
    for T in c2ws:
        d = T[:3, 2] / np.linalg.norm(T[:3, 2])
        P = np.eye(3) - np.outer(d, d)
        A += P
        b += P @ T[:3, 3]
    return np.linalg.lstsq(A, b, rcond=None)[0]


def scene_box(c2ws, K, width: int, height: int, min_views: int = 3, view_fraction: float = 0.8,
              ground_z: float | None = 0.0, resolution: int = 48) -> dict:
    """The scene box of a capture: the region most cameras see, around the point they aim at.

    The point nearest all optical axes (least squares) is the centre of a search cube whose half
    side is the median camera distance to it; its ``resolution^3`` grid points are projected into
    every camera, and the box is the bounding box of the points in front of and inside the image of
    at least ``max(min_views, view_fraction x N)`` cameras (their common view: the object), cut at
    ``ground_z`` (the tag's plane; the box reaches 2 % of its size below it so the surface the
    object stands on is inside). Works in any unit: everything scales with the cameras' distances.

    Args:
        c2ws: ``(N, 4, 4)`` camera-to-world (OpenCV axes); K: ``(3, 3)`` toolkit intrinsics of the
            ``width`` x ``height`` images (undistorted).
        ground_z: height of the plane the object stands on (world z up), or None for no floor.

    Returns:
        dict: ``aabb`` ``[xmin, ymin, zmin, xmax, ymax, zmax]``, ``center_of_view`` (the point nearest
        the axes), ``near``, ``far`` (the smallest distance from a camera to the box, 0.9 x, and the
        largest to a box corner), ``min_views`` (the visibility count required), ``method``.

    Example:
        >>> from toolkit.cameras import orbit_poses
        >>> K = np.array([[100.0, 0, 50], [0, 100, 50], [0, 0, 1]])
        >>> b = scene_box(orbit_poses(12, 4.0, 30.0).double().numpy(), K, 100, 100, ground_z=None)
        >>> box = np.array(b["aabb"]); bool((box[:3] < 0).all() and (box[3:] > 0).all() and (box[3:] < 2.5).all())
        True
    """
    c2ws = np.asarray(c2ws, dtype=np.float64)
    if c2ws.ndim != 3 or c2ws.shape[1:] != (4, 4) or len(c2ws) < 1:
        raise ValueError(f"c2ws must have shape (N, 4, 4) with N >= 1, got {c2ws.shape}")
    K = np.asarray(K, dtype=np.float64)
    if K.shape != (3, 3):
        raise ValueError(f"K must have shape (3, 3), got {K.shape}")
    n = len(c2ws)
    need = int(min(n, max(min_views, int(np.ceil(view_fraction * n)))))
    centre = _point_nearest_axes(c2ws) if n >= 2 else c2ws[0, :3, 3] + c2ws[0, :3, 2]
    dist = np.linalg.norm(c2ws[:, :3, 3] - centre, axis=1)
    half = float(np.median(dist))
    g = np.linspace(-half, half, resolution)
    pts = np.stack(np.meshgrid(g, g, g, indexing="ij"), -1).reshape(-1, 3) + centre
    if ground_z is not None:
        pts = pts[pts[:, 2] >= ground_z]
    count = np.zeros(len(pts), dtype=np.int32)
    for T in c2ws:
        R, t = T[:3, :3], T[:3, 3]
        pc = (pts - t) @ R  # world -> camera (R^T (x - t))
        z = pc[:, 2]
        front = z > 0.05 * float(np.min(dist))
        u = K[0, 0] * pc[:, 0] / np.where(front, z, 1) + K[0, 2]
        v = K[1, 1] * pc[:, 1] / np.where(front, z, 1) + K[1, 2]
        count += front & (u >= 0) & (u <= width) & (v >= 0) & (v <= height)
    sel = pts[count >= need]
    if len(sel) == 0:
        raise ValueError(f"c2ws: no point is seen by {need} of the {n} cameras (are they looking at one place?)")
    cell = g[1] - g[0]
    lo, hi = sel.min(0) - cell, sel.max(0) + cell
    if ground_z is not None:
        lo[2] = ground_z - 0.02 * float(np.max(hi - lo))
    corners = np.array([[x, y, z] for x in (lo[0], hi[0]) for y in (lo[1], hi[1]) for z in (lo[2], hi[2])])
    cams = c2ws[:, :3, 3]
    to_box = np.linalg.norm(np.maximum(np.maximum(lo - cams, cams - hi), 0.0), axis=1)
    far = float(np.linalg.norm(cams[:, None] - corners[None], axis=-1).max())
    near = max(0.9 * float(to_box.min()), 0.01 * far)
    return {"aabb": [round(float(v), 6) for v in np.concatenate([lo, hi])],
            "center_of_view": [round(float(v), 6) for v in centre], "near": round(near, 6), "far": round(far, 6),
            "min_views": need,
            "method": f"bounding box of the points seen by at least {need} of the {n} cameras (in front, inside the "
                      f"image) in a cube of half side {half:.4g} (the median camera distance) around the point "
                      "nearest all optical axes" + ("" if ground_z is None else f", above the tag's plane z = {ground_z:g}")}


def _orbit(n, radius, elevation_deg, target):
    from toolkit.cameras import orbit_poses

    return orbit_poses(n, radius=radius, elevation_deg=float(np.clip(elevation_deg, -89.0, 89.0)),
                       target=tuple(float(v) for v in target)).double().numpy()


def capture_dataset(
    photos,
    camera,
    tag_size: float,
    tag_id: int = 0,
    width: int | None = 200,
    dictionary: str = "DICT_4X4_50",
    val_fraction: float = 0.1,
    n_test: int = 60,
    crop_valid: bool = True,
    center=(0.0, 0.0, 0.0),
    object_radius: float | None = None,
    max_error_px: float = 2.0,
    max_side: int | None = 2000,
    min_sharpness: float = 0.1,
    min_frames: int = 20,
    fix_flips: bool = True,
    progress: bool = False,
    alpha: float | None = None,
    undistort_images: bool = True,
    max_error_frac: float = 0.015,
    view_fraction: float = 0.8,
    oversample: float = 8.0,
    board: dict | None = None,
) -> tuple:
    """Build a CS180-layout dataset from object photos (see the module docstring for the keys).

    Args:
        photos: files and/or folders of photos, in capture order (sorted by name within a folder).
        camera: a camera dict (from :func:`toolkit.calibration.load_camera` or ``calibrate_photos``)
            or the path of a camera.json. Photos of another resolution with the same aspect ratio
            use K scaled to theirs.
        tag_size: the tag's side in metres; tag_id: which tag defines the world frame.
        width: packaged image width (height keeps the aspect ratio); ``None`` keeps the crop's size.
        val_fraction: share of frames for validation; n_test: number of test-orbit poses.
        crop_valid: keep only valid pixels (``alpha = 0``); False is ``alpha = 1``.
        alpha: the undistorted view, 0 (default: zoomed so that every pixel has a source in the photo,
            no black pixel) to 1 (every photo pixel where the distortion model holds is kept, black
            corners), as ``cv2.getOptimalNewCameraMatrix`` (:func:`~toolkit.calibration.undistort.undistort_camera`).
        undistort_images: False packages the photos as they are (resized; K scaled), lens distortion included.
        center: the point (tag frame, metres) the test orbit circles and coverage is measured around.
        object_radius: scene radius for near/far (default: see :func:`near_far`).
        max_error_px, max_error_frac: skip frames whose tag reprojection RMS exceeds
            ``max(max_error_px x s, max_error_frac x the tag's side in pixels)``, ``s = min(1, longer
            photo side / 1000)`` (misdetections; a calibration's residual model error grows with the
            tag's size in the image, so the bar does too).
        view_fraction: share of the cameras that must see a point of the scene box (:func:`scene_box`).
        oversample: the photos are area-downscaled to ``oversample x width`` (never up) before the
            undistortion, which then resamples far fewer pixels.
        min_frames: fewer usable frames than this triggers a warning.
        fix_flips: replace a frame's pose by IPPE's mirrored solution when that one agrees with the
            neighbouring frames and the chosen one does not (see :func:`~toolkit.calibration.poses.correct_flips`;
            single-tag poses only).
        board: ``{tag_id: (4, 3) corners}`` of the sheet the object sits on
            (:func:`~toolkit.calibration.board.load_board`): each photo is posed from every visible
            tag of it (:func:`~toolkit.calibration.poses.solve_board_pose`), the world is the
            board's frame, and ``tag_size`` / ``tag_id`` are not used.

    Returns:
        ``(data, report)``: ``data`` the npz arrays (dict), ``report`` a JSON-ready dict.

    Raises:
        ValueError: bad arguments, no photos, or no usable photo (with every photo's reason).

    Example:
        >>> cam = {"K": np.eye(3), "dist": np.zeros(5), "image_size": (64, 48)}
        >>> capture_dataset([], cam, tag_size=0.05)
        Traceback (most recent call last):
        ...
        ValueError: photos: no image files given
    """
    t_start = time.perf_counter()
    if isinstance(camera, (str, os.PathLike)):
        camera = load_camera(camera)
    if not isinstance(camera, dict) or not all(k in camera for k in ("K", "dist", "image_size")):
        raise ValueError("camera must be a camera.json path or a dict with K, dist and image_size")
    if board is not None and (not isinstance(board, dict) or not board):
        raise ValueError("board must be a non-empty {tag_id: (4, 3) corners} dict")
    if board is None and not (isinstance(tag_size, (int, float)) and tag_size > 0):
        raise ValueError(f"tag_size must be a positive number of metres, got {tag_size!r}")
    if not isinstance(tag_id, int) or tag_id < 0:
        raise ValueError(f"tag_id must be a non-negative integer, got {tag_id!r}")
    if width is not None and (not isinstance(width, int) or width < 8):
        raise ValueError(f"width must be an integer >= 8 or None, got {width!r}")
    if not 0.0 <= val_fraction < 1.0:
        raise ValueError(f"val_fraction must lie in [0, 1), got {val_fraction!r}")
    if not isinstance(n_test, int) or n_test < 0:
        raise ValueError(f"n_test must be a non-negative integer, got {n_test!r}")
    get_dictionary(dictionary)
    K_cam = np.asarray(camera["K"], dtype=np.float64)
    dist = np.asarray(camera["dist"], dtype=np.float64).reshape(-1)
    cam_w, cam_h = (int(v) for v in camera["image_size"])
    paths = list_images(photos)
    if not paths:
        raise ValueError("photos: no image files given")
    center = np.asarray(center, dtype=np.float64).reshape(3)

    t0 = time.perf_counter()
    wanted = set(board) if board is not None else {tag_id}
    records, skipped = detect_in_photos(paths, dictionary, max_side, min_sharpness, tag_ids=wanted,
                                        progress=progress)
    t_detect = time.perf_counter() - t0
    size, records = common_size(records, skipped)
    if size is not None and size != (cam_w, cam_h):
        if abs(size[0] / size[1] - cam_w / cam_h) < 1e-3:
            s = size[0] / cam_w
            K_cam = K_cam.copy()
            K_cam[:2] *= s  # exact in the +0.5 convention
        else:
            for r in records:
                skipped.append({"file": r["file"], "reason": f"image size {size[0]}x{size[1]} does not match the "
                                                             f"camera's {cam_w}x{cam_h} (other aspect ratio / rotated)"})
            records = []

    # poses
    t0 = time.perf_counter()
    frames = []
    floor_px = max_error_px * (min(1.0, max(size) / 1000.0) if size is not None else 1.0)
    for r in records:
        dets = r["detections"]
        side_px = float(np.median([det.side_px() for det in dets]))
        try:
            if board is not None:
                pose = solve_board_pose(dets, board, K_cam, dist)
            else:
                pose = solve_tag_pose(dets[0].corners, K_cam, dist, float(tag_size))
        except ValueError as exc:
            skipped.append({"file": r["file"], "reason": f"pose failed: {exc}"})
            continue
        bar = max(floor_px, max_error_frac * side_px)
        if pose.error_px > bar:
            what = f"the {len(dets)} tags' corners" if len(dets) > 1 else "the tag"
            skipped.append({"file": r["file"], "reason": f"reprojection error of {what} {pose.error_px:.2f} px > "
                                                         f"{bar:.2f} px (max({floor_px:.2f} px, {max_error_frac:g} x "
                                                         f"the tag's {side_px:.0f} px side): misdetected, "
                                                         "blurred or bent tag)"})
            continue
        if pose.c2w[2, 3] <= 0:
            skipped.append({"file": r["file"], "reason": "camera below the tag's plane (flipped pose)"})
            continue
        frames.append({"record": r, "pose": pose, "tag_side_px": side_px, "n_tags": len(dets)})
    t_pose = time.perf_counter() - t0
    order = {os.path.basename(p): i for i, p in enumerate(paths)}
    skipped.sort(key=lambda s: order.get(s["file"], 0))
    if not frames:
        why = "; ".join(f"{s['file']}: {s['reason']}" for s in skipped[:8])
        more = f" (and {len(skipped) - 8} more)" if len(skipped) > 8 else ""
        raise ValueError(f"photos: no usable photo among {len(paths)} (tag {tag_id} of {dictionary}): {why}{more}")
    frames.sort(key=lambda f: order[f["record"]["file"]])
    flipped = []
    if fix_flips and board is None:
        new_poses, idx = correct_flips([f["pose"] for f in frames], [f["record"]["detections"][0].corners for f in frames],
                                       K_cam, dist, float(tag_size),
                                       max(floor_px, max_error_frac * float(np.median([f["tag_side_px"] for f in frames]))))
        for i in idx:
            frames[i]["pose"] = new_poses[i]
            frames[i]["flip_corrected"] = True
            flipped.append(frames[i]["record"]["file"])

    # images: downscale to about twice the packaged width (area filter), undistort there (forward map),
    # resize to the packaged width; K follows each step exactly
    t0 = time.perf_counter()
    W0, H0 = frames[0]["record"]["size"]
    alpha = (0.0 if crop_valid else 1.0) if alpha is None else float(alpha)
    if not oversample >= 1.0:
        raise ValueError(f"oversample must be >= 1, got {oversample!r}")
    work = 1.0 if width is None else min(1.0, oversample * width / W0)
    Ww, Hw = max(8, int(round(W0 * work))), max(8, int(round(H0 * work)))
    K_work = K_cam.copy()
    K_work[0] *= Ww / W0
    K_work[1] *= Hw / H0
    validity = distortion_validity(K_cam, dist, W0, H0) if np.any(dist) else None
    if validity is not None and not validity["covers_frame"]:
        warnings_pre = [f"the camera's distortion model folds {validity['valid_radius_px']:.0f} px from the principal "
                        f"point, inside the photo (corners at {validity['frame_radius_px']:.0f} px): pixels beyond are "
                        "not used; recalibrate with photos that show the sheet in the frame's corners"]
    else:
        warnings_pre = []
    ucam = None
    if undistort_images and np.any(dist):
        ucam = undistort_camera(K_work, dist, Ww, Hw, alpha=alpha)
        K_img = ucam["K"]
    else:
        K_img = K_work
        if not undistort_images and np.any(dist):
            warnings_pre.append("--no-undistort: the images keep the lens distortion, which the dataset's pinhole K "
                                "does not model")
    images, K_out = [], K_img
    for f in frames:
        img = read_image(f["record"]["path"])
        if (Ww, Hw) != (W0, H0):
            img = cv2.resize(img, (Ww, Hw), interpolation=cv2.INTER_AREA)
        if ucam is not None:
            img = undistort(img, K_work, dist, camera=ucam)
        K1 = K_img
        if width is not None:
            height = max(1, int(round(Hw * width / Ww)))
            img, K1 = resize(img, K_img, width, height)
        images.append(img)
        K_out = K1
    t_images = time.perf_counter() - t0

    c2ws = np.stack([f["pose"].c2w for f in frames])
    positions = c2ws[:, :3, 3]
    n = len(frames)
    train_idx, val_idx = split_indices(n, val_fraction)
    cov = coverage(positions, center)
    H_out, W_out = images[0].shape[:2]
    box = scene_box(c2ws, K_out, W_out, H_out, view_fraction=view_fraction, ground_z=0.0)
    if object_radius is not None:
        near, far = near_far(positions, center, object_radius)
    else:
        near, far = box["near"], box["far"]
    d = np.linalg.norm(positions - center, axis=1)
    el_med = float(np.median(cov["elevation_deg"]))
    c2ws_test = _orbit(n_test, float(np.median(d)), el_med, center) if n_test > 0 else np.zeros((0, 4, 4))

    agreement = exposure_check(images, c2ws, K_out, box["aabb"])
    warnings = list(warnings_pre)
    if agreement.get("exposure_varies"):
        warnings.append(f"the exposure varies between neighbouring photos: the same floor is "
                        f"{100 * (np.exp(agreement['median_abs_log_gain']) - 1):.0f} % brighter or darker from one photo "
                        f"to the next (median over {agreement['pairs']} photos, each against its nearest, "
                        f"{agreement['median_camera_distance']:.3g} apart; judged on the {agreement['close_pairs']} "
                        "closest): lock the exposure (a phone's AE/AF lock), or a NeRF fits each photo's brightness "
                        "into the scene")
    if n < min_frames:
        warnings.append(f"too few frames: {n} usable (aim for {min_frames}-60+, evenly around the object)")
    if cov["azimuth_spread_deg"] < 180:
        warnings.append(f"narrow coverage: the cameras span {cov['azimuth_spread_deg']:.0f} deg of azimuth; "
                        "walk all the way around the object")
    elif cov["largest_azimuth_gap_deg"] > 60:
        warnings.append(f"coverage gap: no photo over {cov['largest_azimuth_gap_deg']:.0f} deg of azimuth")
    if cov["elevation_max_deg"] - cov["elevation_min_deg"] < 10 and n >= 3:
        warnings.append("all photos from about the same height: vary the elevation for a better field")
    outliers = pose_outliers(c2ws)
    for i, ang in outliers:
        f = frames[i]
        alt = f["pose"].alt_c2w
        msg = f"frame {f['record']['file']}: its pose differs by {ang:.0f} deg from both neighbours"
        if alt is not None:
            nb = [j for j in (i - 1, i + 1) if 0 <= j < n]
            if min(float(rotation_error_deg(alt, c2ws[j])) for j in nb) < ang / 2:
                msg += " and IPPE's mirrored solution agrees with them (flipped pose: the tag is too small " \
                       "or seen too frontally)"
        warnings.append(msg + "; check it or remove the photo")
    if flipped:
        warnings.append(f"{len(flipped)} flipped pose(s) replaced by IPPE's mirrored solution, which agrees with "
                        f"the neighbouring frames: {', '.join(flipped[:5])} (photograph the tag larger / more obliquely)")
    ambiguous = [f["record"]["file"] for f in frames if f["pose"].ambiguity > 0.5]
    if ambiguous:
        warnings.append(f"{len(ambiguous)} frame(s) with an ambiguous (possibly flipped) tag pose: "
                        f"{', '.join(ambiguous[:5])}")
    if skipped and len(skipped) > len(paths) / 3:
        warnings.append(f"{len(skipped)} of {len(paths)} photos skipped")

    frame_reports = []
    split_of = {i: "train" for i in train_idx}
    split_of.update({i: "val" for i in val_idx})
    for i, f in enumerate(frames):
        c2w = f["pose"].c2w
        frame_reports.append({
            "file": f["record"]["file"],
            "split": split_of[i],
            "reprojection_error_px": round(f["pose"].error_px, 4),
            "pose_ambiguity": round(f["pose"].ambiguity, 4),
            "flip_corrected": bool(f.get("flip_corrected", False)),
            "tag_side_px": round(f["tag_side_px"], 1),
            "tags_used": f["n_tags"],
            "sharpness": round(f["record"]["sharpness"], 3),
            "azimuth_deg": cov["azimuth_deg"][i],
            "elevation_deg": cov["elevation_deg"][i],
            "distance": round(float(d[i]), 5),
            "c2w_opencv": np.round(c2w, 6).tolist(),
            "c2w_opengl": np.round(c2w @ GL_FLIP, 6).tolist(),
        })
    H, W = images[0].shape[:2]
    data = {
        "images_train": np.stack([images[i] for i in train_idx]).astype(np.uint8),
        "c2ws_train": c2ws[train_idx].astype(np.float32),
        "images_val": (np.stack([images[i] for i in val_idx]).astype(np.uint8) if val_idx
                       else np.zeros((0, H, W, 3), np.uint8)),
        "c2ws_val": (c2ws[val_idx] if val_idx else np.zeros((0, 4, 4))).astype(np.float32),
        "c2ws_test": np.asarray(c2ws_test, dtype=np.float32),
        "focal": np.float32(K_out[0, 0]),
        "K": K_out.astype(np.float32),
        "near": np.float32(near),
        "far": np.float32(far),
        "aabb": np.asarray(box["aabb"], dtype=np.float32),
        # a real capture sees the floor and the room beyond any box: models learn the room as a
        # contracted voxel field and the floor (the tag's plane) as a texture (docs/capture.md)
        "background_model": np.array("room"),
        # phone photos differ in exposure and carry their tag's pose error: a view-dependent term
        # fits those instead of the scene (capture_mouse, equal steps: -0.2 dB val; docs/capture.md)
        "view_dependence": np.array(False),
        # and the fast model's grids learn at 0.3 of its lr: at the preset's, the val PSNR peaks in
        # the first minute and falls while the grids fit those differences (capture_mouse, 5 minutes:
        # 19.79 dB val against 19.43; docs/capture.md)
        "grid_lr_scale": np.float32(0.3),
    }
    n_photos = len(paths)
    report = {
        "format": "toolkit-capture-report-v1",
        "conventions": {
            "world": ("tag frame: origin at the tag centre, x right / y up along the printed tag, z out of the paper"
                      if board is None else "the board's frame (its layout file's coordinates), z out of the paper"),
            "c2w": "npz c2ws use OpenCV camera axes (x right, y down, z forward); c2w_opengl = c2w_opencv @ "
                   "diag(1, -1, -1, 1)",
            "pixels": "K uses pixel centres at +0.5",
        },
        "tag": ({"id": tag_id, "size_m": tag_size, "dictionary": dictionary} if board is None else
                {"board_ids": sorted(int(k) for k in board), "dictionary": dictionary,
                 "posed_from": "every visible tag of the board (solve_board_pose)"}),
        "camera": {"K_photo": K_cam.tolist(), "dist": dist.tolist(), "photo_size": [W0, H0]},
        "undistortion": {
            "undistorted": ucam is not None,
            "alpha": alpha if ucam is not None else None,
            "work_size": [Ww, Hw],
            "K_work": np.round(K_img, 4).tolist(),
            "valid_fraction": round(ucam["valid_fraction"], 4) if ucam is not None else 1.0,
            "model_valid_radius_px": round(validity["valid_radius_px"], 1) if validity is not None else None,
            "model_covers_frame": validity["covers_frame"] if validity is not None else True,
        },
        "scene_box": box,
        # each photo against its nearest neighbour on the floor, warped through z = 0 (toolkit.calibration.consistency)
        "photo_agreement": agreement,
        "max_error_rule": {"floor_px": round(floor_px, 3), "fraction_of_tag_side": max_error_frac},
        "image_size": [W, H],
        "K": K_out.tolist(),
        "focal": float(K_out[0, 0]),
        "n_photos": n_photos,
        "n_frames": n,
        "n_train": len(train_idx),
        "n_val": len(val_idx),
        "n_test": int(n_test),
        "frames": frame_reports,
        "skipped": skipped,
        "reprojection_error_px": {"mean": round(float(np.mean([f["pose"].error_px for f in frames])), 4),
                                  "max": round(float(np.max([f["pose"].error_px for f in frames])), 4)},
        "coverage": {k: v for k, v in cov.items() if k not in ("azimuth_deg", "elevation_deg")},
        "center": center.tolist(),
        "near": float(near),
        "far": float(far),
        "warnings": warnings,
        "timing_s_per_photo": {
            "detect": round(t_detect / n_photos, 4),
            "pose": round(t_pose / max(1, len(records)), 5),
            "undistort_resize": round(t_images / n, 4),
            "total": round((time.perf_counter() - t_start) / n_photos, 4),
        },
    }
    return data, report


def save_dataset(path: str | os.PathLike, data: dict) -> None:
    """Write the dataset arrays as an npz (compressed).

    Example:
        >>> import tempfile
        >>> p = os.path.join(tempfile.mkdtemp(), "d.npz")
        >>> save_dataset(p, {"focal": np.float32(100.0)})
        >>> float(np.load(p)["focal"])
        100.0
    """
    if not isinstance(data, dict) or "focal" not in data:
        raise ValueError("data must be a dict of arrays with at least 'focal'")
    with atomic_path(path) as tmp, open(tmp, "wb") as fh:  # never half a dataset
        np.savez_compressed(fh, **data)


def save_report(path: str | os.PathLike, report: dict) -> None:
    """Write the capture report as indented JSON.

    Example:
        >>> import tempfile
        >>> p = os.path.join(tempfile.mkdtemp(), "r.json")
        >>> save_report(p, {"warnings": []}); json.load(open(p))
        {'warnings': []}
    """
    os.makedirs(os.path.dirname(os.path.abspath(os.fspath(path))), exist_ok=True)
    with atomic_path(path) as tmp, open(tmp, "w") as f:
        json.dump(report, f, indent=2)
