"""Where to evaluate the field along each ray: stratified and hierarchical (PDF) samplers.

Samples are contiguous intervals ``[t_start, t_end]`` covering (part of) each ray's ``[near, far]``;
the field is evaluated at the interval midpoints and the interval length is the ``delta`` of the
volume-rendering quadrature (:mod:`toolkit.rendering`). A :class:`RaySamples` may carry a boolean
``mask`` of the samples worth evaluating; fields are run only on those (empty-space skipping).
"""

from __future__ import annotations

from dataclasses import dataclass, replace
from typing import Optional

import torch
from torch import nn

from ._checks import check_nonnegative_int, check_positive_int, check_tensor
from .rays import RayBundle

__all__ = ["RaySamples", "StratifiedSampler", "PDFSampler", "sample_pdf"]


@dataclass
class RaySamples:
    """Samples along a flat batch of ``N`` rays, ``S`` per ray.

    Attributes:
        origins: ``(N, 3)`` ray origins.
        directions: ``(N, 3)`` unit ray directions.
        t_starts, t_ends: ``(N, S)`` interval bounds along each ray (sorted, contiguous).
        mask: optional ``(N, S)`` bool, the samples a field must evaluate (``None``: all).
        ray_near: optional ``(N, 1)`` start of the sampled segment; it gives rays with no samples
            (``S == 0``) their one edge, so ``edges`` is ``(N, S + 1)`` in every case.

    Derived (never stored): ``positions`` ``(N, S, 3)`` at the interval midpoints, ``t_mids`` and
    ``deltas`` ``(N, S)``, and ``edges`` ``(N, S + 1)``.

    Example:
        >>> rays = RayBundle.from_tensors(torch.zeros(2, 3), torch.tensor([[0.0, 0, 1]]).expand(2, 3), 2.0, 6.0)
        >>> s = StratifiedSampler(4, jitter=False)(rays)
        >>> s.positions.shape, s.deltas[0].tolist(), s.t_mids[0].tolist()
        (torch.Size([2, 4, 3]), [1.0, 1.0, 1.0, 1.0], [2.5, 3.5, 4.5, 5.5])
    """

    origins: torch.Tensor
    directions: torch.Tensor
    t_starts: torch.Tensor
    t_ends: torch.Tensor
    mask: Optional[torch.Tensor] = None
    ray_near: Optional[torch.Tensor] = None

    @property
    def t_mids(self) -> torch.Tensor:
        return 0.5 * (self.t_starts + self.t_ends)

    @property
    def deltas(self) -> torch.Tensor:
        return self.t_ends - self.t_starts

    @property
    def edges(self) -> torch.Tensor:
        if self.num_samples == 0:
            return self.ray_near if self.ray_near is not None else self.t_starts.new_zeros(*self.t_starts.shape[:-1], 1)
        return torch.cat([self.t_starts, self.t_ends[..., -1:]], dim=-1)

    @property
    def positions(self) -> torch.Tensor:
        return self.origins[..., None, :] + self.directions[..., None, :] * self.t_mids[..., None]

    @property
    def num_samples(self) -> int:
        return self.t_starts.shape[-1]

    def with_mask(self, mask: Optional[torch.Tensor]) -> "RaySamples":
        """The same samples with a new evaluation mask (combined with any existing one)."""
        if mask is not None and self.mask is not None:
            mask = mask & self.mask
        return replace(self, mask=mask)

    @classmethod
    def from_edges(cls, rays: RayBundle, edges: torch.Tensor) -> "RaySamples":
        """Samples whose intervals are ``[edges[i], edges[i+1]]`` for ``edges`` ``(N, S + 1)``."""
        return cls(rays.origins, rays.directions, edges[..., :-1], edges[..., 1:])


def _check_flat_rays(rays: RayBundle) -> None:
    if not isinstance(rays, RayBundle):
        raise TypeError(f"rays must be a RayBundle, got {type(rays).__name__}")
    if rays.origins.ndim != 2:
        raise ValueError(f"samplers take a flat RayBundle of shape (N,), got {tuple(rays.shape)}; use rays.flatten()")


