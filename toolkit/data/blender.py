"""Blender/NeRF synthetic folders: ``transforms_{train,val,test}.json`` plus RGBA PNGs.

Poses in the JSON are OpenGL camera-to-world (the camera looks down -z); they are converted to
OpenCV axes here, through :func:`toolkit.cameras.opengl_to_opencv`. The focal length comes from
``camera_angle_x``: ``f = W / (2 tan(camera_angle_x / 2))``. Alpha is composited on ``background``.
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import torch

from ..cameras import Cameras
from ..errors import ToolkitError
from .dataset import SceneDataset, Split
from .images import read_image, to_rgb

__all__ = ["load_blender"]

MAX_ANGLE = math.radians(179.0)  # a wider field of view leaves a focal length of a fraction of a pixel


def _read_image(path: Path, root: Path) -> np.ndarray:
    for candidate in (path, path.with_suffix(".png")) if path.suffix == "" else (path,):
        if candidate.exists():
            if not candidate.resolve().is_relative_to(root):  # a link that points out of the folder
                raise ToolkitError(f"image {candidate} leads out of the dataset folder {root}")
            try:
                return read_image(candidate)
            except Exception as e:  # imageio raises several types for corrupt files
                raise ToolkitError(f"cannot read image {candidate}: {e}") from None
    raise ToolkitError(f"missing image {path}")


def load_blender(folder, background=None, downscale: int = 1, near: float = 2.0, far: float = 6.0, max_images: int | None = None) -> SceneDataset:
    """Load a Blender-format scene folder.

    Args:
        folder: holds ``transforms_train.json`` (and optionally ``_val``/``_test``).
        background: RGB in ``[0, 1]`` to composite RGBA images on (default white).
        downscale: integer factor to shrink images by (area averaging; intrinsics scaled exactly).
        near, far: the ray interval (NeRF's synthetic scenes: 2 and 6).
        max_images: keep at most this many images per split (quick experiments).

    Raises:
        ToolkitError: no transforms file, a missing or corrupt image, bad poses, an image path that
            is absolute or leaves ``folder`` (checked before the file is looked at).

    Example:
        >>> import json, tempfile, os
        >>> import imageio.v3 as iio
        >>> d = tempfile.mkdtemp(); os.mkdir(os.path.join(d, "train"))
        >>> iio.imwrite(os.path.join(d, "train", "r_0.png"), np.zeros((4, 4, 4), np.uint8))   # RGBA, fully transparent
        >>> pose = [[1, 0, 0, 0], [0, 1, 0, 0], [0, 0, 1, 4], [0, 0, 0, 1]]
        >>> with open(os.path.join(d, "transforms_train.json"), "w") as f:
        ...     json.dump({"camera_angle_x": 0.69, "frames": [{"file_path": "./train/r_0.png", "transform_matrix": pose}]}, f)
        >>> ds = load_blender(d)
        >>> ds.image_size, ds.train.images[0, 0, 0].tolist(), ds.val is None   # composited on white
        ((4, 4), [1.0, 1.0, 1.0], True)
    """
    folder = Path(folder)
    bg = np.asarray((1.0, 1.0, 1.0) if background is None else background, dtype=np.float32)
    if bg.shape != (3,) or not ((bg >= 0) & (bg <= 1)).all():
        raise ToolkitError(f"background must be three numbers in [0, 1], got {background}")
    if not (folder / "transforms_train.json").exists():
        raise ToolkitError(f"{folder} has no transforms_train.json")
    if not isinstance(downscale, int) or downscale < 1:
        raise ToolkitError(f"downscale must be a positive integer, got {downscale}")

    root = folder.resolve()

    def frame_path(f: Path, i: int, fr) -> Path:
        fp = fr.get("file_path") if isinstance(fr, dict) else None
        if not isinstance(fp, str) or not fp.strip():
            raise ToolkitError(f"{f}: frame {i} has no file_path (a relative image path inside the dataset folder)")
        rel = Path(fp)
        try:
            inside = not rel.is_absolute() and (folder / rel).resolve().is_relative_to(root)
        except (OSError, ValueError):  # a NUL byte, a link loop
            inside = False
        if not inside:
            raise ToolkitError(f"{f}: frame {i} file_path {fp!r} leaves the dataset folder; "
                               "image paths must be relative and stay inside it")
        return folder / rel

    def split(name: str) -> Split | None:
        f = folder / f"transforms_{name}.json"
        if not f.exists():
            return None
        try:
            meta = json.loads(f.read_text())
        except (OSError, UnicodeDecodeError, json.JSONDecodeError) as e:
            raise ToolkitError(f"{f} is not a valid transforms file: {e}") from None
        if not isinstance(meta, dict) or not isinstance(meta.get("frames"), list):
            raise ToolkitError(f"{f}: 'frames' must be a list of frames")
        try:
            angle = float(meta["camera_angle_x"])
        except KeyError:
            raise ToolkitError(f"{f} has no camera_angle_x") from None
        except (TypeError, ValueError):
            raise ToolkitError(f"{f}: camera_angle_x must be a number, got {meta['camera_angle_x']!r}") from None
        if not (math.isfinite(angle) and 0.0 < angle < MAX_ANGLE):
            raise ToolkitError(f"{f}: camera_angle_x must be a field of view in radians in (0, {MAX_ANGLE:.4f}), got {angle}")
        frames = meta["frames"][:max_images] if max_images else meta["frames"]
        images, poses = [], []
        for i, fr in enumerate(frames):
            path = frame_path(f, i, fr)
            try:
                pose = np.asarray(fr.get("transform_matrix"), dtype=np.float32)
            except (TypeError, ValueError):
                pose = np.zeros(0, np.float32)
            if pose.shape != (4, 4):
                raise ToolkitError(f"{f}: frame {i} transform_matrix must be a 4x4 matrix of numbers")
            img = to_rgb(_read_image(path, root), f"image {path}", background=bg)
            if img.ndim != 3:
                raise ToolkitError(f"image {path} must be one image, got shape {img.shape}")
            if downscale > 1:
                h, w = img.shape[0] // downscale, img.shape[1] // downscale
                if h < 1 or w < 1:
                    raise ToolkitError(f"image {path} is smaller than --downscale {downscale}")
                img = img[: h * downscale, : w * downscale].reshape(h, downscale, w, downscale, 3).mean(axis=(1, 3))
            images.append(img)
            poses.append(pose)
        if not images:
            return None
        shapes = {im.shape for im in images}
        if len(shapes) != 1:
            raise ToolkitError(f"{f}: images differ in size: {sorted(shapes)}")
        H, W = images[0].shape[:2]
        focal = 0.5 * W / math.tan(0.5 * angle)
        try:
            cams = Cameras.from_focal(focal, torch.from_numpy(np.stack(poses)), H, W, convention="opengl")
        except ValueError as e:
            raise ToolkitError(f"{f}: {e}") from None
        return Split(cams, torch.from_numpy(np.stack(images)).float())

    return SceneDataset(train=split("train"), val=split("val"), test=split("test"), near=near, far=far,
                        background=tuple(float(x) for x in bg), source=str(folder))
