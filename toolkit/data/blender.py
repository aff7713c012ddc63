"""Blender/NeRF synthetic folders and nerfstudio / instant-ngp ``transforms.json`` scenes.

A folder holds ``transforms_{train,val,test}.json`` (or one nerfstudio ``transforms.json``, loaded
as the training split) plus the images. Poses in the JSON are OpenGL camera-to-world (the camera
looks down -z, as in nerfstudio and instant-ngp); they are converted to OpenCV axes here, through
:func:`toolkit.cameras.opengl_to_opencv`, and used as they are (nerfstudio's ``applied_transform``
only records how they were made). Alpha is composited on ``background``.

Intrinsics: ``fl_x``, ``fl_y``, ``cx``, ``cy`` (pixel centres at +0.5, as COLMAP and nerfstudio
write them) where given, else ``f = W / (2 tan(camera_angle_x / 2))`` (``camera_angle_y`` for
``fy``) about the image centre; ``w``/``h`` must match the images; OpenCV distortion ``k1, k2,
p1, p2, k3`` is removed on load (:func:`toolkit.calibration.undistort.undistort_camera`, every
output pixel valid), so the dataset's images and K are pinhole. Each key may also be given per
frame (the frame's value wins); the frames of a split must agree, as a split holds one camera.
A camera model that cannot be undistorted that way (fisheye, equirectangular) is refused.
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import torch

from ..cameras import Cameras, scale_intrinsics
from ..errors import ToolkitError
from .dataset import SceneDataset, Split
from .images import check_regular_file, read_image, to_rgb
from .npz import check_intrinsics

__all__ = ["load_blender", "CAMERA_MODELS"]

MAX_ANGLE = math.radians(179.0)  # a wider field of view leaves a focal length of a fraction of a pixel

#: nerfstudio ``camera_model`` values the loader honours: perspective, with OpenCV's ``k1, k2, p1, p2, k3``.
CAMERA_MODELS = ("OPENCV", "PINHOLE", "SIMPLE_PINHOLE", "SIMPLE_RADIAL", "RADIAL")
_NUMBERS = ("fl_x", "fl_y", "cx", "cy", "w", "h", "k1", "k2", "k3", "k4", "p1", "p2", "camera_angle_x", "camera_angle_y")


def _read_image(path: Path, root: Path, what: str) -> np.ndarray:
    for candidate in (path, path.with_suffix(".png")) if path.suffix == "" else (path,):
        if candidate.exists():
            if not candidate.resolve().is_relative_to(root):  # a link that points out of the folder
                raise ToolkitError(f"image {candidate} leads out of the dataset folder {root}")
            check_regular_file(candidate, what)  # a FIFO would block the read forever
            try:
                return read_image(candidate)
            except Exception as e:  # imageio raises several types for corrupt files
                raise ToolkitError(f"cannot read image {candidate}: {e}") from None
    raise ToolkitError(f"missing image {path}")


def _read_transforms(f: Path) -> dict:
    check_regular_file(f, "transforms file")
    try:
        meta = json.loads(f.read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as e:
        raise ToolkitError(f"{f} is not a valid transforms file: {e}") from None
    if not isinstance(meta, dict) or not isinstance(meta.get("frames"), list):
        raise ToolkitError(f"{f}: 'frames' must be a list of frames")
    return meta


def _frame_path(folder: Path, root: Path, f: Path, i: int, fr) -> Path:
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


def _frame_pose(f: Path, i: int, fr: dict) -> np.ndarray:
    try:
        pose = np.asarray(fr.get("transform_matrix"), dtype=np.float32)
    except (TypeError, ValueError):
        pose = np.zeros(0, np.float32)
    if pose.shape != (4, 4):
        raise ToolkitError(f"{f}: frame {i} transform_matrix must be a 4x4 matrix of numbers")
    return pose


def _intrinsics(meta: dict, fr: dict, f: Path, i: int) -> dict:
    """Frame ``i``'s camera keys (its own, else the file's), checked one by one."""
    where = f"{f}: frame {i}" if any(k in fr for k in (*_NUMBERS, "camera_model")) else str(f)
    out = {}
    for k in _NUMBERS:
        v = fr.get(k, meta.get(k))
        if v is None:
            continue
        try:
            out[k] = float(v)
        except (TypeError, ValueError):
            raise ToolkitError(f"{where}: {k} must be a number, got {v!r}") from None
        if not math.isfinite(out[k]):
            raise ToolkitError(f"{where}: {k} must be a finite number, got {v!r}")
    for k in ("camera_angle_x", "camera_angle_y"):
        if k in out and not 0.0 < out[k] < MAX_ANGLE:
            raise ToolkitError(f"{where}: {k} must be a field of view in radians in (0, {MAX_ANGLE:.4f}), got {out[k]}")
    for k in ("w", "h"):
        if k in out and not (out[k] >= 1 and out[k] == int(out[k])):
            raise ToolkitError(f"{where}: {k} must be the image's size in pixels (a positive integer), got {out[k]:g}")
    model = fr.get("camera_model", meta.get("camera_model"))
    if model is not None:
        if model not in CAMERA_MODELS:
            raise ToolkitError(f"{where}: camera_model {model!r} cannot be loaded (fisheye and equirectangular images "
                               f"are not undistorted); the toolkit reads {', '.join(CAMERA_MODELS)}")
        out["camera_model"] = model
    if out.get("k4", 0.0) != 0.0:
        raise ToolkitError(f"{where}: k4 = {out['k4']:g} (nerfstudio's r^8 radial term) is not in OpenCV's model; "
                           "only k1, k2, k3, p1, p2 are undistorted")
    if "fl_x" not in out and "camera_angle_x" not in out:
        raise ToolkitError(f"{where} has no camera_angle_x (nor fl_x)")
    return out


def _same_camera(f: Path, first: dict, i: int, cam: dict) -> None:
    if cam != first:
        key = next(k for k in sorted(set(first) | set(cam)) if first.get(k) != cam.get(k))
        raise ToolkitError(f"{f}: frames 0 and {i} have different intrinsics ({key} {first.get(key, 'unset')} vs "
                           f"{cam.get(key, 'unset')}); a split holds one camera, so per-frame intrinsics must agree")


def _camera(f: Path, cam: dict, path: Path, width: int, height: int):
    """``(K, dist, undistortion)`` of the images, checked against them; ``undistortion`` is ``None``
    without distortion, else the :func:`~toolkit.calibration.undistort.undistort_camera` result."""
    w, h = cam.get("w", width), cam.get("h", height)
    if (w, h) != (width, height):
        raise ToolkitError(f"{f}: w, h say {w:g}x{h:g} but image {path} is {width}x{height}")
    fx = cam["fl_x"] if "fl_x" in cam else 0.5 * width / math.tan(0.5 * cam["camera_angle_x"])
    fy = cam.get("fl_y", 0.5 * height / math.tan(0.5 * cam["camera_angle_y"]) if "camera_angle_y" in cam else fx)
    K = check_intrinsics([[fx, 0.0, cam.get("cx", width / 2)], [0.0, fy, cam.get("cy", height / 2)], [0.0, 0.0, 1.0]],
                         width, height, f"{f}: K from fl_x, fl_y, cx, cy").astype(np.float64)
    dist = np.array([cam.get(k, 0.0) for k in ("k1", "k2", "p1", "p2", "k3")])
    if not dist.any():
        return K, dist, None
    from ..calibration.undistort import undistort_camera

    try:
        return K, dist, undistort_camera(K, dist, width, height, alpha=0.0)
    except ValueError as e:
        raise ToolkitError(f"{f}: distortion k1, k2, p1, p2, k3 = {dist.tolist()}: {e}") from None


def _downscaled(img: np.ndarray, downscale: int, path: Path) -> np.ndarray:
    if downscale == 1:
        return img
    h, w = img.shape[0] // downscale, img.shape[1] // downscale
    if h < 1 or w < 1:
        raise ToolkitError(f"image {path} is smaller than --downscale {downscale}")
    return img[: h * downscale, : w * downscale].reshape(h, downscale, w, downscale, 3).mean(axis=(1, 3))


def _load_split(folder: Path, root: Path, f: Path, bg: np.ndarray, downscale: int, max_images) -> Split | None:
    """One transforms file's frames: images undistorted, then downscaled; K to match."""
    from ..calibration.undistort import undistort

    meta = _read_transforms(f)
    frames = meta["frames"][:max_images] if max_images else meta["frames"]
    images, poses, first, lens = [], [], None, None
    for i, fr in enumerate(frames):
        path = _frame_path(folder, root, f, i, fr)
        poses.append(_frame_pose(f, i, fr))
        cam = _intrinsics(meta, fr, f, i)
        if first is not None:
            _same_camera(f, first, i, cam)
        img = to_rgb(_read_image(path, root, f"{f}: frame {i} image"), f"image {path}", background=bg)
        if img.ndim != 3:
            raise ToolkitError(f"image {path} must be one image, got shape {img.shape}")
        if first is None:
            first, size, lens = cam, img.shape, _camera(f, cam, path, img.shape[1], img.shape[0])
        elif img.shape != size:
            raise ToolkitError(f"{f}: images differ in size: {sorted({size, img.shape})}")
        if lens[2] is not None:
            img = undistort(img, lens[0], lens[1], camera=lens[2])
        images.append(_downscaled(img, downscale, path))
    if not images:
        return None
    H, W = images[0].shape[:2]
    K = torch.from_numpy(lens[2]["K"] if lens[2] is not None else lens[0]).float()
    K = scale_intrinsics(K, W / size[1], H / size[0]) if downscale > 1 else K
    try:
        cams = Cameras.from_K(K, torch.from_numpy(np.stack(poses)), H, W, convention="opengl")
    except ValueError as e:
        raise ToolkitError(f"{f}: {e}") from None
    return Split(cams, torch.from_numpy(np.stack(images)).float())


