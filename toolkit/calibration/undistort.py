"""Undistortion (kornia ``undistort_image``), cropping to the valid area, and resizing, each with
the matching change of K.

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

from ..cameras import K_to_opencv, pixels_from_opencv, pixels_to_opencv

__all__ = ["undistort", "valid_box", "crop", "resize", "undistort_crop_resize"]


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


def undistort(image, K, dist):
    """Remove lens distortion, keeping the image size and K (kornia ``undistort_image``).

    Args:
        image: ``(H, W, C)`` numpy (uint8 or float) or ``(..., C, H, W)`` tensor.
        K: ``(3, 3)`` toolkit-convention intrinsics of ``image``.
        dist: OpenCV distortion ``(n,)``.

    Returns:
        the undistorted image, same type, dtype and shape; pixels whose source is outside the photo are 0.

    Example:
        >>> img = np.full((6, 8, 3), 200, np.uint8)
        >>> K = np.array([[8.0, 0, 4], [0, 8, 3], [0, 0, 1]])
        >>> undistort(img, K, np.zeros(5))[3, 4].tolist()
        [200, 200, 200]
    """
    from kornia.geometry.calibration import undistort_image

    K = _check_K(K)
    dist = np.asarray(dist, dtype=np.float64).reshape(-1)
    if dist.shape[0] not in (4, 5, 8, 12, 14):
        raise ValueError(f"dist must have 4, 5, 8, 12 or 14 coefficients, got {dist.shape[0]}")
    t, was_np, dtype = _as_float_chw(image)
    if not np.any(dist):
        return image.copy() if was_np else image.clone()
    Kc = K_to_opencv(torch.as_tensor(K, dtype=t.dtype))
    lead = t.shape[:-3]
    flat = t.reshape(-1, *t.shape[-3:])
    B = flat.shape[0]
    out = undistort_image(flat, Kc.expand(B, 3, 3), torch.as_tensor(dist, dtype=t.dtype).expand(B, -1))
    return _back(out.reshape(*lead, *t.shape[-3:]), was_np, dtype)


def valid_box(K, dist, width: int, height: int, samples: int = 64) -> tuple:
    """The largest axis-aligned integer box ``(x0, y0, x1, y1)`` (pixels ``x0 <= x < x1``) of the
    undistorted image (same K) whose pixels all come from inside the photo (no black border).

    Found by undistorting points along the photo's border (kornia ``undistort_points``) and taking
    the innermost undistorted position on each side.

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
    from kornia.geometry.calibration import undistort_points

    K = _check_K(K)
    dist = np.asarray(dist, dtype=np.float64).reshape(-1)
    if not (isinstance(width, int) and isinstance(height, int) and width > 0 and height > 0):
        raise ValueError(f"width and height must be positive integers, got {width!r}, {height!r}")
    if not np.any(dist):
        return (0, 0, width, height)
    s = np.linspace(0.0, 1.0, samples)
    # border of the photo in the toolkit convention: x in [0, W], y in [0, H]
    top = np.stack([s * width, np.zeros_like(s)], -1)
    bottom = np.stack([s * width, np.full_like(s, height)], -1)
    left = np.stack([np.zeros_like(s), s * height], -1)
    right = np.stack([np.full_like(s, width), s * height], -1)
    pts = torch.from_numpy(pixels_to_opencv(np.concatenate([top, bottom, left, right])))[None]
    Kc = torch.from_numpy(K_to_opencv(K))
    und = pixels_from_opencv(undistort_points(pts, Kc[None], torch.from_numpy(dist)[None], num_iters=30)[0].numpy())
    n = samples
    y0 = und[:n, 1].max()
    y1 = und[n:2 * n, 1].min()
    x0 = und[2 * n:3 * n, 0].max()
    x1 = und[3 * n:, 0].min()
    box = (int(np.ceil(max(0.0, x0))), int(np.ceil(max(0.0, y0))),
           int(np.floor(min(width, x1))), int(np.floor(min(height, y1))))
    if box[2] - box[0] < 2 or box[3] - box[1] < 2:
        raise ValueError("dist: the distortion leaves no valid area (check the calibration)")
    return box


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
