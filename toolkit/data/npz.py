"""The CS180 ``.npz`` layout: ``images_train``, ``c2ws_train``, ``images_val``, ``c2ws_val``,
``c2ws_test`` and ``focal``.

Poses are camera-to-world in **OpenCV axes** (the camera looks down +z), as in CS180's own file, and
``K = [[f, 0, W/2], [0, f, H/2], [0, 0, 1]]``. Optional keys the toolkit also writes and reads:
``K`` (3x3, for a principal point off the centre or ``fx != fy``), ``near`` and ``far``, ``aabb``
(the scene box, world units), ``background_model`` (one of :data:`toolkit.fields.BACKGROUND_MODELS`;
``"room"`` for a capture on a floor), ``view_dependence`` (a boolean; ``False`` for a phone capture,
whose photos do not support view-dependent colour: :class:`~toolkit.data.SceneDataset`) and
``grid_lr_scale`` (a number > 0: the ``fast`` model's lr relative to its preset's; 0.3 for a phone capture).
"""

from __future__ import annotations

import difflib
import sys
import zipfile
import zlib
from pathlib import Path

import numpy as np
import torch

from .._atomic import atomic_path
from .._checks import check_aabb, check_positive_number
from ..cameras import Cameras, intrinsics_from_focal
from ..errors import ToolkitError
from ..fields import BACKGROUND_MODELS
from .dataset import SceneDataset, Split
from .images import to_rgb, to_unit_float
from .npz_headers import check_npz_sizes, npz_members

__all__ = ["load_npz", "save_npz", "check_intrinsics", "unknown_keys", "sparse_points", "KNOWN_KEYS"]

SPLITS = ("train", "val", "test")
KNOWN_KEYS = tuple(f"{kind}_{split}" for split in SPLITS for kind in ("images", "c2ws")) + (
    "focal", "K", "near", "far", "aabb", "background_model", "view_dependence", "grid_lr_scale",
    "points_xyz", "points_rgb")
LAYOUT = "a CS180 dataset has images_train, c2ws_train, focal, and the val/test splits"


def _images_to_float(name: str, images: np.ndarray) -> torch.Tensor:
    if images.ndim not in (3, 4) or (images.ndim == 4 and images.shape[-1] not in (1, 2, 3, 4)):
        raise ToolkitError(f"{name} must have shape (N, H, W, 3) (or gray (N, H, W), (N, H, W, 1..4)), got {images.shape}")
    if images.shape[0] == 0:
        raise ToolkitError(f"{name} holds no images")
    if images.ndim == 4 and images.shape[-1] == 4:
        images = images[..., :3]  # alpha is dropped: the npz layout has no background to composite on
    return torch.from_numpy(to_rgb(images if images.ndim == 4 else images[..., None], name))


def _number(path, name: str, value) -> float:
    a = np.asarray(value)
    if a.dtype.kind not in "iuf" or a.size != 1 or not np.isfinite(a.astype(np.float64)).all():
        raise ToolkitError(f"{path}: {name} must be one finite number, got {a.dtype} of shape {a.shape}")
    return float(a.reshape(-1)[0])


def _read_members(path: Path, names) -> dict:
    """The arrays ``names`` of the archive, read now, so a corrupt member is reported here with its name."""
    name = None
    try:
        with np.load(path, allow_pickle=False) as data:
            out = {}
            for name in names:
                out[name] = data[name]
            return out
    except ValueError as e:
        if "pickle" in str(e):
            raise ToolkitError(f"{path}: member {name!r} is an object array (pickled Python objects), "
                               "which the toolkit does not load; store numbers only") from None
        raise ToolkitError(f"cannot read {path}: member {name!r}: {e}") from None
    except (OSError, zipfile.BadZipFile, EOFError, zlib.error, KeyError) as e:
        where = f"member {name!r}" if name else "the archive"
        raise ToolkitError(f"cannot read {path}: {where} is corrupt ({e})") from None


