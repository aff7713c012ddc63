"""Image arrays of any usual dtype and channel layout to float RGB in ``[0, 1]``, or a clear error.

8- and 16-bit integers are scaled by their range (255, 65535); booleans map to 0 and 1; floats must
already lie in ``[0, 1]`` (a float image in 0..255, or with negative values, is an error rather than a
silent guess); gray, gray+alpha, RGB and RGBA are accepted. :func:`read_image` is the one image
reader (the calibration photos' reader calls it too): every colour mode a file may hold (CMYK, YCCK,
palette, 16-bit) comes out as one of those layouts.
"""

from __future__ import annotations

import os
import stat
from pathlib import Path

import numpy as np

from ..errors import ToolkitError

__all__ = ["to_unit_float", "to_rgb", "read_image", "check_regular_file"]

_SCALES = {np.dtype(np.uint8): 255.0, np.dtype(np.uint16): 65535.0}


def _png_bit_depth(path) -> int | None:
    with open(path, "rb") as fh:
        head = fh.read(26)
    return head[24] if head[:8] == b"\x89PNG\r\n\x1a\n" and len(head) == 26 else None


def check_regular_file(path, what: str = "image") -> Path:
    """``path`` as a :class:`~pathlib.Path` if it names a regular file (links followed), else one line.

    A named pipe, a device or a socket would block or stream forever when opened for reading; a
    folder cannot be read as a file.

    Raises:
        ToolkitError: ``what``, the path and what it is instead.

    Example:
        >>> import tempfile, os
        >>> d = tempfile.mkdtemp(); os.mkfifo(os.path.join(d, "pipe.png"))
        >>> check_regular_file(os.path.join(d, "pipe.png"), "frame 3 image")   # doctest: +ELLIPSIS
        Traceback (most recent call last):
        ...
        toolkit.errors.ToolkitError: frame 3 image .../pipe.png is a named pipe (FIFO), not a regular file
    """
    p = Path(path)
    try:
        mode = os.stat(p).st_mode
    except (OSError, ValueError) as e:
        raise ToolkitError(f"{what} {p} cannot be opened: {getattr(e, 'strerror', None) or e}") from None
    if not stat.S_ISREG(mode):
        kind = next((name for test, name in _KINDS if test(mode)), "not a file")
        raise ToolkitError(f"{what} {p} is {kind}, not a regular file")
    return p


_KINDS = ((stat.S_ISFIFO, "a named pipe (FIFO)"), (stat.S_ISDIR, "a folder"), (stat.S_ISCHR, "a character device"),
          (stat.S_ISBLK, "a block device"), (stat.S_ISSOCK, "a socket"))

# PIL modes that are not gray / gray+alpha / RGB / RGBA arrays, and the mode each is read as. CMYK
# and YCCK JPEGs open as CMYK (libjpeg undoes YCCK, PIL the Adobe inversion); its 4 channels are ink,
# not RGBA.
_CONVERT = {"CMYK": "RGB", "YCbCr": "RGB", "LAB": "RGB", "HSV": "RGB", "PA": "RGBA", "La": "LA", "RGBa": "RGBA",
            "RGBX": "RGB"}


def _pil_array(im) -> np.ndarray:
    """A PIL image as gray, gray+alpha, RGB or RGBA (uint8, uint16 for 16-bit gray, bool for 1-bit)."""
    if im.mode == "P":  # a palette: its colours (with their transparency), never the indices
        im = im.convert("RGBA" if "transparency" in im.info else "RGB")
    elif im.mode in _CONVERT:
        im = im.convert(_CONVERT[im.mode])
    a = np.asarray(im)
    if im.mode.startswith("I;16"):
        a = a.astype(np.uint16)
    return a


def _orient(a: np.ndarray, orientation) -> np.ndarray:
    """``a`` (rows, columns first) turned as EXIF orientation 1..8 says (as ``ImageOps.exif_transpose``)."""
    turns = {2: lambda x: x[:, ::-1], 3: lambda x: x[::-1, ::-1], 4: lambda x: x[::-1],
             5: lambda x: x.swapaxes(0, 1), 6: lambda x: np.rot90(x, -1), 7: lambda x: np.rot90(x, 2).swapaxes(0, 1),
             8: lambda x: np.rot90(x, 1)}
    return np.ascontiguousarray(turns[orientation](a)) if orientation in turns else a


def read_image(path, rotate: bool = False) -> np.ndarray:
    """Read an image file as an array of its own dtype (16-bit PNGs, RGB ones included, stay uint16).

    Whatever the file's colour mode, the array is gray ``(H, W)``, gray+alpha, RGB or RGBA: CMYK and
    YCCK JPEGs are converted to RGB, palette images to their colours (RGBA where the palette has a
    transparent entry). ``rotate``: apply the EXIF orientation. The path must be a regular file
    (:func:`check_regular_file`); errors from the decoders propagate (callers word them).

    Example:
        >>> import tempfile, os, cv2
        >>> from PIL import Image
        >>> p = os.path.join(tempfile.mkdtemp(), "rgb16.png")
        >>> _ = cv2.imwrite(p, np.full((2, 2, 3), 1000, np.uint16))
        >>> a = read_image(p); a.dtype, a.shape, int(a.max())
        (dtype('uint16'), (2, 2, 3), 1000)
        >>> Image.new("CMYK", (2, 1), (255, 0, 255, 0)).save(p + ".jpg")    # cyan and yellow ink: green
        >>> read_image(p + ".jpg")[0, 0].tolist()
        [0, 255, 0]
    """
    from PIL import Image, ImageOps

    path = check_regular_file(path)
    if _png_bit_depth(path) == 16:  # Pillow reads 16-bit RGB(A) PNGs as 8-bit: OpenCV keeps the 16 bits
        import cv2

        img = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
        if img is None:
            raise ValueError("OpenCV cannot decode it")
        if img.ndim == 3:
            img = cv2.cvtColor(img, cv2.COLOR_BGRA2RGBA if img.shape[-1] == 4 else cv2.COLOR_BGR2RGB)
        if rotate:
            with Image.open(path) as im:
                img = _orient(img, im.getexif().get(0x0112))
        return img
    with Image.open(path) as im:
        if getattr(im, "n_frames", 1) > 1:  # an animation or a stack: every frame, as imageio reads it
            import imageio.v3 as iio

            return iio.imread(path, rotate=rotate)
        return _pil_array(ImageOps.exif_transpose(im) if rotate else im)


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
