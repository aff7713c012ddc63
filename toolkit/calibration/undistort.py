"""Undistortion, the area where a distortion model holds, cropping and resizing, each with the
matching change of K.

Everything here maps *forward* (undistorted -> distorted, OpenCV's closed-form model through
kornia's ``distort_points``), never iteratively backward: a fitted polynomial that folds back
inside the frame (``r (1 + k1 r^2 + k2 r^4)`` decreasing past some radius, as phone calibrations
whose photos miss the image corners give) would make an iterative undistortion diverge there.
:func:`distortion_validity` finds, per direction, the undistorted radius up to which the model is
one-to-one; :func:`undistort_camera` picks the new K (``alpha`` 0: only valid pixels, 1: every
modelled source pixel kept, as ``cv2.getOptimalNewCameraMatrix``) and :func:`undistort` samples.

K is in the toolkit convention (pixel centres at +0.5) on input and output. kornia's
``undistort_image`` samples at integer pixel centres, so :func:`undistort` hands it K with cx, cy
minus 0.5 (and the output keeps the same K, as ``cv2.undistort`` does). A crop by ``(x0, y0)``
shifts the principal point by ``(-x0, -y0)``; a resize by ``(sx, sy)`` multiplies K's first two
rows by ``(sx, sy)`` exactly, because in the +0.5 convention continuous coordinates scale with the
image.
"""

from __future__ import annotations

import numpy as np
import torch

from ..cameras import pixels_to_opencv

__all__ = ["distort_normalized", "distortion_validity", "within_valid", "undistort_camera", "undistort", "valid_box",
           "crop", "resize", "undistort_crop_resize"]


def _as_float_chw(image):
    if isinstance(image, np.ndarray):
        if image.ndim != 3 or image.shape[2] not in (1, 3, 4):
            raise ValueError(f"image must be (H, W, C) with C in 1, 3, 4, got {image.shape}")
        t = torch.from_numpy(np.array(image, copy=True)).permute(2, 0, 1).float()
        if image.dtype == np.uint8:
            t = t / 255.0
        return t, True, image.dtype
    if isinstance(image, torch.Tensor):
        if image.ndim < 3:
            raise ValueError(f"image must be a (..., C, H, W) tensor, got {tuple(image.shape)}")
        return (image if image.is_floating_point() else image.float() / 255.0), False, image.dtype
    raise ValueError(f"image must be a numpy (H, W, C) array or a (..., C, H, W) tensor, got {type(image).__name__}")


def _back(t, was_numpy, dtype):
    if not was_numpy:
        return t if dtype.is_floating_point else (t * 255).round().clamp(0, 255).to(dtype)
    arr = t.permute(1, 2, 0).numpy()
    if dtype == np.uint8:
        return np.clip(np.round(arr * 255.0), 0, 255).astype(np.uint8)
    return arr.astype(dtype)


def _check_K(K):
    K = np.asarray(K, dtype=np.float64)
    if K.shape != (3, 3):
        raise ValueError(f"K must have shape (3, 3), got {K.shape}")
    return K


def _check_dist(dist):
    dist = np.asarray(dist, dtype=np.float64).reshape(-1)
    if dist.shape[0] not in (4, 5, 8, 12, 14):
        raise ValueError(f"dist must have 4, 5, 8, 12 or 14 coefficients, got {dist.shape[0]}")
    if not np.all(np.isfinite(dist)):
        raise ValueError(f"dist must be finite, got {dist.tolist()}")
    return dist


def _check_size(width, height):
    if not (isinstance(width, (int, np.integer)) and isinstance(height, (int, np.integer)) and width > 0 and height > 0):
        raise ValueError(f"width and height must be positive integers, got {width!r}, {height!r}")
    return int(width), int(height)


