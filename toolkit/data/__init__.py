"""Datasets of posed images: CS180 ``.npz`` files, Blender/NeRF ``transforms_*.json`` folders, and
the generated demo scene. :func:`load_dataset` picks the loader from the path;
:class:`PixelRaySampler` draws random training rays from a split's images.
"""

from .blender import load_blender
from .dataset import SceneDataset, Split
from .load import load_dataset
from .npz import load_npz, save_npz
from .pixel_sampler import PixelRaySampler

__all__ = ["SceneDataset", "Split", "load_dataset", "load_npz", "save_npz", "load_blender", "PixelRaySampler"]
