r"""Volume rendering: quadrature weights from densities, and renderers that reuse them.

For samples ``i = 1..S`` on a ray with densities :math:`\sigma_i` and interval lengths
:math:`\delta_i`, the optical depth of each interval is :math:`\tau_i = \sigma_i \delta_i` and

.. math::

    w_i = T_i \, (1 - e^{-\tau_i}), \qquad T_i = \exp\Big(-\sum_{j<i} \tau_j\Big).

:func:`volume_weights` computes :math:`T_i` from an *exclusive cumulative sum* in the exponent,
never as a cumulative product of :math:`e^{-\tau_j}` (a product of many factors underflows to 0
and its gradient divides by them), and :math:`1 - e^{-\tau}` with ``expm1`` (exact for tiny
:math:`\tau`). Densities ``0..1e10`` and interval lengths ``0..1e10`` give finite weights and
gradients; bfloat16/float16 inputs are promoted to float32 for the sums. Weights are computed once
per ray batch and shared by every renderer: colour :math:`\sum_i w_i c_i + (1 - \sum_i w_i) c_{bg}`,
expected depth :math:`\sum_i w_i t_i`, opacity :math:`\sum_i w_i`.
"""

from __future__ import annotations

import math
from typing import Iterable, Optional, Union

import torch
from torch import nn

from . import kernels_termination as _termination
from ._checks import check_tensor

__all__ = [
    "volume_weights",
    "transmittance_mask",
    "weights_and_termination",
    "accumulate",
    "over_background",
    "pack_offsets",
    "render_rgb",
    "render_depth",
    "render_opacity",
    "VolumeRenderer",
    "RENDER_OUTPUTS",
]

RENDER_OUTPUTS = ("rgb", "depth", "opacity", "weights")


def _compute_dtype(dtype: torch.dtype) -> torch.dtype:
    return torch.float64 if dtype == torch.float64 else torch.float32


def pack_offsets(ray_indices: torch.Tensor, num_rays: int) -> tuple[torch.Tensor, int]:
    """Each packed sample's position along its ray, and the most samples any ray has.

    Packed samples are a flat ``(M,)`` list with ``ray_indices`` ``(M,)`` saying which ray each
    belongs to; a ray's samples are contiguous and ordered front to back (what
    ``mask.nonzero()`` of an ``(N, S)`` mask gives).

    Returns:
        ``(slot (M,), K)`` with ``slot[m]`` the index of sample ``m`` among its ray's samples.

    Example:
        >>> pack_offsets(torch.tensor([0, 0, 2, 2, 2]), 3)
        (tensor([0, 1, 0, 1, 2]), 3)
    """
    counts = torch.bincount(ray_indices, minlength=num_rays)
    starts = torch.cumsum(counts, 0) - counts
    slot = torch.arange(ray_indices.numel(), device=ray_indices.device) - starts.index_select(0, ray_indices)
    return slot, (int(counts.max()) if ray_indices.numel() else 0)


def _optical_depth(sigmas, deltas):
    """``tau = sigma * delta`` in the compute dtype, with NaN/inf/negative inputs made harmless."""
    dtype = _compute_dtype(torch.promote_types(sigmas.dtype, deltas.dtype))
    # sigma = inf (e.g. a float16 overflow upstream) becomes a huge finite density, and tau is capped,
    # so a zero-length interval gives 0 (not inf * 0 = NaN) and gradients stay finite
    sig = torch.nan_to_num(sigmas.to(dtype).clamp_min(0.0), nan=0.0, posinf=_termination.TAU_MAX)
    return (sig * deltas.to(dtype).clamp_min(0.0)).clamp(max=_termination.TAU_MAX)


def _exclusive_cumsum(tau, ray_indices=None, num_rays=None):
    """``sum_{j<i} tau_j`` along each ray, for ``(..., S)`` or packed ``(M,)`` samples (no subtraction)."""
    if ray_indices is None:
        return torch.cat([torch.zeros_like(tau[..., :1]), torch.cumsum(tau[..., :-1], dim=-1)], dim=-1)
    slot, K = pack_offsets(ray_indices, num_rays)
    # rows of K + 1 with a leading zero: the inclusive cumsum at a sample's slot is the sum in front of it
    at = ray_indices * (K + 1) + slot  # flat indices: 1-D gathers and scatters are the fast ones
    padded = tau.new_zeros(num_rays * (K + 1)).index_put((at + 1,), tau)
    return torch.cumsum(padded.view(num_rays, K + 1), dim=-1).view(-1).index_select(0, at)