def distort_normalized(xy, dist) -> np.ndarray:
    """OpenCV's distortion model on normalized camera coordinates (kornia ``distort_points`` with K = I).

    Args:
        xy: ``(..., 2)`` undistorted normalized coordinates ``(X/Z, Y/Z)``.
        dist: ``(n,)`` OpenCV coefficients ``(k1, k2, p1, p2[, k3[, k4, k5, k6, ...]])``.

    Returns:
        ``(..., 2)`` distorted normalized coordinates (float64).

    Example:
        >>> distort_normalized(np.array([[0.5, 0.0]]), np.array([0.2, 0, 0, 0, 0]))   # 0.5 (1 + 0.2 * 0.25)
        array([[0.525, 0.   ]])
    """
    from kornia.geometry.calibration import distort_points

    xy = np.asarray(xy, dtype=np.float64)
    dist = _check_dist(dist)
    if xy.shape[-1] != 2:
        raise ValueError(f"xy must have shape (..., 2), got {xy.shape}")
    flat = torch.from_numpy(np.ascontiguousarray(xy.reshape(-1, 2)))
    eye = torch.eye(3, dtype=torch.float64)
    out = distort_points(flat, eye, torch.from_numpy(dist))
    return out.numpy().reshape(xy.shape)


def distortion_validity(K, dist, width: int, height: int, n_dirs: int = 360, n_radii: int = 1200) -> dict:
    """Where a distortion model is one-to-one, and whether that covers the whole photo.

    Along each of ``n_dirs`` directions from the optical axis, the undistorted normalized radius
    ``r`` is increased until the distorted point stops moving outwards (its distance from the
    axis decreases: the radial fold of ``r (1 + k1 r^2 + k2 r^4 + ...)``) or the map's Jacobian
    turns singular (tangential and rational terms), or the distorted point is 1.5 x as far out as
    the photo's farthest corner (beyond the frame: nothing more to check).

    Args:
        K: ``(3, 3)`` toolkit-convention intrinsics; dist: OpenCV coefficients; width, height: the photo.

    Returns:
        dict with ``radius_per_dir`` ``(n_dirs,)`` (undistorted normalized radius up to which the map
        is one-to-one, per direction ``theta = 2 pi k / n_dirs``), ``valid_radius`` (its minimum: the
        model holds for every ray at most this far off axis, ``tan`` of the angle), ``valid_radius_px``
        (the smallest distance from the principal point, in photo pixels, at which the modelled area
        ends), ``frame_radius_px`` (the farthest photo corner from the principal point), ``folds``
        (the model folds before the frame's edge somewhere) and ``covers_frame`` (every border pixel
        of the photo lies in the modelled area).

    Example:
        >>> K = np.array([[1511.4, 0, 738.4], [0, 1508.5, 988.9], [0, 0, 1]])     # an iPhone, 1512 x 2016
        >>> v = distortion_validity(K, np.array([0.2233, -0.7951, -0.0053, -0.0038, 0]), 1512, 2016)
        >>> v["covers_frame"], round(v["valid_radius"], 2), v["valid_radius_px"] < v["frame_radius_px"]
        (False, 0.76, True)
        >>> distortion_validity(K, np.array([0.1, 0, 0, 0, 0]), 1512, 2016)["covers_frame"]
        True
    """
    import cv2

    K = _check_K(K)
    dist = _check_dist(dist)
    width, height = _check_size(width, height)
    f = np.array([K[0, 0], K[1, 1]])
    c = K[:2, 2]
    frame = np.array([[0.0, 0.0], [width, 0.0], [width, height], [0.0, height]])
    frame_r_px = float(np.linalg.norm(frame - c, axis=1).max())
    frame_r = float(np.linalg.norm((frame - c) / f, axis=1).max())
    theta = np.arange(n_dirs) * (2 * np.pi / n_dirs)
    u = np.stack([np.cos(theta), np.sin(theta)], -1)
    r_hi = 3.0 * frame_r
    r = np.linspace(0.0, r_hi, n_radii)
    dth = 1e-4
    pts = r[None, :, None] * u[:, None, :]  # (D, R, 2)
    p = distort_normalized(pts, dist)
    v = np.stack([np.cos(theta + dth), np.sin(theta + dth)], -1)
    p_th = distort_normalized(r[None, :, None] * v[:, None, :], dist)
    rad = np.linalg.norm(p, axis=-1)
    dp_dr = np.gradient(p, r, axis=1)
    dp_dth = (p_th - p) / dth
    det = dp_dr[..., 0] * dp_dth[..., 1] - dp_dr[..., 1] * dp_dth[..., 0]
    ok = (np.diff(rad, axis=1, prepend=-1.0) > 0) & ((det > 0) | (r[None] == 0))
    ok &= np.isfinite(p).all(-1)
    beyond = rad > 1.5 * frame_r  # far enough out
    radius = np.empty(n_dirs)
    end_px = np.empty(n_dirs)
    boundary = np.empty((n_dirs, 2))
    for k in range(n_dirs):
        bad = np.flatnonzero(~ok[k])
        stop = np.flatnonzero(beyond[k])
        last = n_radii - 1
        if bad.size:
            last = max(0, bad[0] - 1)
        if stop.size and stop[0] <= last:
            last = stop[0]
        radius[k] = r[last]
        boundary[k] = p[k, last] * f + c
        end_px[k] = float(np.linalg.norm(boundary[k] - c))
    poly = boundary.astype(np.float32).reshape(-1, 1, 2)
    s = np.linspace(0.0, 1.0, 65)
    border = np.concatenate([np.stack([s * width, np.zeros_like(s)], -1), np.stack([s * width, np.full_like(s, height)], -1),
                             np.stack([np.zeros_like(s), s * height], -1), np.stack([np.full_like(s, width), s * height], -1)])
    inside = [cv2.pointPolygonTest(poly, (float(x), float(y)), False) > 0 for x, y in border]
    covers = bool(all(inside))
    return {
        "radius_per_dir": radius,
        "valid_radius": float(radius.min()),
        "valid_radius_px": float(end_px.min()),
        "frame_radius_px": frame_r_px,
        "folds": not covers,
        "covers_frame": covers,
    }


