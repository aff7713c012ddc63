"""Checkpoints: ``torch.save`` of tensors and plain config only, written atomically.

A checkpoint is a dict with ``"format": "toolkit.nerf"``, a ``"version"``, the model ``"config"``
(plain dict), the model and optimizer state dicts, the step, the training seconds and the metric
history. It is written to a temporary file in the same folder and renamed over the old one, so an
interrupted write never leaves a broken checkpoint, and it loads with ``weights_only=True``.

A loaded checkpoint is checked as strictly as the command line before a model is built from it:
its ``config`` against the setting table ``--set`` uses (:func:`check_config`), its ``scene`` with
the checks a dataset's cameras, box and ray interval get (:func:`check_scene`), every weight for
NaN and inf (:func:`check_weights`), and a state dict that does not fit the model is named tensor
by tensor (:func:`load_weights`). Each refusal is one :class:`~toolkit.errors.ToolkitError` line.
"""

from __future__ import annotations

import math
import pickle
import zipfile
from pathlib import Path

import torch

from ._atomic import atomic_open
from ._checks import check_aabb, check_positive_int, check_rigid
from .arguments import one_line
from .errors import ToolkitError

__all__ = ["CHECKPOINT_FORMAT", "SCENE_KEYS", "save_checkpoint", "load_checkpoint", "check_config", "check_scene",
           "check_weights", "load_weights"]

CHECKPOINT_FORMAT = "toolkit.nerf"
CHECKPOINT_VERSION = 1
SCENE_KEYS = ("near", "far", "height", "width", "K", "train_c2ws")  # what a checkpoint's "scene" must hold
MAX_NAMED = 3  # tensors a mismatch message names before it counts the rest


def save_checkpoint(path, payload: dict, parents: bool = True) -> Path:
    """Atomically write ``payload`` (plus format and version) to ``path``.

    ``parents``: create the folder if needed (a run passes ``False``: its folder removed under it is
    an error, not made again). A full disk raises :class:`toolkit._atomic.WriteError` naming ``path``
    (``torch.save`` writes through a Python file, so the ``OSError`` of the disk is not lost in its own
    error); the previous checkpoint is then as it was.

    Example:
        >>> import tempfile, os
        >>> p = save_checkpoint(os.path.join(tempfile.mkdtemp(), "c.pt"), {"config": {"model": "vanilla"}, "step": 3})
        >>> load_checkpoint(p)["step"]
        3
    """
    path = Path(path)
    with atomic_open(path, "wb", parents=parents) as fh:
        torch.save(dict(payload, format=CHECKPOINT_FORMAT, version=CHECKPOINT_VERSION), fh)
    return path


def load_checkpoint(path, map_location="cpu") -> dict:
    """Load a toolkit checkpoint with ``weights_only=True``.

    Raises:
        ToolkitError: the file is missing, unreadable, or not a toolkit checkpoint.

    Example:
        >>> import tempfile, os
        >>> p = os.path.join(tempfile.mkdtemp(), "c.pt")
        >>> ckpt = load_checkpoint(save_checkpoint(p, {"step": 7, "model": {"w": torch.ones(2)}}))
        >>> ckpt["step"], ckpt["format"], ckpt["model"]["w"].tolist()
        (7, 'toolkit.nerf', [1.0, 1.0])
        >>> torch.save({"step": 1}, p); load_checkpoint(p)
        Traceback (most recent call last):
        ...
        toolkit.errors.ToolkitError: ... is not a toolkit checkpoint
        >>> _ = open(p, "wb").write(b"garbage"); load_checkpoint(p)
        Traceback (most recent call last):
        ...
        toolkit.errors.ToolkitError: cannot read checkpoint ...: the file is corrupt or not a PyTorch checkpoint
    """
    path = Path(path)
    if not path.is_file():
        raise ToolkitError(f"no such checkpoint: {path}")
    try:
        data = torch.load(path, map_location=map_location, weights_only=True)
    except pickle.UnpicklingError as e:
        if zipfile.is_zipfile(path) and "weights only" in str(e).lower():
            raise ToolkitError(f"{path} holds pickled Python objects, not only tensors and plain data; the toolkit "
                               "loads checkpoints with weights_only=True and will not unpickle it") from None
        raise ToolkitError(f"cannot read checkpoint {path}: the file is corrupt or not a PyTorch checkpoint") from None
    except Exception:  # zip, pickle and OS errors of several kinds, often with an empty or cryptic reason
        raise ToolkitError(f"cannot read checkpoint {path}: the file is corrupt or not a PyTorch checkpoint") from None
    if not isinstance(data, dict) or data.get("format") != CHECKPOINT_FORMAT:
        raise ToolkitError(f"{path} is not a toolkit checkpoint")
    if data.get("version") != CHECKPOINT_VERSION:
        raise ToolkitError(f"{path} has checkpoint version {data.get('version')}, this toolkit reads {CHECKPOINT_VERSION}")
    return data


