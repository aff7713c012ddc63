"""Checkpoints: ``torch.save`` of tensors and plain config only, written atomically.

A checkpoint is a dict with ``"format": "toolkit.nerf"``, a ``"version"``, the model ``"config"``
(plain dict), the model and optimizer state dicts, the step, the training seconds and the metric
history. It is written to a temporary file in the same folder and renamed over the old one, so an
interrupted write never leaves a broken checkpoint, and it loads with ``weights_only=True``.
"""

from __future__ import annotations

import pickle
import zipfile
from pathlib import Path

import torch

from ._atomic import atomic_open
from .errors import ToolkitError

__all__ = ["CHECKPOINT_FORMAT", "save_checkpoint", "load_checkpoint"]

CHECKPOINT_FORMAT = "toolkit.nerf"
CHECKPOINT_VERSION = 1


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
