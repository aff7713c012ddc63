"""The fused CPU kernel for packed volume weights and early termination.

Part of the one extension of :mod:`toolkit.kernels` (same build, cache, lock and switch); this
module is its Python wiring, ``toolkit/_termination_source.py`` its C++ source.

:func:`weights_and_termination` computes what :func:`toolkit.rendering.weights_and_termination`
returns for packed samples: the weights ``w_i = T_i (1 - e^{-tau_i})`` and the mask of the samples
in front of which the transmittance is still at least ``eps``, in one pass over each ray's samples
(no padded ``(N, K + 1)`` table, no slot indices). Its backward, the gradient to the densities, is
one pass per ray from back to front. The optical depth in front of a sample is summed as
``torch.cumsum`` sums it (in order, in double), so the mask is the reference's exactly; the
weights and the gradient agree to float rounding (the exponentials are the C library's).

:func:`toolkit.rendering.weights_and_termination` calls it for packed samples (what
:class:`toolkit.models.voxel.VoxelModel` renders with) where the fused path is on, the tensors are
contiguous CPU tensors of one float dtype and the intervals need no gradient (pose refinement
takes the reference).

Example:
    >>> import toolkit.kernels_termination as KT
    >>> out = KT.weights_and_termination(torch.tensor([1.0, 1e10, 1.0]), torch.ones(3), 1e-4, torch.tensor([0, 0, 0]))
    >>> out is None or ([round(float(x), 4) for x in out[0]], out[1].tolist()) == ([0.6321, 0.3679, 0.0], [True, True, False])
    True
"""

from __future__ import annotations

import math
from typing import Optional

import torch

from . import kernels as _kernels
from . import kernels_sampling as _sampling

__all__ = ["FUSED", "TAU_MAX", "weights_and_termination", "can_terminate"]

#: the cap on a sample's optical depth, here and in toolkit.rendering (which imports it from this
#: module, the leaf of the two): exp(-1e30) == 0 in every dtype, and it is finite in float32
TAU_MAX = 1e30

#: False turns this kernel off while the other fused kernels stay on (for measuring)
FUSED = True


def can_terminate(sigma: torch.Tensor, delta: torch.Tensor, ray_idx: torch.Tensor) -> bool:
    """Whether :func:`weights_and_termination` runs on these samples: the fused path on (:data:`FUSED`
    and :func:`toolkit.kernels_sampling.enabled`), contiguous
    1-D CPU tensors, ``sigma`` and ``delta`` of one float dtype (float32/float64), int64 ray indices,
    no gradient to ``delta`` needed, and the extension loads. A gradient to ``sigma`` is fine."""
    ok = (FUSED and _sampling.enabled() and sigma.dtype in (torch.float32, torch.float64) and delta.dtype == sigma.dtype
          and ray_idx.dtype == torch.int64 and sigma.ndim == 1 and delta.shape == sigma.shape == ray_idx.shape
          and all(t.device.type == "cpu" and t.is_contiguous() for t in (sigma, delta, ray_idx)))
    return ok and not (torch.is_grad_enabled() and delta.requires_grad) and _kernels.available()


class _Termination(torch.autograd.Function):
    @staticmethod
    def forward(ctx, sigma, delta, ray_idx, thresh):
        w, excl, keep = _kernels._ext.termination(sigma, delta, ray_idx, thresh, TAU_MAX, True)
        ctx.save_for_backward(sigma, delta, ray_idx, w, excl)
        ctx.mark_non_differentiable(keep)
        return w, keep

    @staticmethod
    def backward(ctx, grad_w, _grad_keep):
        sigma, delta, ray_idx, w, excl = ctx.saved_tensors
        grad = _kernels._ext.termination_backward(grad_w.contiguous(), sigma, delta, ray_idx, w, excl, TAU_MAX)
        return grad, None, None, None


def weights_and_termination(sigma: torch.Tensor, delta: torch.Tensor, eps: float,
                            ray_idx: torch.Tensor) -> Optional[tuple[torch.Tensor, torch.Tensor]]:
    """``(weights, keep)`` of packed samples by the fused kernel, or ``None`` where it does not run
    (:func:`can_terminate`): the caller runs :func:`toolkit.rendering.weights_and_termination` then.

    Args:
        sigma, delta: ``(M,)`` densities and interval lengths; a ray's samples contiguous, front to back.
        eps: the transmittance below which the samples behind are dropped, in ``(0, 1)``.
        ray_idx: ``(M,)`` int64, each sample's ray.
    """
    if not 0.0 < eps < 1.0:
        raise ValueError(f"eps must lie in (0, 1), got {eps}")
    if not can_terminate(sigma, delta, ray_idx):
        return None
    thresh = -math.log(eps)
    if torch.is_grad_enabled() and sigma.requires_grad:
        return _Termination.apply(sigma, delta, ray_idx, thresh)
    w, _, keep = _kernels._ext.termination(sigma, delta, ray_idx, thresh, TAU_MAX, False)
    return w, keep
