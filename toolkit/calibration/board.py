"""Tag and board geometry: the corners of one square tag, of a printed grid of tags, of a layout
read from JSON, and of a layout inferred from photos of a rigid sheet.

Object points are in metres (whatever unit ``tag_size`` is given in), in ArUco corner order
(top-left, top-right, bottom-right, bottom-left of the printed tag), on the plane ``z = 0`` with
z out of the paper.
"""

from __future__ import annotations

import json
import os
from collections import Counter
from typing import Sequence

import cv2
import numpy as np

from ..cameras import K_to_opencv, pixels_to_opencv
from .detection import TagDetection

__all__ = ["tag_object_points", "grid_board", "load_board", "infer_board", "refine_board"]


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


def _tag_w2c(corners, K_cv, dist, obj) -> np.ndarray:
    """World-to-camera ``(4, 4)`` of one tag (IPPE_SQUARE + LM); ``K_cv`` in OpenCV's convention."""
    img = pixels_to_opencv(corners).reshape(4, 1, 2)
    ok, rvec, tvec = cv2.solvePnP(obj, img, K_cv, dist, flags=cv2.SOLVEPNP_IPPE_SQUARE)
    if not ok:
        raise ValueError("corners: IPPE found no pose (degenerate tag corners)")
    rvec, tvec = cv2.solvePnPRefineLM(obj, img, K_cv, dist, rvec, tvec,
                                      (cv2.TERM_CRITERIA_EPS + cv2.TERM_CRITERIA_COUNT, 50, 1e-12))
    w2c = np.eye(4)
    w2c[:3, :3] = cv2.Rodrigues(rvec)[0]
    w2c[:3, 3] = tvec.reshape(3)
    return w2c


def infer_board(detections: Sequence[Sequence[TagDetection]], K, dist, tag_size: float, min_photos: int = 2) -> dict:
    """Infer the layout of tags printed on one rigid flat sheet from photos that show several of them.

    Each tag's pose is solved in each photo (with a first calibration ``K``, ``dist``; OpenCV's
    ``SOLVEPNP_IPPE_SQUARE`` and LM refinement, as :func:`~toolkit.calibration.poses.solve_tag_pose`
    does, without its flip bookkeeping); the corners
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
    counts = Counter(d.tag_id for dets in detections for d in dets)
    if not counts:
        raise ValueError("detections: no tag detected in any photo")
    ref = counts.most_common(1)[0][0]
    obj = tag_object_points(tag_size)
    Kc = K_to_opencv(K)
    dist = np.asarray(dist, dtype=np.float64).reshape(-1)
    objh = np.c_[obj, np.ones(4)]
    acc: dict = {}
    for dets in detections:
        by = {d.tag_id: d for d in dets}
        if ref not in by or len(by) < 2:
            continue
        T_ref = _tag_w2c(by[ref].corners, Kc, dist, obj)
        inv_ref = np.linalg.inv(T_ref)
        for t, d in by.items():
            if t != ref:
                T_t = _tag_w2c(d.corners, Kc, dist, obj)
                acc.setdefault(t, []).append((inv_ref @ T_t @ objh.T).T[:, :3])
    board = {ref: obj}
    for t, cs in acc.items():
        if len(cs) >= min_photos:
            c = np.median(np.stack(cs), axis=0)
            c[:, 2] = 0.0
            board[t] = c
    return board


def refine_board(detections: Sequence[Sequence[TagDetection]], board: dict, K, dist, w2cs) -> dict:
    """Re-measure a board's tag corners from calibrated photos: triangulate every corner (linear,
    from all the photos that see its tag) given each photo's pose ``w2cs[i]`` (world = board frame).

    A printed sheet is rarely perfectly flat and an inferred layout carries the first calibration's
    errors; the triangulated corners follow the real sheet. The result is not planar in general
    (calibrate with it from a first estimate of K, see ``calibrate_camera(init=...)``).

    Args:
        detections: per photo, its tags; board: ``{tag_id: (4, 3)}``; K, dist: the camera (toolkit
            convention); w2cs: per photo ``(4, 4)`` world-to-camera, or None for photos not used.

    Returns:
        ``{tag_id: (4, 3)}`` for the tags seen in at least two posed photos (others keep their corners).

    Example:
        >>> from toolkit.calibration.synthetic import project_points, random_poses
        >>> K = np.array([[300.0, 0, 160], [0, 300, 120], [0, 0, 1]])
        >>> true = grid_board(2, 1, 0.04, 0.01)
        >>> c2ws = random_poses(4, seed=2)
        >>> dets = [[TagDetection(t, project_points(c, K, np.zeros(5), p)) for t, c in true.items()] for p in c2ws]
        >>> guess = {t: c + [0.002, 0, 0.001] for t, c in true.items()}
        >>> b = refine_board(dets, guess, K, np.zeros(5), [np.linalg.inv(p) for p in c2ws])
        >>> float(np.abs(b[1] - true[1]).max()) < 1e-6
        True
    """
    Kc = K_to_opencv(K)
    dist = np.asarray(dist, dtype=np.float64).reshape(-1)
    rows: dict = {}
    for dets, w2c in zip(detections, w2cs):
        if w2c is None:
            continue
        P = np.asarray(w2c, dtype=np.float64)[:3]
        for d in dets:
            if d.tag_id not in board:
                continue
            xy = cv2.undistortPoints(pixels_to_opencv(d.corners).reshape(-1, 1, 2), Kc, dist).reshape(4, 2)
            for c in range(4):
                rows.setdefault((d.tag_id, c), []).append(np.stack([xy[c, 0] * P[2] - P[0], xy[c, 1] * P[2] - P[1]]))
    out = {}
    for t, corners in board.items():
        if any(len(rows.get((t, c), [])) < 2 for c in range(4)):
            out[t] = np.asarray(corners, dtype=np.float64)
            continue
        pts = []
        for c in range(4):
            _, _, vt = np.linalg.svd(np.concatenate(rows[(t, c)]))
            X = vt[-1]
            pts.append(X[:3] / X[3])
        out[t] = np.array(pts)
    return out