def within_valid(xy, radius_per_dir):
    """Whether normalized undistorted points ``xy`` ``(..., 2)`` lie inside the valid radius of their
    direction (``radius_per_dir`` ``(D,)``, over the angles ``2 pi k / D``, as
    :func:`distortion_validity` returns it); a ``(...)`` bool array.

    Example:
        >>> within_valid(np.array([[0.1, 0.0], [2.0, 0.0]]), np.full(8, 1.0))
        array([ True, False])
    """
    n = radius_per_dir.shape[0]
    ang = np.mod(np.arctan2(xy[..., 1], xy[..., 0]), 2 * np.pi) * (n / (2 * np.pi))
    k0 = np.floor(ang).astype(int) % n
    lim = np.minimum(radius_per_dir[k0], radius_per_dir[(k0 + 1) % n])
    return np.linalg.norm(xy, axis=-1) < lim


def _source_map(K, dist, K_new, out_w, out_h, radius_per_dir, width, height):
    """Per output pixel of the pinhole camera ``K_new``: its source position in the photo (toolkit
    convention, ``(H, W, 2)``) and whether it is valid (inside the model's one-to-one area and far
    enough inside the photo for bilinear sampling to use photo pixels only)."""
    from ..rays import pixel_centers

    uv = pixel_centers(out_h, out_w, dtype=torch.float64).numpy()
    xy = (uv - K_new[:2, 2]) / np.array([K_new[0, 0], K_new[1, 1]])
    src = distort_normalized(xy, dist) * np.array([K[0, 0], K[1, 1]]) + K[:2, 2]
    valid = within_valid(xy, radius_per_dir)
    valid &= (src[..., 0] >= 0.5) & (src[..., 0] <= width - 0.5) & (src[..., 1] >= 0.5) & (src[..., 1] <= height - 0.5)
    return src, valid


