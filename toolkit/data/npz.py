"""The CS180 ``.npz`` layout: ``images_train``, ``c2ws_train``, ``images_val``, ``c2ws_val``,
``c2ws_test`` and ``focal``.

Poses are camera-to-world in **OpenCV axes** (the camera looks down +z), as in CS180's own file, and
``K = [[f, 0, W/2], [0, f, H/2], [0, 0, 1]]``. Optional keys the toolkit also writes and reads:
``K`` (3x3, for a principal point off the centre or ``fx != fy``), ``near`` and ``far``.
"""

from __future__ import annotations

import zipfile
from pathlib import Path

import numpy as np
import torch

from .._atomic import atomic_path
from ..cameras import Cameras, intrinsics_from_focal
from ..errors import ToolkitError
from .dataset import SceneDataset, Split

__all__ = ["load_npz", "save_npz", "REQUIRED_KEYS"]

REQUIRED_KEYS = ("focal",)  # or K; and at least one split: c2ws_<split>, with images_<split> in one of them
SPLITS = ("train", "val", "test")


def _images_to_float(name: str, images: np.ndarray) -> torch.Tensor:
    if images.ndim != 4 or images.shape[-1] not in (3, 4):
        raise ToolkitError(f"{name} must have shape (N, H, W, 3), got {images.shape}")
    if images.dtype == np.uint8:
        out = torch.from_numpy(images.astype(np.float32) / 255.0)
    else:
        out = torch.from_numpy(images.astype(np.float32))
        if not torch.isfinite(out).all():
            raise ToolkitError(f"{name} holds NaN or inf values")
        if out.numel() and float(out.max()) > 1.0 + 1e-6:  # float images stored in 0..255
            out = out / 255.0
    return out[..., :3].contiguous()


def _cameras(name: str, c2ws: np.ndarray, K: torch.Tensor, height: int, width: int) -> Cameras:
    if c2ws.ndim != 3 or c2ws.shape[1:] != (4, 4):
        raise ToolkitError(f"{name} must have shape (N, 4, 4), got {c2ws.shape}")
    try:
        return Cameras.from_K(K, torch.from_numpy(c2ws.astype(np.float32)), height, width)
    except ValueError as e:
        raise ToolkitError(f"{name}: {e}") from None


