"""Input encodings for coordinate networks.

:class:`SinusoidalEncoding` is NeRF's positional encoding
``PE(x) = [x, sin(2^0 pi x), cos(2^0 pi x), ..., sin(2^(L-1) pi x), cos(2^(L-1) pi x)]``, applied to
every coordinate; its output has ``d + 2 d L`` channels (L=10 on 2D: 42; on 3D: 63; L=4 on 3D
directions: 27). Grid encodings for the fast field live in :mod:`toolkit.grid_encodings`.
"""

from __future__ import annotations

import math

import torch
from torch import nn

from ._checks import check_last_dims, check_nonnegative_int, check_positive_int

__all__ = ["SinusoidalEncoding"]


class SinusoidalEncoding(nn.Module):
    """Sinusoidal positional encoding of ``in_dim``-dimensional coordinates with ``L`` octaves.

    Args:
        in_dim: ``d``, the number of coordinates.
        num_frequencies: ``L >= 0`` (0 keeps only the identity term).
        include_input: keep ``x`` itself as the first ``d`` channels.

    Shapes: ``(..., d) -> (..., out_dim)`` with ``out_dim = d + 2 d L`` (``2 d L`` without the input).
    Channels are ordered ``[x, sin(f_0 x), cos(f_0 x), sin(f_1 x), ...]`` with ``f_k = 2^k pi``.

    Example:
        >>> pe = SinusoidalEncoding(2, 10)
        >>> pe.out_dim, pe(torch.rand(5, 2)).shape
        (42, torch.Size([5, 42]))
        >>> SinusoidalEncoding(3, 10).out_dim, SinusoidalEncoding(3, 4).out_dim
        (63, 27)
        >>> SinusoidalEncoding(1, 1)(torch.tensor([[0.25]]))
        tensor([[0.2500, 0.7071, 0.7071]])
    """

    def __init__(self, in_dim: int, num_frequencies: int, include_input: bool = True):
        super().__init__()
        self.in_dim = check_positive_int("in_dim", in_dim)
        if isinstance(num_frequencies, int) and not isinstance(num_frequencies, bool) and num_frequencies < 0:
            raise ValueError(f"num_frequencies (L) must be >= 0, got {num_frequencies}")
        self.num_frequencies = check_nonnegative_int("num_frequencies", num_frequencies)
        self.include_input = include_input
        # float64 so that a float64 input gets exact frequencies (cast to the input's dtype on use)
        freqs = (2.0 ** torch.arange(num_frequencies, dtype=torch.float64)) * math.pi
        self.register_buffer("freqs", freqs, persistent=False)

    @property
    def out_dim(self) -> int:
        return self.in_dim * (int(self.include_input) + 2 * self.num_frequencies)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        check_last_dims("x", x, (self.in_dim,))
        parts = [x] if self.include_input else []
        if self.num_frequencies:
            xf = x[..., None, :] * self.freqs.to(x.dtype)[:, None]  # (..., L, d)
            sc = torch.stack([torch.sin(xf), torch.cos(xf)], dim=-2)  # (..., L, 2, d)
            parts.append(sc.flatten(-3))
        return torch.cat(parts, dim=-1) if len(parts) > 1 else parts[0]

    def extra_repr(self) -> str:
        return f"in_dim={self.in_dim}, L={self.num_frequencies}, out_dim={self.out_dim}"