def check_config(config, state=None, source: str = "the checkpoint") -> dict:
    """A checkpoint's model ``config``, completed for the settings it predates
    (:func:`toolkit.models.stored_config`, given its model ``state``) and checked against the
    setting table ``--set`` uses (:func:`toolkit.settings.validate_config`).

    Raises:
        ToolkitError: ``"<source>: config ..."``, naming the model or the setting and its value.

    Example:
        >>> check_config({"model": "vanilla", "width": 16})["width"]
        16
        >>> check_config({"model": "vanilla", "width": -1}, source="c.pt")
        Traceback (most recent call last):
        ...
        toolkit.errors.ToolkitError: c.pt: config width must be an integer >= 1, got -1
        >>> check_config({"model": "nope"}, source="c.pt")
        Traceback (most recent call last):
        ...
        toolkit.errors.ToolkitError: c.pt: config model 'nope' is not a known model; choose from fast, hierarchical, vanilla
    """
    from .models import MODEL_PRESETS, model_config, stored_config
    from .settings import validate_config

    if not isinstance(config, dict) or "model" not in config:
        raise ToolkitError(f"{source}: config must be a dict with a 'model' key, got {type(config).__name__}")
    name = config["model"]
    if not isinstance(name, str) or name not in MODEL_PRESETS:
        raise ToolkitError(f"{source}: config model {name!r} is not a known model; choose from {', '.join(sorted(MODEL_PRESETS))}")
    cfg = stored_config(config, state)
    unknown = sorted(set(cfg) - set(MODEL_PRESETS[name][0]) - {"model"}, key=str)
    if unknown:
        raise ToolkitError(f"{source}: config holds settings model {name!r} does not have: {', '.join(map(repr, unknown))}")
    validate_config(model_config(name, **{k: v for k, v in cfg.items() if k != "model"}), MODEL_PRESETS[name][0],
                    where=f"{source}: config ")
    return cfg


def check_weights(state, source: str = "the checkpoint", what: str = "model weight") -> dict:
    """Refuse a state dict that is not a dict of tensors, or whose floating-point tensors hold NaN or inf.

    Raises:
        ToolkitError: ``"<source>: model weight '<name>' holds NaN"`` (or ``inf``, or both).

    Example:
        >>> check_weights({"w": torch.ones(2)})["w"].tolist()
        [1.0, 1.0]
        >>> check_weights({"w": torch.tensor([1.0, float("nan")])}, "c.pt")
        Traceback (most recent call last):
        ...
        toolkit.errors.ToolkitError: c.pt: model weight 'w' holds NaN
    """
    if not isinstance(state, dict):
        raise ToolkitError(f"{source}: its {what}s must be a dict of tensors, got {type(state).__name__}")
    for name, t in state.items():
        if not isinstance(t, torch.Tensor):
            raise ToolkitError(f"{source}: {what} {name!r} is not a tensor but {type(t).__name__}")
        if t.is_floating_point() or t.is_complex():
            bad = [word for word, test in (("NaN", torch.isnan), ("inf", torch.isinf)) if bool(test(t).any())]
            if bad:
                raise ToolkitError(f"{source}: {what} {name!r} holds {' and '.join(bad)}")
    return state


def _scene_number(scene: dict, key: str, source: str) -> float:
    value = scene[key]
    if isinstance(value, torch.Tensor) and value.numel() == 1:
        value = value.item()
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
        raise ToolkitError(f"{source}: scene {key} must be one finite number, got {value!r}")
    return float(value)


def _scene_poses(scene: dict, key: str, source: str) -> None:
    poses = scene[key]
    try:
        if not isinstance(poses, torch.Tensor) or poses.ndim != 3 or len(poses) == 0 or not poses.is_floating_point():
            raise ValueError(f"must be a float tensor of shape (N, 4, 4) with N >= 1, got {getattr(poses, 'shape', type(poses).__name__)}")
        check_rigid(key, poses)
    except ValueError as e:
        raise ToolkitError(f"{source}: scene {key}: {one_line(e)}") from None