def unknown_keys(keys) -> dict:
    """Each of ``keys`` that :func:`load_npz` does not read, with the known key it nearly spells
    and the file lacks (``None``: no near miss).

    Example:
        >>> unknown_keys(["images_train", "c2ws_train", "focal", "imgs_val", "notes"])
        {'imgs_val': 'images_val', 'notes': None}
    """
    absent = [k for k in KNOWN_KEYS if k not in keys]
    return {k: next(iter(difflib.get_close_matches(k, absent, n=1)), None) for k in sorted(keys) if k not in KNOWN_KEYS}


def sparse_points(path, data, keys) -> tuple | None:
    """``(xyz (P, 3) float32, rgb (P, 3) uint8)`` of a dataset's ``points_xyz`` / ``points_rgb``
    (structure-from-motion points; grey without colours), or None without ``points_xyz``.

    Example:
        >>> xyz, rgb = sparse_points("d.npz", {"points_xyz": np.zeros((2, 3))}, {"points_xyz"})
        >>> xyz.shape, rgb[0].tolist()
        ((2, 3), [128, 128, 128])
        >>> sparse_points("d.npz", {"points_xyz": np.zeros(4)}, {"points_xyz"})
        Traceback (most recent call last):
        ...
        toolkit.errors.ToolkitError: d.npz: points_xyz must be (P, 3) finite numbers, got shape (4,)
    """
    if "points_xyz" not in keys:
        return None
    xyz = np.asarray(data["points_xyz"])
    if xyz.ndim != 2 or xyz.shape[1] != 3 or xyz.dtype.kind not in "iuf" or not np.isfinite(xyz).all():
        raise ToolkitError(f"{path}: points_xyz must be (P, 3) finite numbers, got shape {xyz.shape}")
    rgb = np.asarray(data["points_rgb"]) if "points_rgb" in keys else np.full(xyz.shape, 128, np.uint8)
    if rgb.shape != xyz.shape or rgb.dtype != np.uint8:
        raise ToolkitError(f"{path}: points_rgb must be (P, 3) uint8 like points_xyz {xyz.shape}, got "
                           f"{rgb.shape} {rgb.dtype}")
    return xyz.astype(np.float32), rgb


def _open(path: Path) -> tuple:
    """``(arrays, notes)``: the known arrays of ``path``, read once their headers passed
    :func:`~toolkit.data.npz_headers.check_npz_sizes`, and a warning for each unknown key. A near
    miss of a required key is an error: the file would load as something it is not."""
    members = npz_members(path)
    unknown = unknown_keys(members)
    required = ["images_train", "c2ws_train"] + ([] if "K" in members else ["focal"])
    for key, guess in unknown.items():
        if guess in required:
            raise ToolkitError(f"{path} lacks {guess!r} but holds {key!r}: did you mean {guess!r}? ({LAYOUT})")
    known = [k for k in members if k not in unknown]
    check_npz_sizes(path, {k: members[k] for k in known})
    notes = [f"{path}: unknown key {k!r} ignored" + (f" (did you mean {g!r}?)" if g else "") for k, g in unknown.items()]
    return _read_members(path, known), notes


def _cameras(name: str, c2ws: np.ndarray, K: torch.Tensor, height: int, width: int) -> Cameras:
    if c2ws.dtype.kind not in "iuf" or c2ws.ndim != 3 or c2ws.shape[1:] != (4, 4):
        raise ToolkitError(f"{name} must be numbers of shape (N, 4, 4), got {c2ws.dtype} of shape {c2ws.shape}")
    try:
        return Cameras.from_K(K, torch.from_numpy(c2ws.astype(np.float32)), height, width)
    except ValueError as e:
        raise ToolkitError(f"{name}: {e}") from None