def undistort_camera(K, dist, width: int, height: int, alpha: float = 0.0, out_size=None, validity=None) -> dict:
    """The pinhole camera an undistorted photo is resampled to, and where its pixels are valid.

    Like ``cv2.getOptimalNewCameraMatrix``, but found by mapping forward inside the model's valid
    radius (:func:`distortion_validity`), so a folding model never makes it fail. The new K keeps
    ``fx / fy``; ``alpha = 0`` zooms until every output pixel has a source in the photo (no black
    pixel), ``alpha = 1`` until every modelled photo pixel is kept (black corners), in between
    interpolates the zoom and the principal point linearly.

    Args:
        K: ``(3, 3)`` toolkit intrinsics of the photo; dist: OpenCV coefficients; width, height: the photo.
        alpha: in ``[0, 1]``; out_size: ``(W, H)`` of the output (default: the photo's).
        validity: a :func:`distortion_validity` result to reuse.

    Returns:
        dict: ``K`` ``(3, 3)`` new intrinsics at ``out_size``, ``size`` ``(W, H)``, ``valid`` ``(H, W)``
        bool mask, ``valid_fraction``, ``map`` ``(H, W, 2)`` source pixel positions (toolkit
        convention), ``validity``.

    Example:
        >>> K = np.array([[500.0, 0, 320], [0, 500, 240], [0, 0, 1]])
        >>> cam = undistort_camera(K, np.array([0.15, 0, 0, 0, 0]), 640, 480)      # pincushion: zoom in
        >>> bool(cam["valid"].all()), bool(cam["K"][0, 0] > 500)
        (True, True)
        >>> float(undistort_camera(K, np.array([0.15, 0, 0, 0, 0]), 640, 480, alpha=1.0)["valid_fraction"]) < 1
        True
    """
    K = _check_K(K)
    dist = _check_dist(dist)
    width, height = _check_size(width, height)
    if not (isinstance(alpha, (int, float)) and 0.0 <= alpha <= 1.0):
        raise ValueError(f"alpha must be a number in [0, 1], got {alpha!r}")
    out_w, out_h = _check_size(*(out_size if out_size is not None else (width, height)))
    val = validity if validity is not None else distortion_validity(K, dist, width, height)
    rpd = val["radius_per_dir"]
    f = np.array([K[0, 0], K[1, 1]])
    # the valid area on a grid of normalized undistorted coordinates (about 4 photo pixels a cell)
    step = 4.0 / float(f.max())
    lim = float(rpd.max())
    n = int(min(1600, max(64, np.ceil(2 * lim / step))))
    g = np.linspace(-lim, lim, n)
    gx, gy = np.meshgrid(g, g)
    xy = np.stack([gx, gy], -1)
    src = distort_normalized(xy, dist) * f + K[:2, 2]
    M = within_valid(xy, rpd) & (src[..., 0] >= 0.5) & (src[..., 0] <= width - 0.5) & (src[..., 1] >= 0.5) \
        & (src[..., 1] <= height - 0.5)
    if not M.any():
        raise ValueError("dist: no pixel of the photo lies where the distortion model holds (check the calibration)")
    # alpha = 1: the box around every valid cell
    iy, ix = np.nonzero(M)
    outer = np.array([g[ix.min()], g[iy.min()], g[ix.max()], g[iy.max()]])
    # alpha = 0: the largest box of output aspect, around the principal axis, inside the valid cells
    S = np.pad(np.cumsum(np.cumsum(~M, 0), 1), ((1, 0), (1, 0)))

    def inside(cx, cy, hw, hh):
        j0, j1 = np.searchsorted(g, cx - hw), np.searchsorted(g, cx + hw, side="right")
        i0, i1 = np.searchsorted(g, cy - hh), np.searchsorted(g, cy + hh, side="right")
        if j0 <= 0 or i0 <= 0 or j1 >= n or i1 >= n:
            return False
        j0, i0 = j0 - 1, i0 - 1  # include the cells around the box's edges
        j1, i1 = j1 + 1, i1 + 1
        return S[i1, j1] - S[i0, j1] - S[i1, j0] + S[i0, j0] == 0

    aspect = (out_h / f[1]) / (out_w / f[0])  # normalized height / width of the output
    centre = np.array([0.0, 0.0]) if within_valid(np.zeros(2), rpd) else np.array([g[ix].mean(), g[iy].mean()])
    lo, hi = 0.0, lim
    for _ in range(40):
        mid = 0.5 * (lo + hi)
        lo, hi = (mid, hi) if inside(centre[0], centre[1], mid, mid * aspect) else (lo, mid)
    inner_hw = lo
    if inner_hw <= 0:
        raise ValueError("dist: the distortion leaves no valid area around the principal point")
    # zoom s: the output spans a normalized width of out_w / (s * fx); principal point from the centre
    s0 = out_w / (2 * inner_hw * f[0])
    s1 = min(out_w / ((outer[2] - outer[0]) * f[0]), out_h / ((outer[3] - outer[1]) * f[1]))
    c0, c1 = centre, 0.5 * (outer[:2] + outer[2:])
    K_new = np.eye(3)
    for _ in range(20):  # alpha = 0 must have no invalid pixel at all: zoom in a little until so
        s = s0 + alpha * (s1 - s0)
        cn = c0 + alpha * (c1 - c0)
        K_new[0, 0], K_new[1, 1] = s * f[0], s * f[1]
        K_new[0, 2] = out_w / 2 - cn[0] * K_new[0, 0]
        K_new[1, 2] = out_h / 2 - cn[1] * K_new[1, 1]
        mp, valid = _source_map(K, dist, K_new, out_w, out_h, rpd, width, height)
        if alpha > 0 or valid.all():
            break
        s0 *= 1.01
    return {"K": K_new, "size": (out_w, out_h), "valid": valid, "valid_fraction": float(valid.mean()), "map": mp,
            "validity": val}


