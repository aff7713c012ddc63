"""The 2D neural field: pixel coordinates to colour (CS180's image fit).

The 2D field and the NeRF share the encoding and the MLP: the 2D case is the same kind of network
with a 2D input and no renderer.
"""

from __future__ import annotations

from typing import Optional

import torch
from torch import nn

from .._checks import check_last_dims
from ..encodings import SinusoidalEncoding
from .base import MLP

__all__ = ["NeuralField2D"]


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