def _weights(tau, excl):
    """``w_i = T_i (1 - e^{-tau_i})`` with ``T_i = e^{-excl_i}``; ``expm1`` is exact for tiny ``tau``."""
    return torch.exp(-excl) * -torch.expm1(-tau)


def _still_visible(excl, eps: float):
    """The samples in front of which the transmittance ``e^{-excl}`` is still at least ``eps``."""
    return excl <= -math.log(eps)


def _check_samples(sigmas, deltas, ray_indices, num_rays):
    check_tensor("sigmas", sigmas)
    check_tensor("deltas", deltas)
    if sigmas.shape != deltas.shape:
        raise ValueError(f"sigmas and deltas must have the same shape (..., S), got {tuple(sigmas.shape)} and {tuple(deltas.shape)}")
    if ray_indices is not None:
        check_tensor("ray_indices", ray_indices)
        if sigmas.ndim != 1 or ray_indices.shape != sigmas.shape:
            raise ValueError(f"packed samples need sigmas, deltas and ray_indices of one shape (M,), got "
                             f"{tuple(sigmas.shape)} and {tuple(ray_indices.shape)}")
        if num_rays is None:
            raise ValueError("packed samples need num_rays")


def volume_weights(sigmas: torch.Tensor, deltas: torch.Tensor, ray_indices: Optional[torch.Tensor] = None,
                   num_rays: Optional[int] = None) -> torch.Tensor:
    r"""Volume-rendering weights :math:`w_i = T_i (1 - e^{-\sigma_i \delta_i})`.

    The one kernel for both sample layouts: batched ``(..., S)`` samples, or packed ``(M,)`` samples
    with ``ray_indices`` (a ray's samples contiguous, front to back; see :func:`pack_offsets`).

    Args:
        sigmas: ``(..., S)`` or ``(M,)`` densities (negative values are treated as 0).
        deltas: the same shape: interval lengths (``>= 0``).
        ray_indices: ``(M,)`` long, for packed samples (``None``: batched).
        num_rays: ``N``, the number of rays, for packed samples.

    Returns:
        weights of the input's shape in float32 (float64 for float64 input); each ray's weights
        are non-negative and sum to at most 1 (up to rounding).

    Example:
        >>> w = volume_weights(torch.tensor([[0.0, 1e10, 5.0]]), torch.tensor([[1.0, 1.0, 1.0]]))
        >>> w   # nothing in empty space, everything at the first opaque sample, nothing behind it
        tensor([[0., 1., 0.]])
        >>> volume_weights(torch.tensor([0.0, 1e10, 1e10]), torch.ones(3), torch.tensor([0, 0, 1]), 2)   # packed: rays 0, 0, 1
        tensor([0., 1., 1.])
        >>> volume_weights(torch.zeros(3, 0), torch.zeros(3, 0)).shape   # rays with no samples
        torch.Size([3, 0])
    """
    _check_samples(sigmas, deltas, ray_indices, num_rays)
    tau = _optical_depth(sigmas, deltas)
    return _weights(tau, _exclusive_cumsum(tau, ray_indices, num_rays))


