"""Synthetic ground-truth captures shared by the calibration tests (rendered once per process).

Seeds are fixed, so every run sees the same photos: a 14-photo calibration set of a 5 x 4 tag
board and a 24-photo walk around an object beside one tag, 640 x 480, with known K, distortion
and poses (see :mod:`toolkit.calibration.synthetic`).
"""

from __future__ import annotations

import functools
import json
import os
import tempfile

import cv2
import numpy as np
import torch

from toolkit.calibration import synthetic as S

BOARD_SPEC = {"markers_x": 5, "markers_y": 4, "marker_size": 0.04, "separation": 0.012, "first_id": 0}
TAG_SIZE = 0.06
#: the object set's look: a dark table and a black background (like NeRF's black-background scenes),
#: so the tiny NeRF of the end-to-end test leaves the mean-colour plateau within a few hundred steps
OBJECT_LOOK = {"table_color": (0.12, 0.1, 0.09), "background": (0.0, 0.0, 0.0)}


def _tmp(name: str) -> str:
    d = os.path.join(tempfile.gettempdir(), f"toolkit_calib_tests_{os.getpid()}", name)
    os.makedirs(d, exist_ok=True)
    return d


@functools.lru_cache(maxsize=None)
def calibration_set() -> dict:
    """The calibration photos (written to a folder: ``folder``) with ground truth and ``board`` path."""
    torch.set_num_threads(1)
    s = S.make_calibration_set(14, seed=0)
    folder = _tmp("calib")
    s["paths"] = S.write_images(folder, s["images"])
    s["folder"] = folder
    s["board"] = os.path.join(_tmp("board"), "board.json")
    with open(s["board"], "w") as f:
        json.dump(BOARD_SPEC, f)
    return s


@functools.lru_cache(maxsize=None)
def object_set() -> dict:
    """The object walk-around photos (``folder``) with ground truth."""
    torch.set_num_threads(1)
    s = S.make_object_capture(24, seed=0, tag_size=TAG_SIZE, **OBJECT_LOOK)
    folder = _tmp("object")
    s["paths"] = S.write_images(folder, s["images"])
    s["folder"] = folder
    return s


@functools.lru_cache(maxsize=None)
def calibrated_camera() -> dict:
    """camera dict from calibrating :func:`calibration_set` with the board (cached)."""
    from toolkit.calibration.board import load_board
    from toolkit.calibration.calibrate import calibrate_photos

    s = calibration_set()
    return calibrate_photos(s["folder"], board=load_board(s["board"]))


@functools.lru_cache(maxsize=None)
def bad_photos() -> dict:
    """Three photos that must be skipped: no tag, blurry, a tag of another dictionary (DICT_6X6_50)."""
    o = object_set()
    K, dist, c2w = o["K"], o["dist"], o["c2w"][5]
    no_tag = S.render_view(S.object_scene(with_tag=False, **OBJECT_LOOK), K, dist, c2w, o["width"], o["height"], supersample=1)
    blurry = cv2.GaussianBlur(o["images"][6], (0, 0), 6.0)
    other = S.render_view(S.object_scene(dictionary="DICT_6X6_50", **OBJECT_LOOK), K, dist, c2w, o["width"], o["height"],
                          supersample=1)
    return {"no_tag": no_tag, "blurry": blurry, "other_dictionary": other}


def write_bad_photos(folder: str) -> dict:
    """Write :func:`bad_photos` into ``folder`` as ``zz_<kind>.png``; returns ``{kind: file name}``."""
    import imageio.v3 as iio

    os.makedirs(folder, exist_ok=True)
    names = {}
    for k, im in bad_photos().items():
        names[k] = f"zz_{k}.png"
        iio.imwrite(os.path.join(folder, names[k]), im)
    return names


def link_photos(src_paths, folder: str) -> list:
    """Symlink (or copy) photos into ``folder``; returns the new paths."""
    import shutil

    os.makedirs(folder, exist_ok=True)
    out = []
    for p in src_paths:
        q = os.path.join(folder, os.path.basename(p))
        try:
            os.symlink(p, q)
        except OSError:
            shutil.copy(p, q)
        out.append(q)
    return out


def camera_distance(c2w: np.ndarray) -> np.ndarray:
    """Distance of each camera centre from the world origin (the tag)."""
    return np.linalg.norm(np.asarray(c2w)[..., :3, 3], axis=-1)
