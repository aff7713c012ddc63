"""Camera poses from one square tag (``cv2.solvePnP`` with ``SOLVEPNP_IPPE_SQUARE`` + LM refinement),
or from every visible tag of a sheet of several (:func:`solve_board_pose`).

kornia's ``solve_pnp_dlt`` needs six or more non-coplanar points, so a tag's four coplanar corners
go to OpenCV's IPPE solver, which returns the two poses a square can have (the mirror ambiguity
behind "flipped" cameras); the one with the lower reprojection error is refined with
``cv2.solvePnPRefineLM``. Everything else (inversion to camera-to-world, rotation errors) is done
with kornia.

World frame: the tag's own frame (origin at its centre, x right and y up along the printed
tag, z out of the paper). c2w matrices use OpenCV camera axes (x right, y down, z forward), the
convention of the toolkit's datasets. Corners are in the toolkit pixel convention (centres at
+0.5); they (and K) are converted to OpenCV's convention (:func:`toolkit.cameras.pixels_to_opencv`,
:func:`~toolkit.cameras.K_to_opencv`) only for the OpenCV calls.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np
import torch

from ..cameras import K_to_opencv, pixels_from_opencv, pixels_to_opencv
from .board import tag_object_points

__all__ = ["TagPose", "solve_tag_pose", "solve_board_pose", "w2c_to_c2w", "rotation_error_deg", "reprojection_errors", "pose_outliers",
           "correct_flips"]


def _rt_to_w2c(rvec, tvec) -> np.ndarray:
    from kornia.geometry.conversions import axis_angle_to_rotation_matrix

    R = axis_angle_to_rotation_matrix(torch.as_tensor(np.asarray(rvec, np.float64).reshape(1, 3)))[0].numpy()
    w2c = np.eye(4)
    w2c[:3, :3] = R
    w2c[:3, 3] = np.asarray(tvec, dtype=np.float64).reshape(3)
    return w2c


def w2c_to_c2w(w2c) -> np.ndarray:
    """Invert rigid ``(..., 4, 4)`` world-to-camera matrices (kornia ``inverse_transformation``).

    Example:
        >>> w2c = np.eye(4); w2c[:3, 3] = [0, 0, 2]   # the world origin 2 m in front of the camera
        >>> w2c_to_c2w(w2c)[:3, 3]                     # so the camera sits at z = -2
        array([ 0.,  0., -2.])
    """
    from kornia.geometry.linalg import inverse_transformation

    w2c = np.asarray(w2c, dtype=np.float64)
    if w2c.shape[-2:] != (4, 4):
        raise ValueError(f"w2c must have shape (..., 4, 4), got {w2c.shape}")
    flat = torch.from_numpy(w2c.reshape(-1, 4, 4))
    return inverse_transformation(flat).numpy().reshape(w2c.shape)


def reprojection_errors(object_points, corners, K, dist, w2c) -> np.ndarray:
    """Per-point reprojection error in pixels: ``(N,)`` for ``(N, 3)`` object points and ``(N, 2)``
    toolkit-convention image points under a distorted camera ``K``, ``dist`` at pose ``w2c`` (4, 4).

    Example:
        >>> K = np.array([[100.0, 0, 50], [0, 100, 50], [0, 0, 1]])
        >>> w2c = np.eye(4); w2c[2, 3] = 1.0
        >>> reprojection_errors(np.zeros((1, 3)), np.array([[50.0, 51.0]]), K, np.zeros(5), w2c)
        array([1.])
    """
    obj = np.asarray(object_points, dtype=np.float64).reshape(-1, 3)
    img = np.asarray(corners, dtype=np.float64).reshape(-1, 2)
    if obj.shape[0] != img.shape[0]:
        raise ValueError(f"object_points and corners must have the same length, got {obj.shape[0]} and {img.shape[0]}")
    w2c = np.asarray(w2c, dtype=np.float64)
    rvec, _ = cv2.Rodrigues(w2c[:3, :3])
    proj, _ = cv2.projectPoints(obj, rvec, w2c[:3, 3], K_to_opencv(K), np.asarray(dist, dtype=np.float64))
    return np.linalg.norm(pixels_from_opencv(proj.reshape(-1, 2)) - img, axis=1)


@dataclass
class TagPose:
    """The pose of a camera relative to a tag.

    Attributes:
        w2c, c2w: ``(4, 4)`` float64, tag/world frame <-> camera (OpenCV axes).
        error_px: RMS reprojection error of the 4 corners for the chosen (refined) solution.
        alt_error_px: RMS error of IPPE's other (mirrored) solution, before refinement; close to
            ``error_px`` means the pose is ambiguous (a small or nearly frontal tag).
        alt_c2w: ``(4, 4)`` the other solution, for consistency checks across frames.

    Example:
        >>> p = TagPose(np.eye(4), np.eye(4), 0.1, 5.0, np.eye(4))
        >>> round(p.ambiguity, 3)
        0.02
    """

    w2c: np.ndarray
    c2w: np.ndarray
    error_px: float
    alt_error_px: float
    alt_c2w: np.ndarray | None = None

    @property
    def ambiguity(self) -> float:
        """``error_px / alt_error_px``: near 0 is a clear-cut pose, near 1 an ambiguous one."""
        if not np.isfinite(self.alt_error_px) or self.alt_error_px <= 0:
            return 0.0
        return float(self.error_px / self.alt_error_px)


def _refine(obj, corners, K, dist, w2c):
    """``cv2.solvePnPRefineLM`` from the start ``w2c`` (toolkit-convention corners)."""
    rvec, _ = cv2.Rodrigues(np.asarray(w2c, dtype=np.float64)[:3, :3])
    tvec = np.asarray(w2c, dtype=np.float64)[:3, 3].reshape(3, 1).copy()
    img = pixels_to_opencv(corners).reshape(-1, 1, 2)
    rvec, tvec = cv2.solvePnPRefineLM(obj, img, K_to_opencv(K), np.asarray(dist, dtype=np.float64), rvec, tvec,
                                      (cv2.TERM_CRITERIA_EPS + cv2.TERM_CRITERIA_COUNT, 50, 1e-12))
    return _rt_to_w2c(rvec, tvec)


def solve_tag_pose(corners, K, dist, tag_size: float, refine: bool = True) -> TagPose:
    """Pose of the camera from the four corners of one square tag.

    Args:
        corners: ``(4, 2)`` toolkit-convention pixel corners, ArUco order (TL, TR, BR, BL).
        K: ``(3, 3)`` toolkit-convention intrinsics of the photo the corners come from.
        dist: OpenCV distortion coefficients of that camera (``(n,)``; zeros for undistorted points).
        tag_size: the tag's side in metres (the black square, border included).
        refine: run ``cv2.solvePnPRefineLM`` on the selected IPPE solution.

    Returns:
        :class:`TagPose` in the tag's frame (x right, y up on the tag, z out of the paper).

    Example:
        >>> from toolkit.calibration.synthetic import project_points
        >>> K = np.array([[500.0, 0, 320], [0, 500, 240], [0, 0, 1]])
        >>> c2w = np.array([[1.0, 0, 0, 0], [0, -0.8, 0.6, -0.3], [0, -0.6, -0.8, 0.4], [0, 0, 0, 1]])
        >>> uv = project_points(tag_object_points(0.05), K, np.zeros(5), c2w)
        >>> pose = solve_tag_pose(uv, K, np.zeros(5), 0.05)
        >>> np.allclose(pose.c2w, c2w, atol=1e-6), pose.error_px < 1e-6
        (True, True)
    """
    corners = np.asarray(corners, dtype=np.float64)
    if corners.shape != (4, 2):
        raise ValueError(f"corners must have shape (4, 2), got {corners.shape}")
    K = np.asarray(K, dtype=np.float64)
    if K.shape != (3, 3):
        raise ValueError(f"K must have shape (3, 3), got {K.shape}")
    dist = np.asarray(dist, dtype=np.float64).reshape(-1)
    if dist.shape[0] not in (4, 5, 8, 12, 14):
        raise ValueError(f"dist must have 4, 5, 8, 12 or 14 coefficients, got {dist.shape[0]}")
    if not (isinstance(tag_size, (int, float)) and tag_size > 0):
        raise ValueError(f"tag_size must be a positive number of metres, got {tag_size!r}")
    obj = tag_object_points(float(tag_size))
    img = pixels_to_opencv(corners).reshape(4, 1, 2)
    Kc = K_to_opencv(K)
    n, rvecs, tvecs, errs = cv2.solvePnPGeneric(obj, img, Kc, dist, flags=cv2.SOLVEPNP_IPPE_SQUARE)
    if n == 0:
        raise ValueError("corners: IPPE found no pose (degenerate tag corners)")
    errs = np.asarray(errs, dtype=np.float64).reshape(-1) if errs is not None else np.zeros(n)
    order = np.argsort(errs)
    best = int(order[0])
    rvec, tvec = rvecs[best].copy(), tvecs[best].copy()
    w2c = _rt_to_w2c(rvec, tvec)
    if refine:
        w2c = _refine(obj, corners, K, dist, w2c)
    err = float(np.sqrt(np.mean(reprojection_errors(obj, corners, K, dist, w2c) ** 2)))
    alt_err, alt_c2w = float("inf"), None
    if n > 1:
        alt = int(order[1])
        alt_err = float(errs[alt])
        alt_c2w = w2c_to_c2w(_rt_to_w2c(rvecs[alt], tvecs[alt]))
    return TagPose(w2c, w2c_to_c2w(w2c), err, alt_err, alt_c2w)


def _rigid_fit(src, dst) -> np.ndarray:
    """The ``(4, 4)`` rotation + translation taking ``src`` ``(n, 3)`` points onto ``dst`` (Kabsch, least squares)."""
    cs, cd = src.mean(0), dst.mean(0)
    U, _, Vt = np.linalg.svd((src - cs).T @ (dst - cd))
    D = np.diag([1.0, 1.0, np.sign(np.linalg.det(Vt.T @ U.T))])
    R = Vt.T @ D @ U.T
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = R, cd - R @ cs
    return T


def solve_board_pose(detections, board: dict, K, dist, refine: bool = True) -> TagPose:
    """Pose of the camera from every visible tag of a sheet of tags (a board).

    Each visible tag's own square pose (IPPE, both of its mirror solutions) is carried into the
    board's frame and scored by the reprojection error of *all* visible corners; the best start is
    refined by LM over all of them. With two or more tags in view the mirror ambiguity of a single
    square disappears, and the pose rests on corners spread over the sheet instead of one tag's.

    Args:
        detections: :class:`~toolkit.calibration.detection.TagDetection` list of one photo; tags not
            in ``board`` are ignored.
        board: ``{tag_id: (4, 3) corners}`` in the board's frame (:func:`~toolkit.calibration.board.grid_board`,
            :func:`~toolkit.calibration.board.load_board`); this frame is the world's.
        K, dist: the photo's toolkit-convention intrinsics and OpenCV distortion.
        refine: run ``cv2.solvePnPRefineLM`` over all visible corners.

    Returns:
        :class:`TagPose` (``error_px``: RMS over all visible corners; ``alt_error_px``: the best
        start's other mirror solution's error when one tag is seen, ``inf`` with more tags).

    Raises:
        ValueError: no tag of the board among the detections.

    Example:
        >>> from toolkit.calibration.board import grid_board
        >>> from toolkit.calibration.detection import TagDetection
        >>> from toolkit.calibration.synthetic import project_points
        >>> K = np.array([[500.0, 0, 320], [0, 500, 240], [0, 0, 1]])
        >>> c2w = np.array([[1.0, 0, 0, 0.02], [0, -0.8, 0.6, -0.3], [0, -0.6, -0.8, 0.4], [0, 0, 0, 1]])
        >>> board = grid_board(3, 2, 0.04, 0.01)
        >>> dets = [TagDetection(i, project_points(board[i], K, np.zeros(5), c2w)) for i in (0, 4, 5)]
        >>> pose = solve_board_pose(dets, board, K, np.zeros(5))
        >>> np.allclose(pose.c2w, c2w, atol=1e-6), pose.error_px < 1e-6
        (True, True)
    """
    used = [d for d in detections if d.tag_id in board]
    if not used:
        raise ValueError(f"detections: none of the board's tags ({sorted(board)[:8]}...) is visible")
    K = np.asarray(K, dtype=np.float64)
    dist = np.asarray(dist, dtype=np.float64).reshape(-1)
    obj = np.concatenate([np.asarray(board[d.tag_id], dtype=np.float64) for d in used])
    img = np.concatenate([np.asarray(d.corners, dtype=np.float64) for d in used])
    starts = []  # (board w2c, the tag's other solution's board w2c) per visible tag
    for d in used:
        corners_b = np.asarray(board[d.tag_id], dtype=np.float64)
        side = float(np.mean(np.linalg.norm(corners_b - np.roll(corners_b, -1, axis=0), axis=1)))
        local = tag_object_points(side)
        tag_to_board = _rigid_fit(local, corners_b)
        try:
            tp = solve_tag_pose(d.corners, K, dist, side, refine=False)
        except ValueError:
            continue
        board_to_tag = np.linalg.inv(tag_to_board)
        alt = None if tp.alt_c2w is None else np.linalg.inv(tp.alt_c2w) @ board_to_tag
        starts.append((tp.w2c @ board_to_tag, alt))
    if not starts:
        raise ValueError("corners: IPPE found no pose for any visible tag")

    def rms(w2c):
        return float(np.sqrt(np.mean(reprojection_errors(obj, img, K, dist, w2c) ** 2)))

    candidates = [w for pair in starts for w in pair if w is not None]
    errors = [rms(w) for w in candidates]
    best = int(np.argmin(errors))
    w2c = candidates[best]
    if refine:
        w2c = _refine(obj, img, K, dist, w2c)
    alt_err, alt_c2w = float("inf"), None
    if len(candidates) == 2 and len(starts) == 1:  # one tag: its other mirror solution is the alternative
        alt_err, alt_c2w = errors[1 - best], w2c_to_c2w(candidates[1 - best])
    return TagPose(w2c, w2c_to_c2w(w2c), rms(w2c), alt_err, alt_c2w)


def rotation_error_deg(R_a, R_b) -> np.ndarray:
    """Angle in degrees of ``R_a^T R_b`` for ``(..., 3, 3)`` rotations (or the rotation blocks of 4x4s).

    Example:
        >>> Rz = np.array([[0.0, -1, 0], [1, 0, 0], [0, 0, 1]])
        >>> float(rotation_error_deg(np.eye(3), Rz).round(6))
        90.0
    """
    from kornia.geometry.conversions import rotation_matrix_to_axis_angle

    A = np.asarray(R_a, dtype=np.float64)[..., :3, :3]
    B = np.asarray(R_b, dtype=np.float64)[..., :3, :3]
    rel = np.swapaxes(A, -1, -2) @ B
    # kornia's conversion goes through quaternions; clamp via the trace for robustness near 180 deg
    cos = np.clip((np.trace(rel, axis1=-2, axis2=-1) - 1) / 2, -1.0, 1.0)
    ang_trace = np.degrees(np.arccos(cos))
    aa = rotation_matrix_to_axis_angle(torch.from_numpy(rel.reshape(-1, 3, 3))).norm(dim=-1).numpy()
    ang = np.degrees(aa).reshape(rel.shape[:-2])
    return np.where(ang_trace > 179.0, ang_trace, ang)


def pose_outliers(c2ws, max_angle_deg: float = 25.0, factor: float = 3.0) -> list:
    """Frames (in capture order) whose pose disagrees with both neighbours.

    For each frame, the rotation angle to the previous and to the next frame is compared to the
    typical (median) step; a frame whose smaller angle exceeds ``max(max_angle_deg, factor x
    median step)`` is listed. Catches flipped IPPE solutions and misdetections in a walk-around.

    Returns:
        list of ``(index, angle_deg)``.

    Example:
        >>> from toolkit.cameras import orbit_poses
        >>> c = orbit_poses(12, 1.0, 30.0).double().numpy()
        >>> c[5, :3, :3] = c[5, :3, :3] @ np.diag([1.0, -1, -1])   # a flipped camera
        >>> [i for i, _ in pose_outliers(c)]
        [5]
    """
    c = np.asarray(c2ws, dtype=np.float64)
    if c.ndim != 3 or c.shape[1:] != (4, 4):
        raise ValueError(f"c2ws must have shape (N, 4, 4), got {c.shape}")
    n = c.shape[0]
    if n < 3:
        return []
    steps = rotation_error_deg(c[:-1], c[1:])
    thr = max(max_angle_deg, factor * float(np.median(steps)))
    out = []
    for i in range(n):
        nb = ([steps[i - 1]] if i > 0 else []) + ([steps[i]] if i < n - 1 else [])
        a = float(min(nb))
        if a > thr:
            out.append((i, round(a, 2)))
    return out


def correct_flips(poses, corners, K, dist, tag_size: float, max_error_px: float = 2.0) -> tuple:
    """Replace flipped IPPE solutions: for each frame of a sequence that disagrees with both
    neighbours (:func:`pose_outliers`), if IPPE's other solution, refined, agrees with them (within
    half the disagreement) and fits the corners within ``max_error_px``, use it instead.

    Args:
        poses: list of :class:`TagPose` in capture order; corners: list of their ``(4, 2)`` corners.

    Returns:
        ``(poses, corrected indices)``; the input list is not modified.

    Example:
        >>> from toolkit.cameras import orbit_poses
        >>> from toolkit.calibration.synthetic import project_points
        >>> K = np.array([[500.0, 0, 320], [0, 500, 240], [0, 0, 1]])
        >>> c2ws = orbit_poses(24, 0.4, 50.0).double().numpy()
        >>> uvs = [project_points(tag_object_points(0.05), K, np.zeros(5), c) for c in c2ws]
        >>> poses = [solve_tag_pose(uv, K, np.zeros(5), 0.05) for uv in uvs]
        >>> p = poses[3]; poses[3] = TagPose(np.linalg.inv(p.alt_c2w), p.alt_c2w, p.alt_error_px, p.error_px, p.c2w)
        >>> fixed, idx = correct_flips(poses, uvs, K, np.zeros(5), 0.05)
        >>> idx, np.allclose(fixed[3].c2w, c2ws[3], atol=1e-6)
        ([3], True)
    """
    poses = list(poses)
    if len(poses) != len(corners):
        raise ValueError(f"poses and corners must have the same length, got {len(poses)} and {len(corners)}")
    if len(poses) < 3:
        return poses, []
    obj = tag_object_points(float(tag_size))
    c2ws = np.stack([p.c2w for p in poses])
    fixed = []
    for i, ang in pose_outliers(c2ws):
        p = poses[i]
        if p.alt_c2w is None:
            continue
        nb = [j for j in (i - 1, i + 1) if 0 <= j < len(poses)]
        w2c = _refine(obj, corners[i], K, dist, np.linalg.inv(p.alt_c2w))
        c2w = w2c_to_c2w(w2c)
        err = float(np.sqrt(np.mean(reprojection_errors(obj, corners[i], K, dist, w2c) ** 2)))
        if err <= max_error_px and min(float(rotation_error_deg(c2w, c2ws[j])) for j in nb) < ang / 2:
            poses[i] = TagPose(w2c, c2w, err, p.error_px, p.c2w)
            fixed.append(i)
    return poses, fixed