class StratifiedSampler(nn.Module):
    """``S`` samples per ray in ``[near, far]``: equal bins, each jittered while training.

    In eval mode (or with ``jitter=False``) the ``S`` intervals split ``[near, far]`` evenly. In
    training mode every bin edge moves uniformly at random within half a bin of its place (as in
    nerfstudio's uniform sampler), so the field sees continuous positions while the intervals stay
    contiguous and ordered.

    Args:
        num_samples: ``S`` (0 gives empty samples).
        jitter: jitter in training mode.

    Call: ``sampler(rays, generator=None, num_samples=None) -> RaySamples`` for a flat ``(N,)``
    bundle; ``num_samples`` takes another ``S`` for this call (a model that samples fewer while its
    occupancy grid warms up), the sampler's own otherwise.

    Example:
        >>> rays = RayBundle.from_tensors(torch.zeros(3, 3), torch.tensor([[1.0, 0, 0]]).expand(3, 3), 2.0, 6.0)
        >>> s = StratifiedSampler(64).train()(rays, generator=torch.Generator().manual_seed(0))
        >>> s.t_starts.shape, bool((s.deltas >= 0).all()), bool((s.t_starts >= 2).all() and (s.t_ends <= 6).all())
        (torch.Size([3, 64]), True, True)
    """

    def __init__(self, num_samples: int, jitter: bool = True):
        super().__init__()
        self.num_samples = check_nonnegative_int("num_samples", num_samples)
        self.jitter = jitter

    def forward(self, rays: RayBundle, generator: torch.Generator | None = None, num_samples: int | None = None) -> RaySamples:
        _check_flat_rays(rays)
        N = rays.origins.shape[0]
        S = self.num_samples if num_samples is None else check_nonnegative_int("num_samples", num_samples)
        dtype, dev = rays.origins.dtype, rays.origins.device
        if S == 0:
            empty = torch.zeros(N, 0, dtype=dtype, device=dev)
            return RaySamples(rays.origins, rays.directions, empty, empty.clone(), ray_near=rays.near)
        u = torch.linspace(0.0, 1.0, S + 1, dtype=dtype, device=dev).expand(N, S + 1)
        if self.training and self.jitter:
            mids = 0.5 * (u[:, 1:] + u[:, :-1])
            upper = torch.cat([mids, u[:, -1:]], dim=-1)
            lower = torch.cat([u[:, :1], mids], dim=-1)
            r = torch.rand(N, S + 1, dtype=dtype, generator=generator).to(dev)
            u = lower + (upper - lower) * r
        edges = rays.near + (rays.far - rays.near) * u
        return RaySamples.from_edges(rays, edges)


