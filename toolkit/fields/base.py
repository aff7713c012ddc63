"""The pieces every field is built from: the shared :class:`MLP`, :class:`FieldOutputs`, the density
activation and the network frame of a scene box (:func:`field_frame`).

A radiance field answers ``field(positions, directions)`` with a :class:`FieldOutputs` (density and
colour per point) and ``field.density(positions)`` with the density alone (what occupancy grids and
the coarse-only passes need: no colour head is run).
"""

from __future__ import annotations

import math
from typing import NamedTuple, Optional, Sequence

import torch
from torch import nn
from torch.nn import functional as F

from .._checks import check_aabb, check_positive_int

__all__ = ["MLP", "FieldOutputs", "get_density_activation", "field_frame"]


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


def field_frame(aabb, extent: Optional[float]) -> tuple[tuple[float, float, float], float]:
    """The ``(center, scale)`` of a network frame in which the scene box ``aabb`` spans ``extent``.

    The box's centre goes to the origin and its largest half-width to ``extent``: an MLP's
    positional encoding and density then see every scene at the size the network was tuned on.
    ``extent=None`` keeps world units.

    Example:
        >>> field_frame([-1.5, -1.5, -1.5, 1.5, 1.5, 1.5], 1.5)   # Lego's box: world units
        ((0.0, 0.0, 0.0), 1.0)
        >>> field_frame([0.0, 0.0, 0.0, 0.5, 0.25, 0.125], 1.5)   # a capture in metres
        ((0.25, 0.125, 0.0625), 6.0)
    """
    if extent is None:
        return (0.0, 0.0, 0.0), 1.0
    extent = float(extent)
    if not (math.isfinite(extent) and extent > 0):
        raise ValueError(f"field_extent must be a number > 0 or null, got {extent!r}")
    check_aabb(aabb)
    box = [float(v) for v in torch.as_tensor(aabb, dtype=torch.float64).flatten()]
    center = tuple((lo + hi) / 2 for lo, hi in zip(box[:3], box[3:]))
    half = max(hi - lo for lo, hi in zip(box[:3], box[3:])) / 2
    return center, extent / half