def check_scene(scene, source: str = "the checkpoint") -> dict:
    """Check a checkpoint's ``scene`` as a dataset's is checked: the image size, the intrinsics ``K``
    (:func:`toolkit.data.npz.check_intrinsics`), ``0 <= near < far``, rigid camera poses, the box
    (:func:`toolkit._checks.check_aabb`) and the background colour; a pose-refined run's cameras too.

    Raises:
        ToolkitError: ``"<source>: scene ..."`` naming the entry and what is wrong.

    Example:
        >>> scene = {"near": 2.0, "far": 6.0, "height": 4, "width": 4, "K": torch.tensor([[5.0, 0, 2], [0, 5, 2], [0, 0, 1]]),
        ...          "train_c2ws": torch.eye(4)[None]}
        >>> check_scene(scene)["far"]
        6.0
        >>> check_scene(dict(scene, K=torch.tensor([[-5.0, 0, 2], [0, 5, 2], [0, 0, 1]])), "c.pt")
        Traceback (most recent call last):
        ...
        toolkit.errors.ToolkitError: c.pt: scene K: focal lengths fx, fy must be positive, got -5, 5
    """
    from .data.npz import check_intrinsics
    from .settings import SETTINGS

    missing = [k for k in SCENE_KEYS if not isinstance(scene, dict) or k not in scene]
    if missing:
        raise ToolkitError(f"{source} is not a NeRF training checkpoint: its scene lacks {', '.join(map(repr, missing))}")
    try:
        height, width = (check_positive_int(f"scene {k}", scene[k]) for k in ("height", "width"))
    except ValueError as e:
        raise ToolkitError(f"{source}: {e}") from None
    near, far = _scene_number(scene, "near", source), _scene_number(scene, "far", source)
    if not 0 <= near < far:
        raise ToolkitError(f"{source}: scene needs 0 <= near < far, got near={near:g}, far={far:g}")
    for key in ("K", "refined_K"):  # a refined run renders with the first of its refined intrinsics
        if key in scene:
            K = scene[key][0] if key == "refined_K" and len(scene[key]) else scene[key]
            check_intrinsics(K.detach().cpu() if isinstance(K, torch.Tensor) else K, width, height, f"{source}: scene {key}")
    for key in ("train_c2ws", "refined_c2ws"):
        if key in scene:
            _scene_poses(scene, key, source)
    if scene.get("aabb") is not None:
        try:
            check_aabb(scene["aabb"], f"{source}: scene aabb")
        except ValueError as e:
            raise ToolkitError(str(e)) from None
    expected = SETTINGS["background"].check(scene.get("background"))
    if expected is not None:
        raise ToolkitError(f"{source}: scene background must be {expected}, got {scene.get('background')!r}")
    return scene


def _shape(t) -> str:
    return str(tuple(t.shape)) if isinstance(t, torch.Tensor) else type(t).__name__


def _named(names) -> str:
    names = sorted(names)
    more = f" and {len(names) - MAX_NAMED} more" if len(names) > MAX_NAMED else ""
    return ", ".join(map(repr, names[:MAX_NAMED])) + more


def load_weights(model: torch.nn.Module, state: dict, source: str = "the checkpoint") -> torch.nn.Module:
    """``model.load_state_dict(state)``, where a state dict that does not fit is one line naming the
    missing and unexpected tensors and each tensor whose shape differs, with both shapes.

    Raises:
        ToolkitError: ``"<source>: its weights do not fit its model: ..."``.

    Example:
        >>> load_weights(torch.nn.Linear(2, 3), {"weight": torch.zeros(3, 2), "bias": torch.zeros(3)}).out_features
        3
        >>> load_weights(torch.nn.Linear(2, 3), {"weight": torch.zeros(2, 2), "extra": torch.zeros(1)}, "c.pt")
        Traceback (most recent call last):
        ...
        toolkit.errors.ToolkitError: c.pt: its weights do not fit its model: 'weight' is (2, 2) in the checkpoint but (3, 2) in the model; missing 'bias'; unexpected 'extra'
    """
    try:
        model.load_state_dict(state)
        return model
    except RuntimeError as e:
        error = e
    own = model.state_dict()
    shapes = [f"{k!r} is {_shape(state[k])} in the checkpoint but {tuple(own[k].shape)} in the model"
              for k in sorted(set(own) & set(state)) if _shape(state[k]) != str(tuple(own[k].shape))]
    parts = shapes[:MAX_NAMED] + ([f"{len(shapes) - MAX_NAMED} more of another shape"] if len(shapes) > MAX_NAMED else [])
    missing, unexpected = set(own) - set(state), set(state) - set(own)
    parts += ([f"missing {_named(missing)}"] if missing else []) + ([f"unexpected {_named(unexpected)}"] if unexpected else [])
    if not parts:  # a model's own load hook refused it
        parts = [one_line(str(error).splitlines()[-1] if str(error).strip() else type(error).__name__)]
    raise ToolkitError(f"{source}: its weights do not fit its model: {'; '.join(parts)}")