def check_intrinsics(K, width: int, height: int, name: str = "K") -> np.ndarray:
    """``K`` as a float32 3x3 matrix, checked: finite, positive focal lengths, last row ``[0, 0, 1]``,
    principal point inside the ``width`` x ``height`` image.

    Raises:
        ToolkitError: naming ``name`` and what is wrong.

    Example:
        >>> check_intrinsics([[50, 0, 4], [0, 50, 4], [0, 0, 1]], 8, 8).dtype
        dtype('float32')
        >>> check_intrinsics(np.zeros((3, 3)), 8, 8)
        Traceback (most recent call last):
        ...
        toolkit.errors.ToolkitError: K: focal lengths fx, fy must be positive, got 0, 0
    """
    try:
        k = np.asarray(K, dtype=np.float64)
    except (TypeError, ValueError):
        raise ToolkitError(f"{name} must be a 3x3 matrix of numbers") from None
    if k.shape != (3, 3):
        raise ToolkitError(f"{name} must be 3x3, got shape {k.shape}")
    if not np.isfinite(k).all():
        raise ToolkitError(f"{name} holds NaN or inf values")
    if not (k[0, 0] > 0 and k[1, 1] > 0):
        raise ToolkitError(f"{name}: focal lengths fx, fy must be positive, got {k[0, 0]:g}, {k[1, 1]:g}")
    if not np.allclose(k[2], [0, 0, 1]) or k[1, 0] != 0:
        raise ToolkitError(f"{name} must have the form [[fx, s, cx], [0, fy, cy], [0, 0, 1]], got {k.tolist()}")
    if not (0 < k[0, 2] < width and 0 < k[1, 2] < height):
        raise ToolkitError(f"{name}: the principal point ({k[0, 2]:g}, {k[1, 2]:g}) lies outside the {width}x{height} image")
    return k.astype(np.float32)