def load_npz(path, near: float | None = None, far: float | None = None) -> SceneDataset:
    """Load a CS180-layout ``.npz`` dataset.

    Args:
        path: the file.
        near, far: override the file's ``near``/``far`` (default 2 and 6 when the file has none).

    Every split the file has is loaded (``c2ws_<split>``, with ``images_<split>`` where present); a
    file holding only a test split loads too (``toolkit eval --split test`` on a held-out file).
    Which split a job needs is checked where it is used (``SceneDataset.split``).

    Raises:
        ToolkitError: no focal/K, no split, no split with images, images and poses of different
            counts, bad poses.

    Example:
        >>> import tempfile, os
        >>> import numpy as np
        >>> from toolkit.cameras import orbit_poses
        >>> p = save_npz(os.path.join(tempfile.mkdtemp(), "s.npz"), np.zeros((3, 4, 6, 3), np.uint8),
        ...              orbit_poses(3, 4.0).numpy(), 5.0, c2ws_test=orbit_poses(2, 4.0).numpy())
        >>> ds = load_npz(p, near=1.0)
        >>> ds.image_size, ds.train.cameras.K[0, 0, 0].item(), ds.near, len(ds.test), ds.test.images is None
        ((4, 6), 5.0, 1.0, 2, True)
    """
    path = Path(path)
    try:
        data = np.load(path, allow_pickle=False)
        keys = set(data.files)
    except (OSError, ValueError, zipfile.BadZipFile, EOFError) as e:
        raise ToolkitError(f"cannot read {path} as an .npz file: {e}") from None
    layout = "a CS180 dataset has images_train, c2ws_train, focal, and the val/test splits"
    present = [name for name in SPLITS if f"c2ws_{name}" in keys or f"images_{name}" in keys]
    missing = [f"c2ws_{name}" for name in present if f"c2ws_{name}" not in keys]
    if "K" not in keys and "focal" not in keys:
        missing.append("focal")
    if not present:
        missing = ["images_train", "c2ws_train"] + missing
    if missing:
        raise ToolkitError(f"{path} lacks the keys {missing} ({layout})")
    images = {name: _images_to_float(f"images_{name}", data[f"images_{name}"]) for name in present if f"images_{name}" in keys}
    if not images:
        raise ToolkitError(f"{path} has poses but no images in any split (images_train, images_val or images_test)")
    _, H, W, _ = next(iter(images.values())).shape
    if "K" in keys:
        K = torch.from_numpy(np.asarray(data["K"], dtype=np.float32))
        if K.shape != (3, 3):
            raise ToolkitError(f"K must be 3x3, got {tuple(K.shape)}")
    else:
        focal = float(np.asarray(data["focal"]).reshape(-1)[0])
        if not np.isfinite(focal) or focal <= 0:
            raise ToolkitError(f"focal must be a positive number, got {focal}")
        K = intrinsics_from_focal(focal, H, W)

    def split(name: str) -> Split | None:
        ck, ik = f"c2ws_{name}", f"images_{name}"
        if ck not in keys:
            return None
        c2ws = data[ck]
        imgs = images.get(name)
        if imgs is not None and imgs.shape[0] != c2ws.shape[0]:
            raise ToolkitError(f"{path}: {ik} holds {imgs.shape[0]} images but {ck} holds {c2ws.shape[0]} poses")
        if imgs is not None and imgs.shape[1:3] != (H, W):
            raise ToolkitError(f"{path}: {ik} are {imgs.shape[1]}x{imgs.shape[2]}, other images are {H}x{W}")
        return Split(_cameras(ck, c2ws, K, H, W), imgs)

    n = float(np.asarray(data["near"])) if "near" in keys else 2.0
    f = float(np.asarray(data["far"])) if "far" in keys else 6.0
    n = n if near is None else near
    f = f if far is None else far
    if not 0 <= n < f:
        raise ToolkitError(f"need 0 <= near < far, got near={n}, far={f}")
    aabb = None
    if "aabb" in keys:
        box = np.asarray(data["aabb"], dtype=np.float64).reshape(-1)
        if box.shape != (6,) or not np.isfinite(box).all() or (box[3:] <= box[:3]).any():
            raise ToolkitError(f"{path}: aabb must be 6 finite numbers [xmin, ymin, zmin, xmax, ymax, zmax] with max > min, got {box.tolist()}")
        aabb = tuple(float(v) for v in box)
    return SceneDataset(train=split("train"), val=split("val"), test=split("test"), near=n, far=f, aabb=aabb, source=str(path))


def save_npz(path, images_train, c2ws_train, focal, images_val=None, c2ws_val=None, c2ws_test=None,
             K=None, near=None, far=None, aabb=None) -> Path:
    """Write a CS180-layout dataset (images as uint8, poses as float32, OpenCV axes).

    The file is written to a temporary name and renamed, so a reader never sees half a file.
    ``aabb`` (optional): the scene box ``[xmin, ymin, zmin, xmax, ymax, zmax]`` in world units.

    Example:
        >>> import tempfile, os
        >>> from toolkit.cameras import orbit_poses
        >>> d = tempfile.mkdtemp()
        >>> p = save_npz(os.path.join(d, "s.npz"), np.zeros((2, 8, 8, 3), np.uint8), orbit_poses(2, 4.0).numpy(), 10.0)
        >>> load_npz(p).train.images.shape
        torch.Size([2, 8, 8, 3])
    """
    def u8(x):
        x = np.asarray(x)
        return x if x.dtype == np.uint8 else (np.clip(x, 0, 1) * 255 + 0.5).astype(np.uint8)

    arrays = {"images_train": u8(images_train), "c2ws_train": np.asarray(c2ws_train, np.float32), "focal": np.float32(focal)}
    if images_val is not None:
        arrays["images_val"] = u8(images_val)
    if c2ws_val is not None:
        arrays["c2ws_val"] = np.asarray(c2ws_val, np.float32)
    if c2ws_test is not None:
        arrays["c2ws_test"] = np.asarray(c2ws_test, np.float32)
    if K is not None:
        arrays["K"] = np.asarray(K, np.float32)
    if near is not None:
        arrays["near"] = np.float32(near)
    if far is not None:
        arrays["far"] = np.float32(far)
    if aabb is not None:
        arrays["aabb"] = np.asarray(aabb, np.float32).reshape(6)
    path = Path(path)
    with atomic_path(path) as tmp, open(tmp, "wb") as fh:
        np.savez_compressed(fh, **arrays)
    return path
