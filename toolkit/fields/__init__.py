"""Fields: the shared :class:`MLP`, the 2D :class:`NeuralField2D`, :class:`NeRFField`, :class:`VoxelField`
and the fields outside the scene box, one kind a module.

* :mod:`toolkit.fields.base`: :class:`MLP`, :class:`FieldOutputs`, :func:`get_density_activation`,
  :func:`field_frame` (the network frame of a scene box);
* :mod:`toolkit.fields.image`: :class:`NeuralField2D` (pixel coordinates to colour);
* :mod:`toolkit.fields.nerf`: :class:`NeRFField` (NeRF's radiance MLP);
* :mod:`toolkit.fields.voxel`: :class:`VoxelField` (density and SH colour in dense grids, no MLP);
* :mod:`toolkit.fields.contraction`: :func:`contract` (mip-NeRF 360's contraction);
* :mod:`toolkit.fields.background`: :class:`DirectionalBackground`, :class:`GroundBackground`,
  :class:`ContractedBackground` and :func:`background_field`.

The 2D field and the NeRF share the encoding and the MLP: the 2D case is the same kind of network
with a 2D input and no renderer. A radiance field answers ``field(positions, directions)`` with a
:class:`FieldOutputs` (density and colour per point) and ``field.density(positions)`` with the
density alone. Every name is importable from ``toolkit.fields`` itself.
"""

from __future__ import annotations

from .background import (BACKGROUND_DEFAULTS, BACKGROUND_MODELS, ContractedBackground, DirectionalBackground,
                         GroundBackground, background_field)
from .base import MLP, FieldOutputs, field_frame, get_density_activation
from .contraction import contract
from .image import NeuralField2D
from .nerf import NeRFField
from .voxel import VoxelField, resolution3

__all__ = ["MLP", "NeuralField2D", "FieldOutputs", "NeRFField", "VoxelField", "DirectionalBackground", "GroundBackground",
           "ContractedBackground", "contract", "get_density_activation", "field_frame", "BACKGROUND_MODELS", "BACKGROUND_DEFAULTS",
           "background_field", "resolution3"]
