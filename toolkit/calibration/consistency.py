"""How well a capture's photos agree with one another on the floor, with no model.

Photo ``j`` is warped into photo ``i`` through the plane ``z = 0`` (the tag's plane: the floor the
object stands on) with the packaged poses and K, and the two are compared on the floor they both
see, outside the scene box's footprint (the object and the page on it are not floor). What differs
there is pose error, the floor's departure from the plane, view-dependent light (sheen) and
exposure: no static model of the floor fits the photos better than they agree with one another.
A per-channel gain between the two (their median ratio) says how much of it is brightness: photos taken a few
centimetres apart that differ by a gain are an exposure that changed between them, which a phone's
exposure lock (AE/AF lock) prevents.

``toolkit capture`` reports each photo against its nearest neighbour (:func:`exposure_check`) and
warns when the exposure varies; ``benchmarks/capture_photo_consistency.py`` tabulates every pair
by the distance between the cameras.
"""

from __future__ import annotations

import cv2
import numpy as np

from ..metrics import mse_to_psnr

__all__ = ["floor_agreement", "exposure_check"]

#: a median gain between neighbouring photos beyond this (|log gain|: 4 %) is reported as varying exposure
EXPOSURE_WARN_LOG_GAIN = 0.04


def _psnr(a, b) -> float:
    return mse_to_psnr(max(float(((a - b) ** 2).mean()), 1e-12))


def floor_agreement(images, c2ws, K, aabb, pairs=None, blurs=(0, 2, 8), max_distance: float | None = None,
                    margin: float | None = None, min_overlap: float = 0.05, max_width: int = 400) -> list[dict]:
    """Agreement on the floor of pairs of photos, each warped into the other through ``z = 0``.

    Args:
        images: ``N`` photos ``(H, W, 3)`` (an array or a list; uint8 or floats in [0, 1]), pinhole
            (undistorted) with ``K``.
        c2ws: ``(N, 4, 4)`` camera-to-world (OpenCV axes, world z up from the floor).
        K: ``(3, 3)`` intrinsics (pixel centres at +0.5); aabb: the scene box ``[xmin, ymin, zmin, xmax, ymax, zmax]``.
        pairs: ``(i, j)`` pairs to compare (``j`` warped into ``i``); default every ordered pair.
        blurs: Gaussian sigmas (pixels) at which the PSNR is measured; the gain is measured at the
            first (the sharpest: a blur mixes a dark void beside the floor into it) and applied at the last.
        max_distance: floor points at most this far from camera ``i`` (default: 3 x the median camera
            distance to the box's centre); margin: how far beyond the box's footprint the floor starts
            (default: a tenth of the box's longest side).
        min_overlap: pairs sharing less floor than this share of the frame are left out.
        max_width: photos wider than this are compared downscaled (area filter, K scaled).

    Returns:
        one dict per compared pair: ``i``, ``j``, ``distance`` (between the cameras, world units),
        ``overlap`` (share of photo i's pixels compared), ``psnr`` (``{sigma: dB}``), ``gain_psnr``
        (at the last sigma, after photo j's per-channel gain: the median ratio of the two photos at the first,
        robust to floor that only one of them sees) and ``log_gain`` (mean ``|log gain|`` over the channels;
        NaN where less than 1 % of the frame is floor bright enough for a ratio: a dark or black floor).

    Example:
        >>> from toolkit.cameras import orbit_poses
        >>> K = np.array([[40.0, 0, 32], [0, 40, 24], [0, 0, 1]])
        >>> c2w = orbit_poses(2, 1.0, elevation_deg=50.0).numpy().astype(np.float64)  # looking down at the floor
        >>> flat = np.full((2, 48, 64, 3), 0.5)
        >>> r = floor_agreement(flat, c2w, K, [-0.1, -0.1, 0, 0.1, 0.1, 0.1], blurs=(0,))
        >>> len(r), round(r[0]["log_gain"], 6), r[0]["psnr"][0] > 100
        (2, 0.0, True)
    """
    c2ws = np.asarray(c2ws, dtype=np.float64)
    K = np.asarray(K, dtype=np.float64).copy()
    box = np.asarray(aabb, dtype=np.float64).reshape(6)
    H, W = np.asarray(images[0]).shape[:2]
    size = None
    if W > max_width:
        size = (max_width, max(8, int(round(H * max_width / W))))
        K[0] *= size[0] / W
        K[1] *= size[1] / H
    # one photo at a time to float (and to the comparison's size): full-resolution photos are never copied whole
    imgs = []
    for im in images:
        im = np.asarray(im)
        im = im.astype(np.float32) / 255.0 if im.dtype == np.uint8 else im.astype(np.float32)
        imgs.append(im if size is None else cv2.resize(im, size, interpolation=cv2.INTER_AREA))
    imgs = np.stack(imgs)
    N, H, W, _ = imgs.shape
    centre = (box[:3] + box[3:]) / 2
    if max_distance is None:
        max_distance = 3.0 * float(np.median(np.linalg.norm(c2ws[:, :3, 3] - centre, axis=1)))
    if margin is None:
        margin = 0.1 * float((box[3:] - box[:3]).max())
    u, v = np.meshgrid(np.arange(W) + 0.5, np.arange(H) + 0.5)
    rays = np.linalg.inv(K) @ np.stack([u, v, np.ones_like(u)], -1).reshape(-1, 3).T  # (3, H W)
    blurred = {s: [im if s == 0 else cv2.GaussianBlur(im, (0, 0), s) for im in imgs] for s in blurs}
    if pairs is None:
        pairs = [(i, j) for i in range(N) for j in range(N) if i != j]
    floor_cache = {}
    out = []
    for i, j in pairs:
        if i not in floor_cache:
            d = (c2ws[i, :3, :3] @ rays).T
            o = c2ws[i, :3, 3]
            t = -o[2] / np.where(np.abs(d[:, 2]) > 1e-9, d[:, 2], -1e-9)
            X = o + t[:, None] * d
            floor = (d[:, 2] < 0) & (t > 0) & (t * np.linalg.norm(d, axis=1) < max_distance)
            floor &= ~((X[:, 0] > box[0] - margin) & (X[:, 0] < box[3] + margin) &
                       (X[:, 1] > box[1] - margin) & (X[:, 1] < box[4] + margin))
            floor_cache[i] = (X, floor)
        X, floor = floor_cache[i]
        w2c = np.linalg.inv(c2ws[j])
        q = (K @ ((w2c[:3, :3] @ X.T).T + w2c[:3, 3]).T).T
        z = np.where(np.abs(q[:, 2]) > 1e-9, q[:, 2], 1e-9)
        qu, qv = q[:, 0] / z, q[:, 1] / z
        ok = (floor & (q[:, 2] > 0) & (qu > 2) & (qu < W - 2) & (qv > 2) & (qv < H - 2)).reshape(H, W)
        if ok.mean() < min_overlap:
            continue
        mx, my = (qu - 0.5).reshape(H, W).astype(np.float32), (qv - 0.5).reshape(H, W).astype(np.float32)
        psnr, pix = {}, {}
        for s in blurs:
            pix[s] = blurred[s][i][ok], cv2.remap(blurred[s][j], mx, my, cv2.INTER_LINEAR)[ok]
            psnr[s] = _psnr(*pix[s])
        a, b = pix[blurs[0]]
        # the gain: the median log ratio per channel (robust to what one photo sees and the other
        # does not, e.g. floor behind the object), over pixels bright enough for a ratio to mean something
        lit = (a > 0.05).all(1) & (b > 0.05).all(1)
        enough = lit.sum() >= max(16, 0.01 * H * W)
        log_gain = np.median(np.log(a[lit]) - np.log(b[lit]), axis=0) if enough else np.zeros(3)
        gain = np.exp(log_gain)
        a, b = pix[blurs[-1]]
        out.append({"i": int(i), "j": int(j), "distance": float(np.linalg.norm(c2ws[i, :3, 3] - c2ws[j, :3, 3])),
                    "overlap": float(ok.mean()), "psnr": psnr, "gain_psnr": _psnr(a, b * gain),
                    "log_gain": float(np.abs(log_gain).mean()) if enough else float("nan")})
    return out