def undistort(image, K, dist, new_K=None, camera=None):
    """Remove lens distortion: resample ``image`` as seen by a pinhole camera (forward map, kornia
    ``distort_points``, then ``cv2.remap`` for numpy images or kornia ``remap`` for tensors, both
    bilinear; no iteration, so a folding model cannot make it diverge).

    Args:
        image: ``(H, W, C)`` numpy (uint8 or float) or ``(..., C, H, W)`` tensor.
        K: ``(3, 3)`` toolkit-convention intrinsics of ``image``.
        dist: OpenCV distortion ``(n,)``.
        new_K: ``(3, 3)`` intrinsics of the output (same size as ``image``; default ``K``, as ``cv2.undistort``).
        camera: an :func:`undistort_camera` result to reuse (its ``K``, size and map).

    Returns:
        the undistorted image, same type and dtype; pixels without a valid source (outside the photo,
        or where the model does not hold) are 0.

    Example:
        >>> img = np.full((6, 8, 3), 200, np.uint8)
        >>> K = np.array([[8.0, 0, 4], [0, 8, 3], [0, 0, 1]])
        >>> undistort(img, K, np.zeros(5))[3, 4].tolist()
        [200, 200, 200]
    """
    from kornia.geometry.transform import remap

    K = _check_K(K)
    dist = _check_dist(dist)
    t, was_np, dtype = _as_float_chw(image)
    h, w = t.shape[-2:]
    if camera is None and new_K is None and not np.any(dist):
        return image.copy() if was_np else image.clone()
    if camera is None:
        val = distortion_validity(K, dist, int(w), int(h))
        Kn = K if new_K is None else _check_K(new_K)
        mp, valid = _source_map(K, dist, Kn, int(w), int(h), val["radius_per_dir"], int(w), int(h))
    else:
        mp, valid = camera["map"], camera["valid"]
    mcv = pixels_to_opencv(mp)
    mcv[~valid] = -10.0  # outside: zeros
    if was_np:  # numpy photos: OpenCV's remap (same bilinear sampling, the quicker path for uint8)
        import cv2

        m32 = mcv.astype(np.float32)
        out = cv2.remap(np.ascontiguousarray(image), m32[..., 0], m32[..., 1], cv2.INTER_LINEAR,
                        borderMode=cv2.BORDER_CONSTANT, borderValue=0)
        out = out.reshape(image.shape[:2] + image.shape[2:])
        out[~valid] = 0
        return out
    mx = torch.from_numpy(mcv[..., 0]).to(t.dtype)
    my = torch.from_numpy(mcv[..., 1]).to(t.dtype)
    lead = t.shape[:-3]
    flat = t.reshape(-1, *t.shape[-3:])
    B = flat.shape[0]
    out = remap(flat, mx.expand(B, -1, -1), my.expand(B, -1, -1), mode="bilinear", padding_mode="zeros",
                align_corners=True)
    out = out * torch.from_numpy(valid).to(t.dtype)
    return _back(out.reshape(*lead, *out.shape[-3:]), was_np, dtype)


