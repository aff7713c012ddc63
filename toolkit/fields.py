"""Coordinate networks: the shared :class:`MLP`, the 2D :class:`NeuralField2D` and :class:`NeRFField`.

The 2D field and the NeRF share the encoding and the MLP: the 2D case is the same kind of network
with a 2D input and no renderer. A radiance field answers ``field(positions, directions)`` with a
:class:`FieldOutputs` (density and colour per point) and ``field.density(positions)`` with the
density alone (what occupancy grids and the coarse-only passes need: no colour head is run).
"""

from __future__ import annotations

from typing import NamedTuple, Optional, Sequence

import torch
from torch import nn
from torch.nn import functional as F

from ._checks import check_last_dims, check_positive_int
from .encodings import SinusoidalEncoding

__all__ = ["MLP", "NeuralField2D", "FieldOutputs", "NeRFField", "get_density_activation"]


class MLP(nn.Module):
    """``depth`` hidden ``Linear + ReLU`` layers of ``width``, with optional input skips and output layer.

    Args:
        in_dim: input channels.
        width: hidden channels.
        depth: number of hidden layers (``>= 1``).
        out_dim: if given, a final ``Linear(width, out_dim)`` (no activation).
        skips: hidden-layer indices whose input is ``cat([h, x])`` (NeRF: ``(4,)``).

    Shapes: ``(..., in_dim) -> (..., out_dim or width)``.

    Example:
        >>> mlp = MLP(63, 256, 8, skips=(4,))
        >>> mlp(torch.rand(10, 63)).shape, mlp.layers[4].in_features
        (torch.Size([10, 256]), 319)
    """

    def __init__(self, in_dim: int, width: int, depth: int, out_dim: Optional[int] = None, skips: Sequence[int] = ()):
        super().__init__()
        check_positive_int("in_dim", in_dim)
        check_positive_int("width", width)
        check_positive_int("depth", depth)
        self.skips = tuple(skips)
        for s in self.skips:
            if not 0 < s < depth:
                raise ValueError(f"skip layer {s} must lie in 1..{depth - 1}")
        self.layers = nn.ModuleList(
            nn.Linear((in_dim if i == 0 else width) + (in_dim if i in self.skips else 0), width) for i in range(depth)
        )
        self.out = nn.Linear(width, out_dim) if out_dim is not None else None
        self.out_dim = out_dim if out_dim is not None else width

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        h = x
        for i, layer in enumerate(self.layers):
            if i in self.skips:
                h = torch.cat([h, x], dim=-1)
            h = F.relu(layer(h))
        return self.out(h) if self.out is not None else h


class NeuralField2D(nn.Module):
    """A 2D neural field: pixel coordinates in ``[0, 1]^2`` to RGB in ``[0, 1]``.

    ``sigmoid(MLP(encoding(uv)))`` with ``num_layers`` linear layers in all (CS180: PE with L=10,
    width 256, 4 layers). Pass ``encoding=`` any module with an ``out_dim`` (e.g. a grid encoding)
    to replace the sinusoidal one.

    Args:
        num_frequencies: ``L`` of the default sinusoidal encoding.
        width: hidden width.
        num_layers: linear layers including the output layer (``>= 2``).
        encoding: optional encoding module ``(..., 2) -> (..., out_dim)``.

    Shapes: ``(..., 2) -> (..., 3)``.

    Example:
        >>> field = NeuralField2D(num_frequencies=10, width=64)
        >>> field.encoding.out_dim, field(torch.rand(7, 2)).shape
        (42, torch.Size([7, 3]))
    """

    def __init__(self, num_frequencies: int = 10, width: int = 256, num_layers: int = 4, encoding: Optional[nn.Module] = None, out_dim: int = 3):
        super().__init__()
        if num_layers < 2:
            raise ValueError(f"num_layers must be >= 2, got {num_layers}")
        self.encoding = encoding if encoding is not None else SinusoidalEncoding(2, num_frequencies)
        self.mlp = MLP(self.encoding.out_dim, width, num_layers - 1, out_dim=out_dim)

    def forward(self, uv: torch.Tensor) -> torch.Tensor:
        check_last_dims("uv", uv, (2,))
        return torch.sigmoid(self.mlp(self.encoding(uv)))


class FieldOutputs(NamedTuple):
    """What a radiance field returns per point: ``density`` ``(...)`` and ``rgb`` ``(..., 3)``.

    Example:
        >>> out = FieldOutputs(torch.zeros(4, 8), torch.zeros(4, 8, 3))
        >>> out.density.shape, out.rgb.shape
        (torch.Size([4, 8]), torch.Size([4, 8, 3]))
    """

    density: torch.Tensor
    rgb: torch.Tensor


def get_density_activation(name: str):
    """The density nonlinearity by name: ``"relu"`` or ``"softplus"`` (both non-negative).

    Example:
        >>> get_density_activation("relu")(torch.tensor([-1.0, 2.0]))
        tensor([0., 2.])
    """
    if name == "relu":
        return F.relu
    if name == "softplus":
        return F.softplus
    raise ValueError(f"density activation must be 'relu' or 'softplus', got {name!r}")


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
    ):
        super().__init__()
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
        h = self.trunk(self.position_encoding(positions))
        return h, self._density_act(self.density_head(h))[..., 0]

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
