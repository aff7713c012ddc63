"""The world frame of a tagless structure-from-motion capture: no photo shows a usable tag, so the
reconstruction alone fixes the frame (:func:`tagless_frame`).

- up: the normal of the floor, the largest plane of sparse points within ``max_tilt_deg`` of the
  cameras' mean up vector (:func:`camera_up`, :func:`floor_plane`); the cameras' mean up when no
  such plane holds enough points;
- origin: on the floor (z = 0, what the ``room`` background model's floor needs), below the point
  nearest all optical axes (:func:`~toolkit.calibration.capture_scene.point_nearest_axes`);
- scale: the median camera distance to that point is 1 (:data:`TAGLESS_UNIT`);
- x: towards the first camera (its azimuth is 0).

:func:`points_box` is the robust box of the sparse points seen by several photos.

Example:
    >>> c2ws = np.tile(np.eye(4), (2, 1, 1)); c2ws[1, :3, :3] = np.diag([-1.0, 1.0, -1.0])
    >>> camera_up(c2ws).tolist()
    [-0.0, -1.0, -0.0]
"""

from __future__ import annotations

import numpy as np

from .capture_scene import point_nearest_axes
from .sfm_align import Similarity

__all__ = ["TAGLESS_UNIT", "camera_up", "floor_plane", "tagless_frame", "points_box"]

#: The unit of a tagless capture's world.
TAGLESS_UNIT = "scene units, the median camera distance = 1"


def camera_up(c2ws) -> np.ndarray:
    """The cameras' mean up vector, normalised: each camera's up is its -y axis (OpenCV axes).

    Example:
        >>> camera_up(np.eye(4)[None]).tolist()
        [-0.0, -1.0, -0.0]
    """
    up = -np.asarray(c2ws, dtype=np.float64)[:, :3, 1].mean(0)
    n = float(np.linalg.norm(up))
    if n < 1e-9:
        raise ValueError("the cameras' up vectors cancel out: no up direction (are the photos rotated every way?)")
    return up / n


def floor_plane(points, up, tol: float, max_tilt_deg: float = 60.0, min_fraction: float = 0.15,
                above=None, trials: int = 300, seed: int = 0):
    """The largest plane of ``points`` ``(P, 3)`` (RANSAC over point triples, inliers within
    ``tol``) whose normal lies within ``max_tilt_deg`` of ``up`` and with 90 % of the ``above``
    points ``(M, 3)`` (the cameras) on its upper side: ``(normal, height, fraction)`` with the
    normal on ``up``'s side and ``normal . x = height`` on the plane, refitted on its inliers; None
    when no such plane holds ``min_fraction`` of the points. (A few photos on one side of an object
    look down at it: their mean up leans towards them by tens of degrees, hence the wide tilt.)

    Example:
        >>> rng = np.random.default_rng(0)
        >>> floor = np.c_[rng.uniform(-1, 1, (200, 2)), np.full(200, 0.3)]
        >>> n, h, frac = floor_plane(np.r_[floor, rng.uniform(-1, 1, (50, 3))], [0.1, 0, 1], tol=0.01)
        >>> np.round(n, 3).tolist(), round(h, 3), frac >= 0.8
        ([-0.0, -0.0, 1.0], 0.3, True)
    """
    pts = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    up = np.asarray(up, dtype=np.float64) / np.linalg.norm(up)
    if len(pts) < 3:
        return None
    above = np.zeros((0, 3)) if above is None else np.asarray(above, dtype=np.float64).reshape(-1, 3)
    rng = np.random.default_rng(seed)
    cos_max = np.cos(np.radians(max_tilt_deg))
    best, best_count = None, 0
    for _ in range(trials):
        a, b, c = pts[rng.choice(len(pts), 3, replace=False)]
        n = np.cross(b - a, c - a)
        if np.linalg.norm(n) < 1e-12:
            continue
        n = n / np.linalg.norm(n)
        n = n if n @ up >= 0 else -n
        if n @ up < cos_max or (len(above) and np.mean(above @ n > n @ a) < 0.9):
            continue
        inl = np.abs(pts @ n - n @ a) <= tol
        if inl.sum() > best_count:
            best, best_count = inl, int(inl.sum())
    if best is None or best_count < min_fraction * len(pts):
        return None
    q = pts[best]
    n = np.linalg.svd(q - q.mean(0))[2][2]
    n = n if n @ up >= 0 else -n
    return n, float(n @ q.mean(0)), best_count / len(pts)