def valid_box(K, dist, width: int, height: int, samples: int = 64) -> tuple:
    """The largest axis-aligned integer box ``(x0, y0, x1, y1)`` (pixels ``x0 <= x < x1``) of the
    undistorted image with the same K whose pixels all have a valid source (no black border).

    Found on the forward map (:func:`undistort_camera`'s validity of every output pixel): the box
    grows from the principal point while its new rows and columns stay valid. ``samples`` is kept
    for compatibility and unused.

    Example:
        >>> K = np.array([[500.0, 0, 320], [0, 500, 240], [0, 0, 1]])
        >>> valid_box(K, np.zeros(5), 640, 480)
        (0, 0, 640, 480)
        >>> valid_box(K, np.array([-0.2, 0, 0, 0, 0]), 640, 480)   # barrel: same K keeps every pixel valid
        (0, 0, 640, 480)
        >>> x0, y0, x1, y1 = valid_box(K, np.array([0.2, 0, 0, 0, 0]), 640, 480)   # pincushion: crop the edges
        >>> x0 > 0 and x1 < 640
        True
    """
    K = _check_K(K)
    dist = _check_dist(dist)
    width, height = _check_size(width, height)
    if not np.any(dist):
        return (0, 0, width, height)
    val = distortion_validity(K, dist, width, height)
    _, valid = _source_map(K, dist, K, width, height, val["radius_per_dir"], width, height)
    return _grow_box(valid, K[:2, 2])


def _grow_box(valid, centre):
    """Largest box grown greedily from ``centre`` inside the ``(H, W)`` mask ``valid``."""
    H, W = valid.shape
    cx = int(np.clip(np.floor(centre[0]), 0, W - 1))
    cy = int(np.clip(np.floor(centre[1]), 0, H - 1))
    if not valid[cy, cx]:
        ys, xs = np.nonzero(valid)
        if ys.size == 0:
            raise ValueError("dist: the distortion leaves no valid area (check the calibration)")
        k = np.argmin((ys - cy) ** 2 + (xs - cx) ** 2)
        cy, cx = int(ys[k]), int(xs[k])
    x0, x1, y0, y1 = cx, cx + 1, cy, cy + 1
    grown = True
    while grown:
        grown = False
        if x0 > 0 and valid[y0:y1, x0 - 1].all():
            x0 -= 1; grown = True
        if x1 < W and valid[y0:y1, x1].all():
            x1 += 1; grown = True
        if y0 > 0 and valid[y0 - 1, x0:x1].all():
            y0 -= 1; grown = True
        if y1 < H and valid[y1, x0:x1].all():
            y1 += 1; grown = True
    if x1 - x0 < 2 or y1 - y0 < 2:
        raise ValueError("dist: the distortion leaves no valid area (check the calibration)")
    return (x0, y0, x1, y1)


