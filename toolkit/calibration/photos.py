"""Photos: reading them upright (EXIF), listing folders, and detecting tags over a set of photos
(the per-image detector is :func:`toolkit.calibration.detection.detect_tags`).
"""

from __future__ import annotations

import hashlib
import os
from typing import Sequence

import numpy as np

from ..data.images import read_image as read_any_image
from .detection import detect_tags, identify_dictionary, sharpness

__all__ = ["IMAGE_EXTENSIONS", "read_image", "list_images", "unique_photos", "duplicate_warning", "detect_in_photos",
           "common_size"]

IMAGE_EXTENSIONS = (".jpg", ".jpeg", ".png", ".bmp", ".tif", ".tiff", ".webp")


def read_image(path: str | os.PathLike) -> np.ndarray:
    """Read a photo as ``(H, W, 3)`` uint8 RGB with its EXIF orientation applied.

    Phone JPEGs are often stored sideways with an EXIF ``Orientation`` tag; this returns the
    image the way it is meant to be viewed (what every later step, and K, refers to).
    16-bit images are scaled to 8 bits, grey images are repeated to three channels, alpha is dropped;
    the file is decoded by :func:`toolkit.data.images.read_image` (CMYK, YCCK and palette images
    come out as their RGB colours).

    Example:
        >>> import tempfile, imageio.v3 as iio
        >>> p = os.path.join(tempfile.mkdtemp(), "a.png")
        >>> iio.imwrite(p, np.zeros((4, 6, 3), np.uint8))
        >>> read_image(p).shape
        (4, 6, 3)
    """
    path = os.fspath(path)
    if not os.path.isfile(path):
        raise ValueError(f"path {path!r} is not a file")
    try:
        arr = read_any_image(path, rotate=True)
    except Exception as exc:  # PIL and OpenCV raise many types on corrupt files
        raise ValueError(f"path {path!r} could not be read as an image: {exc}") from None
    if arr.dtype == np.uint16:
        arr = (arr.astype(np.float64) / 257.0).round().astype(np.uint8)
    elif arr.dtype == bool:
        arr = arr.astype(np.uint8) * 255
    elif arr.dtype != np.uint8:
        arr = np.clip(arr, 0, 255).astype(np.uint8)
    if arr.ndim == 2:
        arr = np.repeat(arr[..., None], 3, axis=2)
    if arr.shape[2] == 4:
        arr = arr[..., :3]
    if arr.shape[2] == 2:
        arr = np.repeat(arr[..., :1], 3, axis=2)
    return np.ascontiguousarray(arr)


def list_images(paths: str | os.PathLike | Sequence[str | os.PathLike]) -> list[str]:
    """The image files named by ``paths``: files, folders (their images, sorted) or a mix.

    Example:
        >>> import tempfile
        >>> d = tempfile.mkdtemp(); open(os.path.join(d, "b.jpg"), "w").close(); open(os.path.join(d, "a.txt"), "w").close()
        >>> [os.path.basename(p) for p in list_images(d)]
        ['b.jpg']
    """
    if isinstance(paths, (str, os.PathLike)):
        paths = [paths]
    out: list[str] = []
    for p in paths:
        p = os.fspath(p)
        if os.path.isdir(p):
            out.extend(
                os.path.join(p, n) for n in sorted(os.listdir(p)) if n.lower().endswith(IMAGE_EXTENSIONS)
            )
        elif os.path.isfile(p):
            out.append(p)
        else:
            raise ValueError(f"photos: {p!r} is neither a file nor a folder")
    return out


def _file_digest(path: str) -> str | None:
    """The SHA-256 of a file's bytes; None when it cannot be read (the detection words that)."""
    h = hashlib.sha256()
    try:
        with open(path, "rb") as f:
            for block in iter(lambda: f.read(1 << 20), b""):
                h.update(block)
    except OSError:
        return None
    return h.hexdigest()


def unique_photos(paths: Sequence[str]) -> tuple:
    """``(kept, duplicates)``: ``paths`` with every photo kept once, in order, whether it was named
    twice or two files hold the same bytes (compared by their SHA-256); ``duplicates`` lists each
    one left out as ``{"file", "same_as"}`` (the paths as given).

    Example:
        >>> import tempfile
        >>> d = tempfile.mkdtemp()
        >>> for name, data in (("a.jpg", b"1"), ("b.jpg", b"1"), ("c.jpg", b"2")):
        ...     _ = open(os.path.join(d, name), "wb").write(data)
        >>> kept, dup = unique_photos([os.path.join(d, n) for n in ("a.jpg", "b.jpg", "c.jpg", "a.jpg")])
        >>> [os.path.basename(p) for p in kept], [(os.path.basename(x["file"]), os.path.basename(x["same_as"])) for x in dup]
        (['a.jpg', 'c.jpg'], [('b.jpg', 'a.jpg'), ('a.jpg', 'a.jpg')])
    """
    kept, duplicates, seen = [], [], {}
    for p in paths:
        digest = _file_digest(p)
        if digest is not None and digest in seen:
            duplicates.append({"file": p, "same_as": seen[digest]})
            continue
        if digest is not None:
            seen[digest] = p
        kept.append(p)
    return kept, duplicates


