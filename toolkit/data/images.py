"""Image arrays of any usual dtype and channel layout to float RGB in ``[0, 1]``, or a clear error.

8- and 16-bit integers are scaled by their range (255, 65535); booleans map to 0 and 1; floats must
already lie in ``[0, 1]`` (a float image in 0..255, or with negative values, is an error rather than a
silent guess); gray, gray+alpha, RGB and RGBA are accepted.
"""

from __future__ import annotations

import numpy as np

from ..errors import ToolkitError

__all__ = ["to_unit_float", "to_rgb", "read_image"]

_SCALES = {np.dtype(np.uint8): 255.0, np.dtype(np.uint16): 65535.0}


def _png_bit_depth(path) -> int | None:
    with open(path, "rb") as fh:
        head = fh.read(26)
    return head[24] if head[:8] == b"\x89PNG\r\n\x1a\n" and len(head) == 26 else None


def read_image(path, rotate: bool = False) -> np.ndarray:
    """Read an image file as an array of its own dtype (16-bit PNGs, RGB ones included, stay uint16).

    ``rotate``: apply the EXIF orientation. Errors from the decoders propagate (callers word them).

    Example:
        >>> import tempfile, os, cv2
        >>> p = os.path.join(tempfile.mkdtemp(), "rgb16.png")
        >>> _ = cv2.imwrite(p, np.full((2, 2, 3), 1000, np.uint16))
        >>> a = read_image(p); a.dtype, a.shape, int(a.max())
        (dtype('uint16'), (2, 2, 3), 1000)
    """
    import imageio.v3 as iio

    if _png_bit_depth(path) == 16:  # Pillow reads 16-bit RGB(A) PNGs as 8-bit: OpenCV keeps the 16 bits
        import cv2

        img = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
        if img is None:
            raise ValueError("OpenCV cannot decode it")
        if img.ndim == 3:
            img = cv2.cvtColor(img, cv2.COLOR_BGRA2RGBA if img.shape[-1] == 4 else cv2.COLOR_BGR2RGB)
        return img
    return iio.imread(path, rotate=True) if rotate else iio.imread(path)


def to_unit_float(array, name: str) -> np.ndarray:
    """``array`` as float32 in ``[0, 1]``: uint8 / 255, uint16 / 65535, bool as 0/1, floats checked.

    Raises:
        ToolkitError: another integer dtype, a non-numeric array, NaN/inf, or floats outside ``[0, 1]``.

    Example:
        >>> to_unit_float(np.array([0, 65535], np.uint16), "img").tolist()
        [0.0, 1.0]
        >>> to_unit_float(np.array([-0.5, 0.5]), "img")
        Traceback (most recent call last):
        ...
        toolkit.errors.ToolkitError: img: float images must lie in [0, 1], got values in [-0.5, 0.5]
    """
    a = np.asarray(array)
    if a.dtype in _SCALES:
        return a.astype(np.float32) / np.float32(_SCALES[a.dtype])
    if a.dtype == np.bool_:
        return a.astype(np.float32)
    if a.dtype.kind == "f":
        out = a.astype(np.float32)
        if out.size:
            if not np.isfinite(out).all():
                raise ToolkitError(f"{name} holds NaN or inf values")
            lo, hi = float(out.min()), float(out.max())
            if lo < 0.0 or hi > 1.0:
                raise ToolkitError(f"{name}: float images must lie in [0, 1], got values in [{lo:g}, {hi:g}]")
        return out
    raise ToolkitError(f"{name} has dtype {a.dtype}; images must be uint8, uint16 or float in [0, 1]")


def to_rgb(image, name: str, background=None) -> np.ndarray:
    """One image ``(H, W)``, ``(H, W, 1)``, ``(H, W, 2)`` (gray+alpha), ``(H, W, 3)`` or ``(H, W, 4)``
    (also with leading batch dimensions when the channel axis is given) as float32 RGB ``(..., 3)``.

    Alpha is composited on ``background`` (three numbers in ``[0, 1]``) or, with ``None``, dropped.

    Example:
        >>> gray_alpha = np.array([[[255, 0]]], np.uint8)                     # white, fully transparent
        >>> to_rgb(gray_alpha, "img", background=(0.0, 0.5, 1.0)).tolist()
        [[[0.0, 0.5, 1.0]]]
        >>> to_rgb(np.zeros((2, 3), np.uint16), "img").shape
        (2, 3, 3)
    """
    a = np.asarray(image)
    if a.ndim == 2:
        a = a[..., None]
    if a.ndim < 3 or a.shape[-1] not in (1, 2, 3, 4) or 0 in a.shape:
        raise ToolkitError(f"{name} must be an image (H, W), (H, W, 1..4) or a stack of them, got shape {a.shape}")
    x = to_unit_float(a, name)
    color, alpha = (x[..., :1], x[..., 1:2]) if x.shape[-1] in (1, 2) else (x[..., :3], x[..., 3:4])
    if color.shape[-1] == 1:
        color = np.repeat(color, 3, axis=-1)
    if alpha.shape[-1] == 1 and background is not None:
        bg = np.asarray(background, dtype=np.float32).reshape(3)
        color = color * alpha + bg * (1.0 - alpha)
    return np.ascontiguousarray(color, dtype=np.float32)