def sample_pdf(
    bins: torch.Tensor,
    weights: torch.Tensor,
    num_samples: int,
    deterministic: bool = False,
    padding: float | torch.Tensor = 0.0,
    generator: torch.Generator | None = None,
) -> torch.Tensor:
    """Inverse-transform sampling of a piecewise-constant PDF along each ray.

    The PDF on bin ``i`` (``[bins_i, bins_{i+1}]``) is proportional to ``weights_i + padding``,
    constant within the bin; ``t = CDF^-1(u)`` for ``u`` stratified on ``[0, 1)`` (random: one
    uniform per stratum; deterministic: stratum midpoints). Rays whose weights are all zero (or
    not finite) sample uniformly. The result is sorted along each ray.

    Args:
        bins: ``(N, S + 1)`` sorted bin edges.
        weights: ``(N, S)`` non-negative weights (detached: no gradient flows to them).
        num_samples: ``M`` samples per ray.
        deterministic: midpoints instead of random strata.
        padding: added to every weight before normalising (nerfstudio uses 0.01); a tensor
            ``(N, S)`` pads each bin by its own amount (0: the bin gets only its weight).

    Returns:
        ``(N, M)`` sample positions in ``[bins_0, bins_S]``.

    Example:
        >>> bins = torch.tensor([[0.0, 1.0, 2.0]])
        >>> sample_pdf(bins, torch.tensor([[0.0, 1.0]]), 4, deterministic=True)   # all mass in [1, 2]
        tensor([[1.1250, 1.3750, 1.6250, 1.8750]])
        >>> sample_pdf(bins, torch.zeros(1, 2), 4, deterministic=True)            # no mass: uniform
        tensor([[0.2500, 0.7500, 1.2500, 1.7500]])
    """
    check_tensor("bins", bins)
    check_tensor("weights", weights)
    check_nonnegative_int("num_samples", num_samples)
    if bins.ndim != 2 or weights.ndim != 2 or bins.shape != (weights.shape[0], weights.shape[1] + 1):
        raise ValueError(f"bins must have shape (N, S + 1) for weights (N, S), got {tuple(bins.shape)} and {tuple(weights.shape)}")
    N, S = weights.shape
    dtype, dev = bins.dtype, bins.device
    if S == 0 or num_samples == 0:
        return bins[:, :1].expand(N, num_samples).clone()
    if torch.is_tensor(padding) and padding.shape != weights.shape:
        raise ValueError(f"a padding tensor must have the weights' shape {tuple(weights.shape)}, got {tuple(padding.shape)}")
    w = torch.nan_to_num(weights.detach().to(dtype), nan=0.0, posinf=0.0, neginf=0.0).clamp_min(0.0) + padding
    total = w.sum(dim=-1, keepdim=True)
    tiny = torch.finfo(dtype).tiny
    pdf = torch.where(total > tiny, w / total.clamp_min(tiny), torch.full_like(w, 1.0 / S))
    cdf = torch.cat([torch.zeros(N, 1, dtype=dtype, device=dev), torch.cumsum(pdf, dim=-1)], dim=-1).clamp(max=1.0)
    cdf[:, -1] = 1.0
    strata = torch.arange(num_samples, dtype=dtype, device=dev)
    if deterministic:
        u = ((strata + 0.5) / num_samples).expand(N, num_samples)
    else:
        u = (strata + torch.rand(N, num_samples, dtype=dtype, generator=generator).to(dev)) / num_samples
    u = u.contiguous()
    idx = torch.searchsorted(cdf, u, right=True)
    below = (idx - 1).clamp(0, S)
    above = idx.clamp(0, S)
    c0, c1 = torch.gather(cdf, 1, below), torch.gather(cdf, 1, above)
    b0, b1 = torch.gather(bins, 1, below), torch.gather(bins, 1, above)
    span = c1 - c0
    frac = torch.where(span > 0, (u - c0) / torch.where(span > 0, span, torch.ones_like(span)), torch.zeros_like(span))
    t = b0 + frac.clamp(0.0, 1.0) * (b1 - b0)
    return torch.sort(t, dim=-1).values


class PDFSampler(nn.Module):
    """Hierarchical resampling: new samples where the coarse pass put its weight.

    Draws ``M`` positions from the coarse weights with :func:`sample_pdf` (random while training,
    deterministic in eval mode) and, with ``include_coarse=True``, merges them with the coarse bin
    edges, so the fine pass gets ``S + M`` contiguous intervals (NeRF's 64 + 128). When the coarse
    samples carry a filter's mask, only the kept bins are padded: a bin the filter found empty
    (an empty occupancy cell) gets no fine samples, as it would get no evaluation.

    Args:
        num_samples: ``M``.
        include_coarse: keep the coarse edges.
        padding: weight padding, see :func:`sample_pdf`.

    Call: ``sampler(rays, coarse_samples, weights, generator=None) -> RaySamples``.

    Example:
        >>> rays = RayBundle.from_tensors(torch.zeros(2, 3), torch.tensor([[0.0, 0, 1]]).expand(2, 3), 2.0, 6.0)
        >>> coarse = StratifiedSampler(8, jitter=False)(rays)
        >>> w = torch.zeros(2, 8); w[:, 3] = 1.0
        >>> fine = PDFSampler(16).eval()(rays, coarse, w)
        >>> fine.num_samples, bool((fine.deltas >= 0).all())
        (24, True)
    """

    def __init__(self, num_samples: int, include_coarse: bool = True, padding: float = 0.01):
        super().__init__()
        self.num_samples = check_positive_int("num_samples", num_samples)
        self.include_coarse = include_coarse
        self.padding = float(padding)

    def forward(self, rays: RayBundle, coarse: RaySamples, weights: torch.Tensor, generator=None) -> RaySamples:
        _check_flat_rays(rays)
        bins = coarse.edges
        M = self.num_samples if self.include_coarse else self.num_samples + 1
        padding = self.padding if coarse.mask is None else self.padding * coarse.mask.to(bins.dtype)
        t = sample_pdf(bins, weights, M, deterministic=not self.training, padding=padding, generator=generator)
        if self.include_coarse:
            t = torch.sort(torch.cat([bins, t], dim=-1), dim=-1).values
        return RaySamples.from_edges(rays, t.detach())