def load_npz(path, near: float | None = None, far: float | None = None) -> SceneDataset:
    """Load a CS180-layout ``.npz`` dataset.

    Args:
        path: the file.
        near, far: override the file's ``near``/``far`` (default 2 and 6 when the file has none).

    Every split the file has is loaded (``c2ws_<split>``, with ``images_<split>`` where present); a
    file holding only a test split loads too (``toolkit eval --split test`` on a held-out file).
    Which split a job needs is checked where it is used (``SceneDataset.split``).

    Each member's header is read first (:mod:`toolkit.data.npz_headers`): arrays too large for the
    machine, truncated or inflating like a zip bomb are refused before any is loaded. A key the
    layout does not know is not loaded and gets a warning on stderr (naming the key it nearly
    spells); a near miss of a required key (``imgs_train``) is an error.

    Raises:
        ToolkitError: no focal/K, no split, no split with images, images and poses of different
            counts, bad poses, arrays that do not fit in memory, a misspelt required key.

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
    data, notes = _open(path)
    keys = set(data)
    layout = LAYOUT
    present = [name for name in SPLITS if f"c2ws_{name}" in keys or f"images_{name}" in keys]
    missing = [f"c2ws_{name}" for name in present if f"c2ws_{name}" not in keys]
    if "K" not in keys and "focal" not in keys:
        missing.append("focal")
    if not present:
        missing = ["images_train", "c2ws_train"] + missing
    if missing:
        raise ToolkitError(f"{path} lacks the keys {missing} ({layout})")
    def empty(name):  # an empty val/test split is no split
        ck, ik = f"c2ws_{name}", f"images_{name}"
        return name != "train" and all(k not in keys or (data[k].ndim >= 1 and data[k].shape[0] == 0) for k in (ck, ik))

    present = [name for name in present if not empty(name)]
    images = {name: _images_to_float(f"images_{name}", data[f"images_{name}"]) for name in present if f"images_{name}" in keys}
    if not images:
        raise ToolkitError(f"{path} has poses but no images in any split (images_train, images_val or images_test)")
    _, H, W, _ = next(iter(images.values())).shape
    if "K" in keys:
        K = torch.from_numpy(check_intrinsics(data["K"], W, H, f"{path}: K"))
    else:
        focal = _number(path, "focal", data["focal"])
        if focal <= 0:
            raise ToolkitError(f"{path}: focal must be a positive number, got {focal}")
        K = intrinsics_from_focal(focal, H, W)

    def split(name: str) -> Split | None:
        ck, ik = f"c2ws_{name}", f"images_{name}"
        if ck not in keys or name not in present:
            return None
        c2ws = data[ck]
        imgs = images.get(name)
        if imgs is not None and imgs.shape[0] != c2ws.shape[0]:
            raise ToolkitError(f"{path}: {ik} holds {imgs.shape[0]} images but {ck} holds {c2ws.shape[0]} poses")
        if imgs is not None and imgs.shape[1:3] != (H, W):
            raise ToolkitError(f"{path}: {ik} are {imgs.shape[1]}x{imgs.shape[2]}, other images are {H}x{W}")
        return Split(_cameras(ck, c2ws, K, H, W), imgs)

    n = _number(path, "near", data["near"]) if "near" in keys else 2.0
    f = _number(path, "far", data["far"]) if "far" in keys else 6.0
    n = n if near is None else near
    f = f if far is None else far
    if not 0 <= n < f:
        raise ToolkitError(f"need 0 <= near < far, got near={n}, far={f}")
    aabb = None
    if "aabb" in keys:
        box = np.asarray(data["aabb"]).reshape(-1)
        box = box.astype(np.float64) if box.dtype.kind in "iuf" else np.zeros(0)
        try:
            check_aabb(box.tolist(), f"{path}: aabb")
        except ValueError as e:
            raise ToolkitError(str(e)) from None
        aabb = tuple(float(v) for v in box)
    background_model = None
    if "background_model" in keys:
        value = data["background_model"]
        background_model = str(value.reshape(-1)[0]) if value.dtype.kind == "U" and value.size == 1 else None
        if background_model not in BACKGROUND_MODELS:
            raise ToolkitError(f"{path}: background_model must be one of {list(BACKGROUND_MODELS)}, got {value!r}")
    view_dependence = None
    if "view_dependence" in keys:
        value = np.asarray(data["view_dependence"])
        if value.dtype != np.bool_ or value.size != 1:
            raise ToolkitError(f"{path}: view_dependence must be one boolean, got {value!r}")
        view_dependence = bool(value.reshape(-1)[0])
    grid_lr_scale = None
    if "grid_lr_scale" in keys:
        grid_lr_scale = float(f"{_number(path, 'grid_lr_scale', data['grid_lr_scale']):.7g}")  # float32 -> its decimal
        try:
            check_positive_number("grid_lr_scale", grid_lr_scale)
        except ValueError as e:
            raise ToolkitError(f"{path}: {e}") from None
    ds = SceneDataset(train=split("train"), val=split("val"), test=split("test"), near=n, far=f, aabb=aabb,
                      background_model=background_model, view_dependence=view_dependence,
                      grid_lr_scale=grid_lr_scale, sparse_points=sparse_points(path, data, keys),
                      source=str(path))
    for note in notes:  # once the file loaded: a refused file gets its one error line only
        print(f"warning: {note}", file=sys.stderr)
    return ds


def save_npz(path, images_train, c2ws_train, focal, images_val=None, c2ws_val=None, c2ws_test=None,
             K=None, near=None, far=None, aabb=None, background_model=None, view_dependence=None,
             grid_lr_scale=None) -> Path:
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
        >>> p = save_npz(p, np.full((2, 8, 8, 3), 65535, np.uint16), orbit_poses(2, 4.0).numpy(), 10.0)
        >>> float(load_npz(p).train.images.max())   # 16 bits: white, scaled by their range
        1.0
    """
    def u8(x):  # integers scaled by their range (uint16 / 65535), floats clipped to [0, 1]
        x = np.asarray(x)
        if x.dtype == np.uint8:
            return x
        x = to_unit_float(x, "images") if x.dtype.kind in "ub" else x
        return (np.clip(x, 0, 1) * 255 + 0.5).astype(np.uint8)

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
    if background_model is not None:
        if background_model not in BACKGROUND_MODELS:
            raise ValueError(f"background_model must be one of {list(BACKGROUND_MODELS)}, got {background_model!r}")
        arrays["background_model"] = np.array(background_model)
    if aabb is not None:
        arrays["aabb"] = np.asarray(aabb, np.float32).reshape(6)
    if view_dependence is not None:
        arrays["view_dependence"] = np.array(bool(view_dependence))
    if grid_lr_scale is not None:
        arrays["grid_lr_scale"] = np.float32(check_positive_number("grid_lr_scale", grid_lr_scale))
    path = Path(path)
    with atomic_path(path) as tmp, open(tmp, "wb") as fh:
        np.savez_compressed(fh, **arrays)
    return path
