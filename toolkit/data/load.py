"""Open any dataset the toolkit reads: :func:`load_dataset` dispatches on the path."""

from __future__ import annotations

from pathlib import Path

from ..errors import ToolkitError
from .blender import load_blender
from .dataset import SceneDataset
from .npz import load_npz

__all__ = ["load_dataset"]


def load_dataset(path, background=None, **kwargs) -> SceneDataset:
    """Load a CS180-layout ``.npz`` file or a Blender-format folder (``transforms_*.json``).

    Args:
        path: the file or folder.
        background: for RGBA images (Blender), the colour to composite on (default white for
            Blender folders, as in NeRF's synthetic scenes).

    Raises:
        ToolkitError: the path is missing or is not a dataset the toolkit can read.

    Example:
        >>> import tempfile, os
        >>> from toolkit.data.demo_scene import make_demo_dataset
        >>> p = make_demo_dataset(os.path.join(tempfile.mkdtemp(), "demo.npz"), size=4, n_train=2, n_val=1, n_test=2)
        >>> ds = load_dataset(p)
        >>> len(ds.train), ds.image_size, (ds.near, ds.far)
        (2, (4, 4), (2.0, 6.0))
        >>> load_dataset("no/such/file.npz")
        Traceback (most recent call last):
        ...
        toolkit.errors.ToolkitError: no such file or folder: no/such/file.npz
    """
    p = Path(path)
    if not p.exists():
        raise ToolkitError(f"no such file or folder: {p}")
    if p.is_dir():
        return load_blender(p, background=background, **kwargs)
    if p.suffix == ".npz":
        return load_npz(p, **kwargs)
    raise ToolkitError(f"{p} is neither a .npz dataset nor a folder with transforms_*.json")
