"""NeRF's radiance field: a positional encoding and an MLP from position (and view direction) to density and colour."""

from __future__ import annotations

import math
from typing import Optional, Sequence

import torch
from torch import nn
from torch.nn import functional as F

from .._checks import check_last_dims
from ..encodings import SinusoidalEncoding
from .base import MLP, FieldOutputs, get_density_activation

__all__ = ["NeRFField"]


class NeRFField(nn.Module):
    """NeRF's radiance MLP: position (and view direction) to density and colour.

    ``PE_L(x)`` -> ``depth`` layers of ``width`` (input re-injected at ``skips``) -> density head
    (ReLU or softplus) and a feature vector; colour = ``sigmoid`` of a ``width/2`` layer on the
    feature, concatenated with ``PE_Ldir(d)`` when ``view_dependent``. With ``view_dependent=False``
    the direction is ignored and never encoded.

    Args:
        position_frequencies: ``L`` for positions (10).
        direction_frequencies: ``L`` for directions (4).
        width, depth, skips: the trunk (256, 8, ``(4,)``).
        density_activation: ``"relu"`` or ``"softplus"``.
        view_dependent: condition colour on the view direction.
        center, scale: the network's own frame: it encodes ``(x - center) * scale`` and returns
            ``scale`` times its density, so that density stays per world unit (the defaults: world
            units). A scene of any size then looks to the network like one of the size it was tuned
            on: the same field in a world ``k`` times larger, with ``scale / k``, renders the same
            colours and ``k`` times the depth (:func:`field_frame` gives the frame of a scene box).

    Shapes: ``positions (..., 3)``, ``directions (..., 3)`` (unit) ->
    :class:`FieldOutputs` with ``density (...)`` and ``rgb (..., 3)``.

    Example:
        >>> field = NeRFField(width=32, depth=4, skips=(2,))
        >>> out = field(torch.rand(4, 16, 3), torch.nn.functional.normalize(torch.rand(4, 16, 3), dim=-1))
        >>> out.density.shape, out.rgb.shape, field.density(torch.rand(5, 3)).shape
        (torch.Size([4, 16]), torch.Size([4, 16, 3]), torch.Size([5]))
    """

    def __init__(
        self,
        position_frequencies: int = 10,
        direction_frequencies: int = 4,
        width: int = 256,
        depth: int = 8,
        skips: Sequence[int] = (4,),
        density_activation: str = "relu",
        view_dependent: bool = True,
        center: Sequence[float] = (0.0, 0.0, 0.0),
        scale: float = 1.0,
    ):
        super().__init__()
        center = tuple(float(c) for c in center)
        if len(center) != 3 or not all(math.isfinite(c) for c in center):
            raise ValueError(f"center must be three finite numbers, got {center!r}")
        if not (math.isfinite(float(scale)) and float(scale) > 0):
            raise ValueError(f"scale must be a finite number > 0, got {scale!r}")
        # plain numbers, not buffers: the frame comes from the config, and older checkpoints load as they are
        self.center, self.scale = center, float(scale)
        self.position_encoding = SinusoidalEncoding(3, position_frequencies)
        self.trunk = MLP(self.position_encoding.out_dim, width, depth, skips=skips)
        self.density_head = nn.Linear(width, 1)
        # a small positive bias keeps a ReLU density alive at initialisation (a dead ReLU has no gradient)
        nn.init.constant_(self.density_head.bias, 0.1)
        self._density_act = get_density_activation(density_activation)
        self.view_dependent = view_dependent
        half = max(width // 2, 1)
        if view_dependent:
            self.direction_encoding = SinusoidalEncoding(3, direction_frequencies)
            self.feature = nn.Linear(width, width)
            self.color_hidden = nn.Linear(width + self.direction_encoding.out_dim, half)
        else:
            self.direction_encoding = None
            self.feature = None
            self.color_hidden = nn.Linear(width, half)
        self.color_out = nn.Linear(half, 3)

    def _trunk(self, positions: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        check_last_dims("positions", positions, (3,))
        if self.center != (0.0, 0.0, 0.0) or self.scale != 1.0:
            positions = (positions - positions.new_tensor(self.center)) * self.scale
        h = self.trunk(self.position_encoding(positions))
        sigma = self._density_act(self.density_head(h))[..., 0]
        return h, sigma * self.scale if self.scale != 1.0 else sigma

    def density(self, positions: torch.Tensor) -> torch.Tensor:
        """Density ``(...)`` at ``positions`` ``(..., 3)``; the colour branch is not run."""
        return self._trunk(positions)[1]

    def forward(self, positions: torch.Tensor, directions: Optional[torch.Tensor] = None) -> FieldOutputs:
        h, sigma = self._trunk(positions)
        if self.view_dependent:
            if directions is None:
                raise ValueError("directions are required by a view-dependent field")
            check_last_dims("directions", directions, (3,))
            directions = directions.expand(*positions.shape[:-1], 3)
            c = torch.cat([self.feature(h), self.direction_encoding(directions)], dim=-1)
        else:
            c = h
        rgb = torch.sigmoid(self.color_out(F.relu(self.color_hidden(c))))
        return FieldOutputs(sigma, rgb)