def load_blender(folder, background=None, downscale: int = 1, near: float = 2.0, far: float = 6.0, max_images: int | None = None) -> SceneDataset:
    """Load a Blender-format or nerfstudio scene folder.

    Args:
        folder: holds ``transforms_train.json`` (and optionally ``_val``/``_test``), or nerfstudio's
            single ``transforms.json`` (every frame a training frame).
        background: RGB in ``[0, 1]`` to composite RGBA images on (default white).
        downscale: integer factor to shrink images by (area averaging; intrinsics scaled exactly).
        near, far: the ray interval (NeRF's synthetic scenes: 2 and 6).
        max_images: keep at most this many images per split (quick experiments).

    Raises:
        ToolkitError: no transforms file, a missing or corrupt image, bad poses, an image path that
            is absolute or leaves ``folder`` (checked before the file is looked at), an image that is
            not a regular file (a named pipe would block), bad intrinsics, ``w``/``h`` that are not
            the images' size, frames of one split with different intrinsics, a camera model other
            than :data:`CAMERA_MODELS`.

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
        >>> with open(os.path.join(d, "transforms_train.json"), "w") as f:      # nerfstudio's intrinsics keys
        ...     json.dump({"fl_x": 5.0, "fl_y": 6.0, "cx": 1.5, "cy": 2.5, "w": 4, "h": 4, "camera_model": "PINHOLE",
        ...                "frames": [{"file_path": "train/r_0.png", "transform_matrix": pose}]}, f)
        >>> load_blender(d).train.cameras.K[0].tolist()
        [[5.0, 0.0, 1.5], [0.0, 6.0, 2.5], [0.0, 0.0, 1.0]]
    """
    folder = Path(folder)
    bg = np.asarray((1.0, 1.0, 1.0) if background is None else background, dtype=np.float32)
    if bg.shape != (3,) or not ((bg >= 0) & (bg <= 1)).all():
        raise ToolkitError(f"background must be three numbers in [0, 1], got {background}")
    train = folder / "transforms_train.json"
    if not train.exists() and (folder / "transforms.json").exists():
        train = folder / "transforms.json"  # nerfstudio: one file, every frame trains
    if not train.exists():
        raise ToolkitError(f"{folder} has no transforms_train.json (nor a nerfstudio transforms.json)")
    if not isinstance(downscale, int) or downscale < 1:
        raise ToolkitError(f"downscale must be a positive integer, got {downscale}")
    root = folder.resolve()

    def split(f: Path) -> Split | None:
        return _load_split(folder, root, f, bg, downscale, max_images) if f.exists() else None

    return SceneDataset(train=split(train), val=split(folder / "transforms_val.json"),
                        test=split(folder / "transforms_test.json"), near=near, far=far,
                        background=tuple(float(x) for x in bg), source=str(folder))