def _horizontal(v, z) -> np.ndarray:
    """``v`` projected onto the plane normal to ``z``, normalised (any horizontal axis if ``v`` is vertical)."""
    h = v - (v @ z) * z
    if np.linalg.norm(h) < 1e-9:
        h = np.cross(z, [1.0, 0.0, 0.0] if abs(z[0]) < 0.9 else [0.0, 1.0, 0.0])
    return h / np.linalg.norm(h)


def tagless_frame(c2ws, points_xyz, points_track=None, min_track: int = 3) -> tuple:
    """The similarity from a reconstruction's frame to the tagless world (see the module docstring)
    and what fixed it: ``(Similarity, info)``, ``info`` with ``unit``, ``up_from``, ``floor_fraction``
    (the floor plane's share of the points, None without a plane) and ``camera_up_vs_floor_deg``.

    Args:
        c2ws: ``(N, 4, 4)`` the registered cameras (OpenCV axes); points_xyz ``(P, 3)``: the sparse
            points, points_track ``(P,)`` how many photos see each (the floor is fitted to those
            seen by at least ``min_track``, all of them when fewer than 20 are).

    Example:
        >>> from toolkit.cameras import orbit_poses
        >>> c2ws = orbit_poses(8, 2.0, 30.0).double().numpy()
        >>> sim, info = tagless_frame(c2ws, np.zeros((0, 3)))
        >>> cams, centre = sim(c2ws[:, :3, 3]), sim(point_nearest_axes(c2ws))
        >>> round(float(np.median(np.linalg.norm(cams - centre, axis=1))), 6), info["up_from"]
        (1.0, "the cameras' mean up vector")
    """
    c2ws = np.asarray(c2ws, dtype=np.float64)
    pts = np.asarray(points_xyz, dtype=np.float64).reshape(-1, 3)
    if points_track is not None and np.sum(np.asarray(points_track) >= min_track) >= 20:
        pts = pts[np.asarray(points_track) >= min_track]
    centre = point_nearest_axes(c2ws)
    dist = float(np.median(np.linalg.norm(c2ws[:, :3, 3] - centre, axis=1)))
    if not dist > 0:
        raise ValueError("the registered cameras all sit at the point they look at: no scale")
    up0 = camera_up(c2ws)
    plane = floor_plane(pts, up0, tol=0.01 * dist, above=c2ws[:, :3, 3])
    if plane is not None:
        z, height, fraction = plane
        up_from = f"the floor: the plane of {100 * fraction:.0f} % of the sparse points"
    else:
        z, fraction = up0, None
        height = float(np.percentile(pts @ z, 2)) if len(pts) else float(min(c2ws[:, :3, 3] @ z))
        up_from = "the cameras' mean up vector"
    origin = centre - (centre @ z - height) * z
    x = _horizontal(c2ws[0, :3, 3] - origin, z)
    R = np.stack([x, np.cross(z, x), z])
    scale = 1.0 / dist
    sim = Similarity(scale=scale, R=R, t=-scale * R @ origin, inliers=np.ones(len(c2ws), dtype=bool), rms=0.0)
    tilt = float(np.degrees(np.arccos(np.clip(up0 @ z, -1.0, 1.0))))
    return sim, {"unit": TAGLESS_UNIT, "up_from": up_from, "floor_fraction": None if fraction is None else round(fraction, 4),
                 "camera_up_vs_floor_deg": round(tilt, 3)}


def points_box(points_xyz, points_track=None, min_track: int = 3, percentile: float = 0.5) -> np.ndarray | None:
    """The robust box ``[xmin, ymin, zmin, xmax, ymax, zmax]`` of the points seen by at least
    ``min_track`` photos: the ``percentile`` and ``100 - percentile`` of each axis; None when fewer
    than 20 points are seen that often.

    Example:
        >>> pts = np.r_[np.random.default_rng(0).uniform(-1, 1, (999, 3)), [[50.0, 0, 0]]]
        >>> box = points_box(pts, percentile=0.5); bool(box[3] < 1.0 and box[0] > -1.0)
        True
    """
    pts = np.asarray(points_xyz, dtype=np.float64).reshape(-1, 3)
    if points_track is not None:
        pts = pts[np.asarray(points_track) >= min_track]
    if len(pts) < 20:
        return None
    return np.concatenate([np.percentile(pts, percentile, axis=0), np.percentile(pts, 100 - percentile, axis=0)])
