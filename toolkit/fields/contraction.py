"""mip-NeRF 360's contraction of unbounded space into a cube (:func:`contract`)."""

from __future__ import annotations

import torch

__all__ = ["contract"]


def contract(x: torch.Tensor) -> torch.Tensor:
    """mip-NeRF 360's contraction with the max norm: ``x`` if ``|x|_inf <= 1``, else ``(2 - 1/r) x / r``.

    Maps all of space into the cube ``[-2, 2]^3``: the unit cube stays as it is, and the space
    beyond it is squeezed so that distance ``r`` lands at ``2 - 1/r`` (infinity on the cube's
    surface). The max norm (MERF, Zip-NeRF) makes the contracted space a cube a dense grid fills.

    Example:
        >>> contract(torch.tensor([[0.5, -0.5, 0.0], [2.0, 0.0, 0.0], [0.0, -1e6, 1e6]]))
        tensor([[ 0.5000, -0.5000,  0.0000],
                [ 1.5000,  0.0000,  0.0000],
                [ 0.0000, -2.0000,  2.0000]])
    """
    r = x.abs().amax(dim=-1, keepdim=True)
    return torch.where(r <= 1, x, (2 - 1 / r.clamp_min(1.0)) * x / r.clamp_min(1e-12))