def duplicate_warning(duplicate: dict) -> str:
    """The warning line for one entry of :func:`unique_photos`'s duplicates.

    Example:
        >>> duplicate_warning({"file": "p/b.jpg", "same_as": "p/a.jpg"})
        "photo 'p/b.jpg' is the same photo as 'p/a.jpg' (identical bytes): used once"
        >>> duplicate_warning({"file": "p/a.jpg", "same_as": "p/a.jpg"})
        "photo 'p/a.jpg' is given twice: used once"
    """
    if os.path.abspath(duplicate["file"]) == os.path.abspath(duplicate["same_as"]):
        return f"photo {duplicate['file']!r} is given twice: used once"
    return f"photo {duplicate['file']!r} is the same photo as {duplicate['same_as']!r} (identical bytes): used once"


def detect_in_photos(paths, dictionary="DICT_4X4_50", max_side=2000, min_sharpness=0.1, tag_ids=None,
                     progress=False, keep_images=False):
    """Read and detect every photo. Returns ``(records, skipped)``.

    ``records``: list of dicts ``{"file", "path", "size": (W, H), "detections": [TagDetection],
    "sharpness", "image"}`` (``image`` only with ``keep_images``, else None: phone photos are big) for photos with at least one tag (of ``tag_ids``, if given) that is sharp enough;
    ``skipped``: ``[{"file", "reason"}]`` for the others (unreadable, no tag, another dictionary,
    blurry). Never raises for a bad photo.

    Example:
        >>> records, skipped = detect_in_photos([])
        >>> records, skipped
        ([], [])
    """
    from tqdm import tqdm

    records, skipped = [], []
    it = tqdm(paths, desc="detect", unit="photo", disable=not progress)
    for p in it:
        name = os.path.basename(p)
        try:
            image = read_image(p)
        except ValueError as exc:
            skipped.append({"file": name, "reason": f"unreadable: {exc}"})
            continue
        dets = detect_tags(image, dictionary, max_side=max_side)
        if tag_ids is not None:
            dets = [d for d in dets if d.tag_id in tag_ids]
        if not dets:
            other = identify_dictionary(image, exclude=dictionary) if dictionary is not None else None
            if other is not None:
                reason = f"no {dictionary} tag found, but the photo has {other} tags (use --dictionary {other})"
            elif tag_ids is not None:
                reason = f"tag {sorted(tag_ids)[0] if len(tag_ids) == 1 else sorted(tag_ids)} not detected " \
                         f"(not in view, occluded, too blurry or too small)"
            else:
                reason = f"no {dictionary} tag detected (no tag in view, too blurry, too small or too dark)"
            skipped.append({"file": name, "reason": reason})
            continue
        scores = [sharpness(image, d.corners) for d in dets]
        score = float(np.median(scores))
        if score < min_sharpness:
            skipped.append({"file": name, "reason": f"blurry: tag sharpness {score:.3f} < {min_sharpness} "
                                                    f"(corners would be inaccurate)"})
            continue
        records.append({"file": name, "path": p, "size": (image.shape[1], image.shape[0]), "detections": dets,
                        "sharpness": score, "image": image if keep_images else None})
    return records, skipped


def common_size(records, skipped):
    """The photos' most common size ``(W, H)`` and the records of that size; every other record is
    appended to ``skipped`` with its reason (rotated, or another size). ``(None, records)`` when
    there is no record.

    Example:
        >>> skipped = []
        >>> common_size([{"file": "a", "size": (4, 3)}, {"file": "b", "size": (4, 3)},
        ...              {"file": "c", "size": (3, 4)}], skipped)[0], skipped[0]["file"]
        ((4, 3), 'c')
    """
    sizes = {}
    for r in records:
        sizes[r["size"]] = sizes.get(r["size"], 0) + 1
    if not sizes:
        return None, records
    size = max(sizes, key=sizes.get)
    keep = []
    for r in records:
        if r["size"] == size:
            keep.append(r)
        elif r["size"] == (size[1], size[0]):
            skipped.append({"file": r["file"], "reason": f"rotated relative to the other photos ({r['size'][0]}x"
                                                         f"{r['size'][1]} vs {size[0]}x{size[1]}); one camera.json "
                                                         "holds one orientation"})
        else:
            skipped.append({"file": r["file"], "reason": f"image size {r['size'][0]}x{r['size'][1]} differs from "
                                                         f"the others' {size[0]}x{size[1]}"})
    return size, keep