def exposure_check(images, c2ws, K, aabb, close: float = 0.15, min_pairs: int = 5) -> dict:
    """Each photo against its nearest neighbour on the floor: the capture report's ``photo_agreement``.

    Only neighbours closer than ``close`` x the median camera distance to the box's centre judge the
    exposure: from further apart a glossy floor's look changes with the view too (figures for the
    mouse capture in benchmarks/results/capture_mouse_history.md), which no exposure lock removes.

    Returns ``{"pairs", "median_camera_distance", "median_psnr_db", "median_abs_log_gain",
    "close_pairs", "exposure_varies"}``: ``exposure_varies`` is whether the median gain between
    close neighbours exceeds 4 % (``None``: fewer than ``min_pairs`` close neighbours, not judged);
    ``{"pairs": 0}`` when no two photos share enough lit floor.

    Example:
        >>> exposure_check(np.zeros((1, 8, 8, 3), np.uint8), np.eye(4)[None], np.eye(3), [0, 0, 0, 1, 1, 1])
        {'pairs': 0}
    """
    c2ws = np.asarray(c2ws, dtype=np.float64)
    pos = c2ws[:, :3, 3]
    if len(pos) < 2:
        return {"pairs": 0}
    dist = np.linalg.norm(pos[:, None] - pos[None], axis=2)
    np.fill_diagonal(dist, np.inf)
    rows = floor_agreement(images, c2ws, K, aabb, pairs=[(i, int(np.argmin(dist[i]))) for i in range(len(pos))], blurs=(0, 8))
    rows = [r for r in rows if np.isfinite(r["log_gain"])]
    if not rows:
        return {"pairs": 0}
    box = np.asarray(aabb, dtype=np.float64).reshape(6)
    near = close * float(np.median(np.linalg.norm(pos - (box[:3] + box[3:]) / 2, axis=1)))
    judged = [r["log_gain"] for r in rows if r["distance"] <= near]
    g = float(np.median([r["log_gain"] for r in rows]))
    return {"pairs": len(rows), "median_camera_distance": round(float(np.median([r["distance"] for r in rows])), 5),
            "median_psnr_db": round(float(np.median([r["psnr"][0] for r in rows])), 2),
            "median_abs_log_gain": round(g, 4), "close_pairs": len(judged),
            "exposure_varies": bool(np.median(judged) > EXPOSURE_WARN_LOG_GAIN) if len(judged) >= min_pairs else None}
