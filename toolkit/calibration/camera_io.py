"""camera.json: the intrinsics, distortion and calibration report written by ``toolkit calibrate``.

K is stored in the toolkit convention (pixel centres at +0.5) at the photos' full resolution
(EXIF orientation applied).
"""

from __future__ import annotations

import json
import os

import numpy as np

from .._atomic import atomic_path

__all__ = ["CAMERA_FORMAT", "save_camera", "load_camera"]

CAMERA_FORMAT = "toolkit-camera-v1"


def save_camera(path: str | os.PathLike, camera: dict) -> None:
    """Write a camera dict (from :func:`~toolkit.calibration.calibrate.calibrate_photos`, or with at least ``K``,
    ``dist``, ``image_size``) as JSON, creating the folder if needed.

    Example:
        >>> import tempfile
        >>> p = os.path.join(tempfile.mkdtemp(), "camera.json")
        >>> save_camera(p, {"K": np.eye(3), "dist": np.zeros(5), "image_size": [4, 3]})
        >>> load_camera(p)["image_size"]
        (4, 3)
    """
    for k in ("K", "dist", "image_size"):
        if k not in camera:
            raise ValueError(f"camera must have the key {k!r}")
    out = {k: (v.tolist() if isinstance(v, np.ndarray) else v) for k, v in camera.items()}
    out.setdefault("format", CAMERA_FORMAT)
    os.makedirs(os.path.dirname(os.path.abspath(os.fspath(path))), exist_ok=True)
    with atomic_path(path) as tmp, open(tmp, "w") as f:  # a reader never sees half a camera
        json.dump(out, f, indent=2)


def _stds(cam: dict, n_dist: int, name: str) -> dict:
    """``K_std`` as ``{"fx", "fy", "cx", "cy"}`` floats and ``dist_std`` as ``(n,)`` float64, when the file has them
    (files written before ``toolkit calibrate`` recorded them have neither)."""
    out = {}
    try:
        if "K_std" in cam:
            out["K_std"] = {k: float(cam["K_std"][k]) for k in ("fx", "fy", "cx", "cy")}
        if "dist_std" in cam:
            out["dist_std"] = np.asarray(cam["dist_std"], dtype=np.float64).reshape(-1)
    except (KeyError, TypeError, ValueError) as exc:
        raise ValueError(f"camera {name}: K_std must be {{fx, fy, cx, cy}} numbers and dist_std numbers ({exc!r})") from None
    if "dist_std" in out and out["dist_std"].shape[0] != n_dist:
        raise ValueError(f"camera {name}: dist_std holds {out['dist_std'].shape[0]} numbers, dist {n_dist}")
    return out


def load_camera(path: str | os.PathLike) -> dict:
    """Read a camera.json. Returns a dict with ``K`` ``(3, 3)`` float64 (toolkit convention),
    ``dist`` ``(n,)`` float64, ``image_size`` ``(W, H)``, plus the file's other fields; ``K_std``
    (``{"fx", "fy", "cx", "cy"}`` floats) and ``dist_std`` (``(n,)`` float64) when the file has them.

    Example:
        >>> import tempfile
        >>> p = os.path.join(tempfile.mkdtemp(), "old.json")  # a camera.json without standard deviations
        >>> _ = open(p, "w").write('{"K": [[50, 0, 32], [0, 50, 24], [0, 0, 1]], "dist": [0, 0, 0, 0, 0], "image_size": [64, 48]}')
        >>> "K_std" in load_camera(p), float(load_camera(p)["K"][0, 0])
        (False, 50.0)
        >>> load_camera("/nonexistent.json")
        Traceback (most recent call last):
        ...
        ValueError: camera '/nonexistent.json' could not be read: No such file or directory
    """
    try:
        with open(path) as f:
            cam = json.load(f)
    except OSError as exc:
        raise ValueError(f"camera {os.fspath(path)!r} could not be read: {exc.strerror}") from None
    except json.JSONDecodeError as exc:
        raise ValueError(f"camera {os.fspath(path)!r} is not valid JSON: {exc}") from None
    try:
        K = np.asarray(cam["K"], dtype=np.float64)
        dist = np.asarray(cam["dist"], dtype=np.float64).reshape(-1)
        size = tuple(int(v) for v in cam["image_size"])
    except (KeyError, TypeError, ValueError) as exc:
        raise ValueError(f"camera {os.fspath(path)!r} lacks a valid K, dist or image_size ({exc})") from None
    if K.shape != (3, 3) or dist.shape[0] not in (4, 5, 8, 12, 14) or len(size) != 2:
        raise ValueError(f"camera {os.fspath(path)!r}: K must be 3x3, dist 4/5/8/12/14 numbers, image_size [W, H]")
    cam.update(K=K, dist=dist, image_size=size, **_stds(cam, dist.shape[0], repr(os.fspath(path))))
    return cam
