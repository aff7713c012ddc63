"""The geometry of a capture's scene: the train/val split, the cameras' angular coverage, near/far,
the scene box most cameras see, the test orbit, and the phase of
:func:`~toolkit.calibration.capture.capture_dataset` that lays them out (:func:`lay_out_scene`).

Example:
    >>> split_indices(5, 0.2)
    ([0, 1, 3, 4], [2])
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .._checks import check_array_shape, check_in_interval, check_not_empty, check_positive_int, check_positive_number

__all__ = ["split_indices", "coverage", "near_far", "scene_box", "point_nearest_axes", "box_near_far", "orbit_around",
           "SceneLayout", "lay_out_scene"]


def split_indices(n: int, val_fraction: float = 0.1) -> tuple:
    """Deterministic train/val split of ``n`` ordered frames: every k-th frame (k = 1/val_fraction)
    goes to val, spread over the sequence; at least one val frame when ``n >= 2``.

    Returns:
        ``(train_indices, val_indices)`` as sorted lists.

    Example:
        >>> split_indices(10, 0.2)
        ([0, 1, 3, 4, 5, 6, 8, 9], [2, 7])
    """
    check_positive_int("n", n)
    check_in_interval("val_fraction", val_fraction, 0.0, 1.0)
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
    check_not_empty("positions", p, "holds no camera")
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
    check_not_empty("positions", p, "holds no camera")
    d = np.linalg.norm(p, axis=1)
    r = check_positive_number("object_radius", 0.75 * float(np.median(d)) if object_radius is None else object_radius)
    near = max(float(d.min()) - r, 0.05 * float(d.min()))
    return round(near, 6), round(float(d.max()) + r, 6)


def point_nearest_axes(c2ws) -> np.ndarray:
    """Least-squares point nearest every camera's optical axis (the point the photos are aimed at),
    ``(3,)`` from ``(N, 4, 4)`` camera-to-world (OpenCV axes, the axis is +z), N >= 2.

    Example:
        >>> from toolkit.cameras import orbit_poses
        >>> p = point_nearest_axes(orbit_poses(6, 3.0, 20.0, target=(0.0, 0.0, 0.5)).double().numpy())
        >>> np.round(p, 6).tolist()
        [0.0, 0.0, 0.5]
    """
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
    c2ws = check_not_empty("c2ws", check_array_shape("c2ws", np.asarray(c2ws, dtype=np.float64), ("N", 4, 4)),
                           "holds no camera")
    K = check_array_shape("K", np.asarray(K, dtype=np.float64), (3, 3))
    n = len(c2ws)
    need = int(min(n, max(min_views, int(np.ceil(view_fraction * n)))))
    centre = point_nearest_axes(c2ws) if n >= 2 else c2ws[0, :3, 3] + c2ws[0, :3, 2]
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
    sel = check_not_empty("c2ws", pts[count >= need],
                          f"no point is seen by {need} of the {n} cameras (are they looking at one place?)")
    cell = g[1] - g[0]
    lo, hi = sel.min(0) - cell, sel.max(0) + cell
    if ground_z is not None:
        lo[2] = ground_z - 0.02 * float(np.max(hi - lo))
    near, far = box_near_far(c2ws, np.concatenate([lo, hi]))
    return {"aabb": [round(float(v), 6) for v in np.concatenate([lo, hi])],
            "center_of_view": [round(float(v), 6) for v in centre], "near": round(near, 6), "far": round(far, 6),
            "min_views": need,
            "method": f"bounding box of the points seen by at least {need} of the {n} cameras (in front, inside the "
                      f"image) in a cube of half side {half:.4g} (the median camera distance) around the point "
                      "nearest all optical axes" + ("" if ground_z is None else f", above the tag's plane z = {ground_z:g}")}


def box_near_far(c2ws, aabb) -> tuple:
    """``(near, far)`` of cameras ``(N, 4, 4)`` around a box ``[xmin, ymin, zmin, xmax, ymax, zmax]``:
    0.9 x the smallest camera distance to the box (at least 1 % of far), and the largest distance
    from a camera to a box corner.

    Example:
        >>> c2ws = np.eye(4)[None].copy(); c2ws[0, :3, 3] = [0, 0, -2]
        >>> box_near_far(c2ws, [-1, -1, -1, 1, 1, 1])
        (0.9, 3.3166247903554)
    """
    box = np.asarray(aabb, dtype=np.float64).reshape(6)
    lo, hi = box[:3], box[3:]
    corners = np.array([[x, y, z] for x in (lo[0], hi[0]) for y in (lo[1], hi[1]) for z in (lo[2], hi[2])])
    cams = np.asarray(c2ws, dtype=np.float64)[:, :3, 3]
    to_box = np.linalg.norm(np.maximum(np.maximum(lo - cams, cams - hi), 0.0), axis=1)
    far = float(np.linalg.norm(cams[:, None] - corners[None], axis=-1).max())
    return max(0.9 * float(to_box.min()), 0.01 * far), far


def orbit_around(n: int, radius: float, elevation_deg: float, target) -> np.ndarray:
    """``n`` camera-to-world poses ``(n, 4, 4)`` float64 circling ``target`` at ``radius`` and
    ``elevation_deg`` (clipped to +-89 deg), looking at it (:func:`toolkit.cameras.orbit_poses`).

    Example:
        >>> orbit_around(4, 1.0, 30.0, (0, 0, 0)).shape
        (4, 4, 4)
    """
    from toolkit.cameras import orbit_poses

    return orbit_poses(n, radius=radius, elevation_deg=float(np.clip(elevation_deg, -89.0, 89.0)),
                       target=tuple(float(v) for v in target)).double().numpy()


@dataclass(frozen=True)
class SceneLayout:
    """Where a capture's frames go and what space they span: ``c2ws`` ``(N, 4, 4)`` float64 (OpenCV
    axes), ``train`` / ``val`` frame indices, ``coverage`` (:func:`coverage`), ``distances`` ``(N,)``
    of the cameras to the centre, ``box`` (:func:`scene_box`), ``near`` / ``far``, and ``c2ws_test``
    ``(n_test, 4, 4)`` (the test orbit)."""

    c2ws: np.ndarray
    train: list
    val: list
    coverage: dict
    distances: np.ndarray
    box: dict
    near: float
    far: float
    c2ws_test: np.ndarray


def lay_out_scene(c2ws, K, width: int, height: int, split) -> SceneLayout:
    """Split the posed frames, measure their coverage, find the scene box and near/far, and put the
    test orbit at the cameras' median distance and elevation around ``split.center``.

    Args:
        c2ws: ``(N, 4, 4)`` camera-to-world of the frames in capture order; K: ``(3, 3)`` intrinsics of
            the packaged ``width`` x ``height`` images; split: a
            :class:`~toolkit.calibration.capture_settings.SplitSettings`.

    Example:
        >>> from toolkit.cameras import orbit_poses
        >>> from toolkit.calibration.capture_settings import SplitSettings
        >>> K = np.array([[100.0, 0, 50], [0, 100, 50], [0, 0, 1]])
        >>> c2ws = orbit_poses(10, 4.0, 30.0).double().numpy()
        >>> lay = lay_out_scene(c2ws, K, 100, 100, SplitSettings(val_fraction=0.2, n_test=3))
        >>> lay.val, lay.c2ws_test.shape
        ([2, 7], (3, 4, 4))
    """
    c2ws = np.asarray(c2ws, dtype=np.float64)
    center = np.asarray(split.center, dtype=np.float64)
    positions = c2ws[:, :3, 3]
    train, val = split_indices(len(c2ws), split.val_fraction)
    cov = coverage(positions, center)
    box = scene_box(c2ws, K, width, height, view_fraction=split.view_fraction, ground_z=0.0)
    if split.object_radius is not None:
        near, far = near_far(positions, center, split.object_radius)
    else:
        near, far = box["near"], box["far"]
    d = np.linalg.norm(positions - center, axis=1)
    el_med = float(np.median(cov["elevation_deg"]))
    c2ws_test = orbit_around(split.n_test, float(np.median(d)), el_med, center) if split.n_test > 0 else np.zeros((0, 4, 4))
    return SceneLayout(c2ws=c2ws, train=train, val=val, coverage=cov, distances=d, box=box, near=near, far=far,
                       c2ws_test=c2ws_test)
