"""Radiance-field models: the contract (:mod:`.base`), the parts both families share (:mod:`.parts`), the
MLP family (:mod:`.mlp`), the voxel family (:mod:`.voxel`) and the registry of presets (:mod:`.registry`);
every preset's settings are declared in :mod:`toolkit.settings`.

Example:
    >>> from toolkit.models import build_model, Model
    >>> isinstance(build_model({"model": "fast", "resolution": 8, "occupancy_resolution": 4}), Model)
    True
"""

from .base import Model
from .mlp import NERF_DEFAULTS, RadianceFieldModel
from .parts import SampledModel, query_field
from .registry import MODEL_PRESETS, build_model, model_config, register_model, stored_config
from .voxel import VOXEL_DEFAULTS, VoxelModel, build_voxel_model

__all__ = [
    "Model", "SampledModel", "RadianceFieldModel", "VoxelModel", "query_field", "build_model", "build_voxel_model", "model_config",
    "register_model", "stored_config", "MODEL_PRESETS", "NERF_DEFAULTS", "VOXEL_DEFAULTS",
]