def transmittance_mask(sigmas: torch.Tensor, deltas: torch.Tensor, eps: float, ray_indices: Optional[torch.Tensor] = None,
                       num_rays: Optional[int] = None) -> torch.Tensor:
    r"""Early ray termination: which samples still see a transmittance :math:`T_i \ge` ``eps``.

    A dropped sample's weight is at most :math:`T_i <` ``eps``, so dropping every sample behind
    the first one that fails changes a ray's colour by less than ``eps``. Computed without
    gradient; same layouts as :func:`volume_weights`.

    Returns:
        a bool tensor of the input's shape (``True``: keep).

    Example:
        >>> transmittance_mask(torch.tensor([[1.0, 1e10, 1.0, 1.0]]), torch.ones(1, 4), 1e-4)
        tensor([[ True,  True, False, False]])
    """
    if not 0.0 < eps < 1.0:
        raise ValueError(f"eps must lie in (0, 1), got {eps}")
    _check_samples(sigmas, deltas, ray_indices, num_rays)
    with torch.no_grad():
        return _still_visible(_exclusive_cumsum(_optical_depth(sigmas.detach(), deltas.detach()), ray_indices, num_rays), eps)


def weights_and_termination(sigmas: torch.Tensor, deltas: torch.Tensor, eps: float,
                            ray_indices: Optional[torch.Tensor] = None, num_rays: Optional[int] = None,
                            fused: bool = True):
    r""":func:`volume_weights` and :func:`transmittance_mask` from one exclusive cumulative sum.

    Returns ``(weights, keep)``. The kept samples are a prefix of each ray's (the optical depth in
    front of a sample never decreases along the ray), so their weights are exactly what
    :func:`volume_weights` gives for the kept samples alone: a renderer may evaluate colour for
    those only and select their weights from ``weights``.

    Packed samples go through the fused C++ kernel (:mod:`toolkit.kernels_termination`: one pass a
    ray, the same mask, the weights and gradients to float rounding) where it runs (contiguous CPU
    tensors, no gradient to ``deltas``, ``TOOLKIT_FUSED_KERNELS`` not 0) unless ``fused=False``;
    the PyTorch code below otherwise.

    Example:
        >>> w, keep = weights_and_termination(torch.tensor([[1.0, 1e10, 1.0, 1.0]]), torch.ones(1, 4), 1e-4)
        >>> keep.tolist(), [round(float(x), 4) for x in w[0]]
        ([[True, True, False, False]], [0.6321, 0.3679, 0.0, 0.0])
    """
    if not 0.0 < eps < 1.0:
        raise ValueError(f"eps must lie in (0, 1), got {eps}")
    _check_samples(sigmas, deltas, ray_indices, num_rays)
    if fused and ray_indices is not None:
        out = _termination.weights_and_termination(sigmas, deltas, eps, ray_indices)
        if out is not None:
            return out
    tau = _optical_depth(sigmas, deltas)
    excl = _exclusive_cumsum(tau, ray_indices, num_rays)
    return _weights(tau, excl), _still_visible(excl.detach(), eps)


def accumulate(weights: torch.Tensor, values: Optional[torch.Tensor] = None, ray_indices: Optional[torch.Tensor] = None,
               num_rays: Optional[int] = None) -> torch.Tensor:
    """Sum ``w_i * v_i`` over each ray's samples: ``(..., S)`` -> ``(..., C)``, or packed ``(M,)`` -> ``(N, C)``.

    Args:
        weights: ``(..., S)`` or ``(M,)``.
        values: ``(..., S, C)`` or ``(M, C)``; ``None`` sums the weights alone (``C = 1``: opacity).

    Example:
        >>> accumulate(torch.tensor([[0.25, 0.5]]))
        tensor([[0.7500]])
        >>> accumulate(torch.tensor([0.25, 0.5, 1.0]), torch.ones(3, 2), torch.tensor([0, 0, 2]), 3)
        tensor([[0.7500, 0.7500],
                [0.0000, 0.0000],
                [1.0000, 1.0000]])
    """
    src = weights[..., None] if values is None else weights[..., None] * values.to(weights.dtype)
    if ray_indices is None:
        return src.sum(dim=-2)
    if num_rays is None:
        raise ValueError("packed samples need num_rays")
    return src.new_zeros(num_rays, src.shape[-1]).index_add(0, ray_indices, src)


def render_opacity(weights: torch.Tensor, ray_indices: Optional[torch.Tensor] = None, num_rays: Optional[int] = None) -> torch.Tensor:
    """Accumulated opacity ``sum_i w_i``: ``(..., S) -> (..., 1)`` (packed ``(M,)`` -> ``(N, 1)``).

    Example:
        >>> render_opacity(torch.tensor([[0.25, 0.5]]))
        tensor([[0.7500]])
    """
    return accumulate(weights, None, ray_indices, num_rays)


