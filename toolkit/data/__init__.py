"""Datasets of posed images: CS180 ``.npz`` files, Blender/NeRF ``transforms_*.json`` folders, and
the generated demo scene. :func:`load_dataset` picks the loader from the path.
"""

from .dataset import SceneDataset, Split, load_dataset
from .npz import load_npz, save_npz
from .blender import load_blender

__all__ = ["SceneDataset", "Split", "load_dataset", "load_npz", "save_npz", "load_blender"]
