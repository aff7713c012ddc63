"""Blender/NeRF synthetic folders: ``transforms_{train,val,test}.json`` plus RGBA PNGs.

Poses in the JSON are OpenGL camera-to-world (the camera looks down -z); they are converted to
OpenCV axes here, through :func:`toolkit.cameras.opengl_to_opencv`. The focal length comes from
``camera_angle_x``: ``f = W / (2 tan(camera_angle_x / 2))``. Alpha is composited on ``background``.
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import imageio.v3 as iio
import numpy as np
import torch

from ..cameras import Cameras, intrinsics_from_focal
from ..errors import ToolkitError
from .dataset import SceneDataset, Split

__all__ = ["load_blender"]


def _read_image(path: Path) -> np.ndarray:
    for candidate in (path, path.with_suffix(".png")) if path.suffix == "" else (path,):
        if candidate.exists():
            try:
                return iio.imread(candidate)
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
        ToolkitError: no transforms file, a missing or corrupt image, bad poses.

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
    if bg.shape != (3,):
        raise ToolkitError(f"background must be three numbers, got {background}")
    if not (folder / "transforms_train.json").exists():
        raise ToolkitError(f"{folder} has no transforms_train.json")
    if not isinstance(downscale, int) or downscale < 1:
        raise ToolkitError(f"downscale must be a positive integer, got {downscale}")

    def split(name: str) -> Split | None:
        f = folder / f"transforms_{name}.json"
        if not f.exists():
            return None
        try:
            meta = json.loads(f.read_text())
            frames = meta["frames"][:max_images] if max_images else meta["frames"]
            angle = float(meta["camera_angle_x"])
        except (json.JSONDecodeError, KeyError, TypeError, ValueError) as e:
            raise ToolkitError(f"{f} is not a valid transforms file: {e}") from None
        images, poses = [], []
        for fr in frames:
            img = _read_image(folder / fr["file_path"]).astype(np.float32) / 255.0
            if img.ndim == 2:
                img = np.repeat(img[..., None], 3, axis=-1)
            if img.shape[-1] == 4:
                img = img[..., :3] * img[..., 3:] + bg * (1.0 - img[..., 3:])
            if downscale > 1:
                h, w = img.shape[0] // downscale, img.shape[1] // downscale
                img = img[: h * downscale, : w * downscale].reshape(h, downscale, w, downscale, 3).mean(axis=(1, 3))
            images.append(img[..., :3])
            poses.append(np.asarray(fr["transform_matrix"], dtype=np.float32))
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