def over_background(rgb: torch.Tensor, opacity: torch.Tensor, background: Optional[torch.Tensor]) -> torch.Tensor:
    """A composited colour ``(..., C)`` (over black) blended over ``background`` by the remaining
    transmittance ``1 - opacity`` (``(..., 1)``); ``None``: black, ``rgb`` unchanged.

    Example:
        >>> over_background(torch.tensor([[0.5, 0.5, 0.0]]), torch.tensor([[0.5]]), torch.tensor([0.0, 0.0, 1.0]))
        tensor([[0.5000, 0.5000, 0.5000]])
    """
    if background is None:
        return rgb
    bg = torch.as_tensor(background, dtype=rgb.dtype, device=rgb.device)
    return rgb + (1.0 - opacity).clamp_min(0.0) * bg


def render_rgb(weights: torch.Tensor, rgbs: torch.Tensor, background: Optional[torch.Tensor] = None,
               ray_indices: Optional[torch.Tensor] = None, num_rays: Optional[int] = None) -> torch.Tensor:
    """Composited colour ``sum_i w_i c_i``, blended over ``background`` by the remaining transmittance.

    Args:
        weights: ``(..., S)`` (packed: ``(M,)`` with ``ray_indices``, ``num_rays``).
        rgbs: ``(..., S, C)`` per-sample colours (packed: ``(M, C)``).
        background: ``None`` (black, nothing added), a ``(C,)`` colour, or per-ray ``(..., C)``.

    Returns:
        ``(..., C)`` colours (packed: ``(N, C)``).

    Example:
        >>> w = torch.tensor([[0.5, 0.0]])
        >>> render_rgb(w, torch.ones(1, 2, 3), background=torch.tensor([0.0, 0.0, 1.0]))
        tensor([[0.5000, 0.5000, 1.0000]])
    """
    check_tensor("rgbs", rgbs)
    if rgbs.shape[:-1] != weights.shape:
        raise ValueError(f"rgbs must have shape (..., S, C) for weights (..., S), got {tuple(rgbs.shape)} and {tuple(weights.shape)}")
    rgb = accumulate(weights, rgbs, ray_indices, num_rays)
    if background is None:
        return rgb
    return over_background(rgb, render_opacity(weights, ray_indices, num_rays), background)


def render_depth(
    weights: torch.Tensor,
    t_mids: torch.Tensor,
    normalize: bool = False,
    acc_thresh: Optional[float] = None,
    fill: float = 0.0,
    ray_indices: Optional[torch.Tensor] = None,
    num_rays: Optional[int] = None,
) -> torch.Tensor:
    """Expected depth ``sum_i w_i t_i`` along each ray: ``(..., S) -> (..., 1)`` (packed ``(M,)`` -> ``(N, 1)``).

    Args:
        weights, t_mids: ``(..., S)`` weights and sample distances.
        normalize: divide by the opacity (the expected depth of the surface *given* a hit) instead
            of the seeds' unnormalised sum, which pulls half-transparent rays towards 0.
        acc_thresh: rays whose opacity is below it get ``fill`` instead (masks floaters and
            background; the seeds use 0.3).
        fill: the value of masked rays.

    Example:
        >>> w = torch.tensor([[0.0, 0.5, 0.0], [0.1, 0.0, 0.0]])
        >>> t = torch.tensor([[2.0, 3.0, 4.0], [2.0, 3.0, 4.0]])
        >>> render_depth(w, t).flatten().tolist(), render_depth(w, t, normalize=True, acc_thresh=0.3).flatten().tolist()
        ([1.5, 0.20000000298023224], [3.0, 0.0])
    """
    check_tensor("t_mids", t_mids)
    if t_mids.shape != weights.shape:
        raise ValueError(f"t_mids must have the shape of weights, got {tuple(t_mids.shape)} and {tuple(weights.shape)}")
    depth = accumulate(weights, t_mids[..., None], ray_indices, num_rays)
    acc = None
    if normalize or acc_thresh is not None:
        acc = render_opacity(weights, ray_indices, num_rays)
    if normalize:
        depth = depth / acc.clamp_min(1e-10)
    if acc_thresh is not None:
        depth = torch.where(acc >= acc_thresh, depth, torch.full_like(depth, fill))
    return depth