def crop(image, K, box):
    """Crop ``image`` to ``box`` ``(x0, y0, x1, y1)``; K's principal point moves by ``(-x0, -y0)``.

    Returns:
        ``(cropped image, K (3, 3))``.

    Example:
        >>> img, K = crop(np.zeros((10, 10, 3), np.uint8), np.array([[5.0, 0, 5], [0, 5, 5], [0, 0, 1]]), (2, 1, 8, 9))
        >>> img.shape, K[:2, 2].tolist()
        ((8, 6, 3), [3.0, 4.0])
    """
    K = _check_K(K).copy()
    x0, y0, x1, y1 = (int(v) for v in box)
    if not (0 <= x0 < x1 and 0 <= y0 < y1):
        raise ValueError(f"box must be (x0, y0, x1, y1) with 0 <= x0 < x1, 0 <= y0 < y1, got {box!r}")
    if isinstance(image, np.ndarray):
        h, w = image.shape[:2]
        out = image[y0:y1, x0:x1]
    else:
        h, w = image.shape[-2:]
        out = image[..., y0:y1, x0:x1]
    if x1 > w or y1 > h:
        raise ValueError(f"box {box!r} exceeds the image size {w}x{h}")
    K[0, 2] -= x0
    K[1, 2] -= y0
    return out, K


def resize(image, K, width: int, height: int):
    """Resize to ``width`` x ``height`` (antialiased bilinear, kornia) and scale K's rows by the
    same factors (exact in the +0.5 pixel convention).

    Returns:
        ``(resized image, K (3, 3))``.

    Example:
        >>> img, K = resize(np.zeros((100, 200, 3), np.uint8), np.array([[100.0, 0, 100], [0, 100, 50], [0, 0, 1]]), 50, 25)
        >>> img.shape, K[0].tolist(), K[1].tolist()
        ((25, 50, 3), [25.0, 0.0, 25.0], [0.0, 25.0, 12.5])
    """
    from kornia.geometry.transform import resize as kresize

    K = _check_K(K).copy()
    if not (isinstance(width, int) and isinstance(height, int) and width > 0 and height > 0):
        raise ValueError(f"width and height must be positive integers, got {width!r}, {height!r}")
    t, was_np, dtype = _as_float_chw(image)
    h, w = t.shape[-2:]
    if (h, w) != (height, width):
        t = kresize(t, (height, width), interpolation="bilinear", antialias=True, align_corners=False)
    K[0] *= width / w
    K[1] *= height / h
    K[2] = [0.0, 0.0, 1.0]
    return _back(t, was_np, dtype), K


def undistort_crop_resize(image, K, dist, width: int | None = None, box=None, crop_valid: bool = True):
    """Undistort, crop (to ``box``, else to :func:`valid_box` when ``crop_valid``) and resize to
    ``width`` (height keeps the aspect ratio, rounded). Returns ``(image, K)``.

    Example:
        >>> img = np.zeros((480, 640, 3), np.uint8)
        >>> K = np.array([[500.0, 0, 320], [0, 500, 240], [0, 0, 1]])
        >>> out, K2 = undistort_crop_resize(img, K, np.zeros(5), width=200)
        >>> out.shape, round(float(K2[0, 0]), 4)
        ((150, 200, 3), 156.25)
    """
    K = _check_K(K)
    img = undistort(image, K, dist)
    if box is None and crop_valid:
        h, w = (img.shape[:2] if isinstance(img, np.ndarray) else img.shape[-2:])
        box = valid_box(K, dist, int(w), int(h))
    if box is not None:
        img, K = crop(img, K, box)
    if width is not None:
        h, w = (img.shape[:2] if isinstance(img, np.ndarray) else img.shape[-2:])
        height = max(1, int(round(h * width / w)))
        img, K = resize(img, K, int(width), height)
    return img, K