class VolumeRenderer(nn.Module):
    """Render the requested outputs of a ray batch from per-sample densities and colours.

    The weights are computed once and shared; each output is computed only if asked for
    (``outputs`` is any subset of ``"rgb"``, ``"depth"``, ``"opacity"``, ``"weights"``), so a depth-only
    or opacity-only render never touches colours, and ``rgbs`` may be ``None`` then.

    Args:
        background: default background colour ``(3,)`` (``None``: black, no blend).
        depth_normalize, acc_thresh: defaults for the depth output (see :func:`render_depth`).

    Call: ``renderer(sigmas (N, S), rgbs (N, S, 3) or None, samples, outputs=("rgb",), background=None)``
    returns a dict of ``(N, 3)`` / ``(N, 1)`` / ``(N, S)`` tensors. :meth:`render` is the same from
    precomputed weights, for batched or packed samples (every model's outputs go through it, so the
    depth options apply on every path).

    Example:
        >>> from toolkit.rays import RayBundle
        >>> from toolkit.samplers import StratifiedSampler
        >>> rays = RayBundle.from_tensors(torch.zeros(2, 3), torch.tensor([[0.0, 0, 1]]).expand(2, 3), 2.0, 6.0)
        >>> samples = StratifiedSampler(8, jitter=False)(rays)
        >>> out = VolumeRenderer()(torch.full((2, 8), 1e10), None, samples, outputs=("depth", "opacity"))
        >>> sorted(out), out["depth"].flatten().tolist(), out["opacity"].flatten().tolist()
        (['depth', 'opacity'], [2.25, 2.25], [1.0, 1.0])
    """

    def __init__(self, background: Optional[Iterable[float]] = None, depth_normalize: bool = False, acc_thresh: Optional[float] = None):
        super().__init__()
        self.background = None if background is None else torch.as_tensor(background, dtype=torch.float32)
        self.depth_normalize = depth_normalize
        self.acc_thresh = acc_thresh

    def render(
        self,
        weights: torch.Tensor,
        rgbs: Optional[torch.Tensor],
        t_mids: Optional[torch.Tensor],
        outputs: Iterable[str] = ("rgb",),
        background: Union[None, torch.Tensor] = None,
        ray_indices: Optional[torch.Tensor] = None,
        num_rays: Optional[int] = None,
    ) -> dict:
        """The requested outputs from weights ``(N, S)`` (or packed ``(M,)`` with ``ray_indices``, ``num_rays``)."""
        outputs = tuple(outputs)
        unknown = set(outputs) - set(RENDER_OUTPUTS)
        if unknown:
            raise ValueError(f"unknown outputs {sorted(unknown)}; choose from {RENDER_OUTPUTS}")
        result = {}
        if "rgb" in outputs:
            if rgbs is None:
                raise ValueError("rgb output requested but rgbs is None")
            bg = background if background is not None else self.background
            result["rgb"] = render_rgb(weights, rgbs, bg, ray_indices, num_rays)
        if "depth" in outputs:
            result["depth"] = render_depth(weights, t_mids, self.depth_normalize, self.acc_thresh,
                                           ray_indices=ray_indices, num_rays=num_rays)
        if "opacity" in outputs:
            result["opacity"] = render_opacity(weights, ray_indices, num_rays)
        if "weights" in outputs:
            result["weights"] = weights
        return result

    def forward(
        self,
        sigmas: torch.Tensor,
        rgbs: Optional[torch.Tensor],
        samples,
        outputs: Iterable[str] = ("rgb",),
        background: Union[None, torch.Tensor] = None,
        weights: Optional[torch.Tensor] = None,
    ) -> dict:
        if weights is None:
            weights = volume_weights(sigmas, samples.deltas)
        return self.render(weights, rgbs, samples.t_mids, outputs, background)
