"""Empty-space skipping: box-ray intersection and an occupancy grid refreshed from the field (nerfacc's ``OccGridEstimator``).

:class:`OccupancyGrid` is a *sample filter* for :class:`~toolkit.models.RadianceFieldModel`:

1. it clips every ray's ``[near, far]`` to the scene box (:func:`intersect_aabb`) and
   moves the samples into the clipped interval (same count, same relative placement, so the
   sampler's jitter survives); rays that miss the box get zero-length intervals;
2. it masks the samples whose cell of a coarse ``R^3`` bit grid is empty;
3. given a ``density_fn``, it runs a cheap density-only pass (no gradient) on the surviving samples
   and drops those behind which the transmittance has fallen below ``early_stop_eps`` (early ray
   termination). A dropped sample's weight is at most the transmittance in front of it, so the
   colour of a ray changes by at most ``early_stop_eps``.

The grid is refreshed by :meth:`OccupancyGrid.update` every ``update_every`` steps: the field's
density at a random point of every cell, an exponential moving maximum
(``d <- max(decay * d, sigma)``), and ``occupied = d > min(threshold, mean(d))`` (nerfacc's rule),
where ``threshold`` is the density whose opacity over one ``step_size`` is ``alpha_threshold``.
Both the densities and the bits are buffers, so they land in the checkpoint.
"""

from __future__ import annotations

import math
from typing import Callable, Optional, Sequence

import torch
from torch import nn
from torch.nn import functional as F

from ._checks import check_aabb, check_nonnegative_int, check_positive_int, check_tensor
from .rays import RayBundle
from .rendering import transmittance_mask
from .samplers import RaySamples

__all__ = ["OccupancyGrid", "intersect_aabb", "ray_aabb_distances", "sample_spacing"]


def intersect_aabb(rays: RayBundle, aabb: torch.Tensor) -> tuple[RayBundle, torch.Tensor]:
    """Clip each ray's ``[near, far]`` to an axis-aligned box (slab method).

    Rays that miss the box get ``near == far`` (zero length: a renderer gives them zero opacity and
    a field spends no work on them once samples are masked).

    Args:
        rays: the rays.
        aabb: ``(6,)`` box ``[xmin, ymin, zmin, xmax, ymax, zmax]``.

    Returns:
        ``(clipped_rays, hit)`` where ``hit`` is a ``(..., 1)`` bool tensor.

    Example:
        >>> rays = RayBundle.from_tensors(torch.tensor([[0.0, 0, -5], [3.0, 0, -5]]),
        ...                               torch.tensor([[0.0, 0, 1], [0.0, 0, 1]]), 0.0, 10.0)
        >>> clipped, hit = intersect_aabb(rays, torch.tensor([-1.0, -1, -1, 1, 1, 1]))
        >>> clipped.near.flatten().tolist(), clipped.far.flatten().tolist(), hit.flatten().tolist()
        ([4.0, 10.0], [6.0, 10.0], [True, False])
    """
    check_tensor("aabb", aabb)
    if aabb.shape != (6,):
        raise ValueError(f"aabb must have shape (6,), got {tuple(aabb.shape)}")
    aabb = aabb.to(rays.origins)
    t_enter, t_exit = ray_aabb_distances(rays.origins, rays.directions, aabb)
    near = torch.maximum(rays.near, t_enter[..., None])
    far = torch.minimum(rays.far, t_exit[..., None])
    hit = far > near
    near = torch.where(hit, near, rays.far)
    far = torch.where(hit, far, rays.far)
    return rays.with_bounds(near, far), hit


def ray_aabb_distances(origins: torch.Tensor, directions: torch.Tensor, aabb: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Where the lines ``o + t d`` enter and leave an axis-aligned box (the slab method): ``(t_enter, t_exit)``, each ``(...)``.

    Per axis, the two planes of the box are met at ``(lo - o) / d`` and ``(hi - o) / d``; the line is
    inside the box between the largest of the nearer crossings and the smallest of the farther ones.
    A direction component below ``1e-12`` in size is taken as ``1e-12``, so that no division is by
    zero: a ray parallel to a slab then meets its planes at huge ``|t|``, of one sign for an origin
    outside the slab (a miss) and of both signs for one inside it (no limit). The line misses the box
    where ``t_exit <= t_enter``; distances may be negative (behind the origin): callers clip them to
    their own interval.

    Args:
        origins: ``(..., 3)`` ray origins.
        directions: ``(..., 3)`` ray directions (any length: ``t`` is in units of it).
        aabb: ``(6,)`` box ``[xmin, ymin, zmin, xmax, ymax, zmax]``, of the rays' dtype and device.

    Example:
        >>> o = torch.tensor([[0.0, 0, -5], [0.0, 0, 0], [3.0, 0, -5]])
        >>> d = torch.tensor([[0.0, 0, 1], [1.0, 0, 0], [0.0, 0, 1]])
        >>> t_enter, t_exit = ray_aabb_distances(o, d, torch.tensor([-1.0, -1, -1, 1, 1, 1]))
        >>> t_enter[:2].tolist(), t_exit[:2].tolist(), (t_exit > t_enter).tolist()   # through, from inside, beside
        ([4.0, -1.0], [6.0, 1.0], [True, True, False])
    """
    inv = 1.0 / torch.where(directions.abs() < 1e-12, torch.full_like(directions, 1e-12), directions)
    t0 = (aabb[:3] - origins) * inv
    t1 = (aabb[3:] - origins) * inv
    return torch.minimum(t0, t1).amax(dim=-1), torch.maximum(t0, t1).amin(dim=-1)


def sample_spacing(aabb: torch.Tensor, num_samples: int) -> float:
    """The box diagonal over the samples: the longest step of a ray clipped to the box (the occupancy step size)."""
    return float((aabb[3:] - aabb[:3]).norm()) / max(num_samples, 1)


class OccupancyGrid(nn.Module):
    """A bit grid over the scene box that masks samples in empty space (and behind opaque surfaces).

    Args:
        aabb: the scene box ``[xmin, ymin, zmin, xmax, ymax, zmax]``.
        resolution: cells per axis ``R`` (the grid has ``R^3`` cells).
        step_size: the renderer's typical sample spacing, to turn ``alpha_threshold`` into a density.
        alpha_threshold: a cell is occupied if one step through it is more opaque than this
            (or its density exceeds the grid's mean density, whichever is lower).
        decay: factor on the stored densities at every update (the moving maximum forgets slowly).
        update_every: :meth:`update` refreshes the grid on steps that are multiples of it.
        warmup_steps: for the first so many steps the grid is refreshed 4x as often and without
            the moving maximum (the field changes fast then and empty space should be found fast).
        early_stop_eps: transmittance below which samples are dropped (0: no early termination).
        dilate: also mark the neighbours of occupied cells (more conservative, more samples).
        chunk: points per density query during an update.
        update_fraction: the share of the *empty* cells an update evaluates (drawn at random; 1:
            every cell, every time). Every occupied cell is evaluated at each update, so a cell
            the field has emptied is released as fast as with a full update, while an empty cell
            that fills is found after ``1 / update_fraction`` updates on average; a cell not drawn
            keeps its stored density. For a field whose density is expensive (an MLP: a full
            update runs the network at all ``R^3`` cells).

    Call: ``grid(rays, samples, density_fn=None) -> (clipped_rays, masked_samples)`` for a flat
    ``(N,)`` bundle and ``(N, S)`` samples. ``density_fn(positions (M, 3)) -> (M,)`` enables early
    termination.

    Example:
        >>> from toolkit.samplers import StratifiedSampler
        >>> grid = OccupancyGrid([-1, -1, -1, 1, 1, 1], resolution=8)
        >>> grid.update(16, lambda x: 100.0 * (x.abs().amax(dim=-1) < 0.5).float())   # a cube of side 1
        True
        >>> round(grid.occupied_fraction, 3)
        0.125
        >>> rays = RayBundle.from_tensors(torch.tensor([[0.0, 0, -4], [0.9, 0.9, -4]]),
        ...                               torch.tensor([[0.0, 0, 1], [0.0, 0, 1]]), 2.0, 6.0)
        >>> rays2, s = grid(rays, StratifiedSampler(16, jitter=False)(rays))
        >>> rays2.near.flatten().tolist(), s.mask.sum(dim=1).tolist()   # through the cube / beside it
        ([3.0, 3.0], [8, 0])
    """

    def __init__(
        self,
        aabb: Sequence[float],
        resolution: int = 64,
        step_size: Optional[float] = None,
        alpha_threshold: float = 0.01,
        decay: float = 0.95,
        update_every: int = 16,
        warmup_steps: int = 0,
        early_stop_eps: float = 1e-4,
        dilate: bool = False,
        chunk: int = 2 ** 18,
        update_fraction: float = 1.0,
    ):
        super().__init__()
        box = check_aabb(aabb)
        self.resolution = check_positive_int("resolution", resolution)
        self.update_every = check_positive_int("update_every", update_every)
        self.warmup_steps = check_nonnegative_int("warmup_steps", warmup_steps)
        self.chunk = check_positive_int("chunk", chunk)
        if not 0.0 <= alpha_threshold < 1.0:
            raise ValueError(f"alpha_threshold must lie in [0, 1), got {alpha_threshold}")
        if not 0.0 <= decay <= 1.0:
            raise ValueError(f"decay must lie in [0, 1], got {decay}")
        if not 0.0 <= early_stop_eps < 1.0:
            raise ValueError(f"early_stop_eps must lie in [0, 1), got {early_stop_eps}")
        if not 0.0 < update_fraction <= 1.0:
            raise ValueError(f"update_fraction must lie in (0, 1], got {update_fraction}")
        self.update_fraction = float(update_fraction)
        self.alpha_threshold = float(alpha_threshold)
        self.decay = float(decay)
        self.early_stop_eps = float(early_stop_eps)
        self.dilate = bool(dilate)
        self.skip_empty = True  # set False to keep only the box clipping (a reference render)
        self.register_buffer("aabb", box.clone())
        R = resolution
        self.register_buffer("density", torch.full((R, R, R), -1.0))  # -1: never evaluated
        self.register_buffer("occupied", torch.ones(R, R, R, dtype=torch.bool))
        self.set_box(box, step_size)  # the step size and density threshold

    def set_box(self, aabb: Sequence[float], step_size: Optional[float] = None) -> None:
        """Move the grid onto a new box (a shrunk scene box): every cell occupied and unevaluated again.

        ``step_size``: the renderer's sample spacing in the new box (default: a quarter cell).
        The next :meth:`update` evaluates every cell, with nothing of the old box kept.

        Example:
            >>> grid = OccupancyGrid([-1, -1, -1, 1, 1, 1], resolution=4)
            >>> grid.set_box([0, 0, 0, 1, 1, 1]); grid.aabb.tolist(), grid.occupied_fraction
            ([0.0, 0.0, 0.0, 1.0, 1.0, 1.0], 1.0)
        """
        box = check_aabb(aabb).to(self.aabb)
        self.aabb.copy_(box)
        self.set_step_size(step_size)
        self.density.fill_(-1.0)
        self.occupied.fill_(True)

    def set_step_size(self, step_size: Optional[float] = None) -> None:
        """The renderer's sample spacing (default a quarter cell), which sets the occupied density threshold."""
        cell = float((self.aabb[3:] - self.aabb[:3]).max()) / self.resolution
        self.step_size = float(step_size) if step_size is not None else cell / 4
        if self.step_size <= 0:
            raise ValueError(f"step_size must be positive, got {step_size}")
        self.density_threshold = -math.log1p(-self.alpha_threshold) / self.step_size

    @property
    def occupied_fraction(self) -> float:
        """The fraction of cells currently marked occupied."""
        return float(self.occupied.float().mean())

    def cell_indices(self, positions: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """``(..., 3)`` world positions -> ``(...)`` flat cell indices and an inside-the-box mask."""
        lo, hi = self.aabb[:3].to(positions), self.aabb[3:].to(positions)
        x = (positions - lo) / (hi - lo)
        inside = ((x >= 0) & (x <= 1)).all(dim=-1)
        R = self.resolution
        ijk = (x * R).long().clamp(0, R - 1)
        return (ijk[..., 0] * R + ijk[..., 1]) * R + ijk[..., 2], inside

    def lookup(self, positions: torch.Tensor) -> torch.Tensor:
        """Whether each ``(..., 3)`` position lies in an occupied cell inside the box: ``(...)`` bool.

        Example:
            >>> OccupancyGrid([-1, -1, -1, 1, 1, 1], resolution=4).lookup(torch.tensor([[0.0, 0, 0], [2.0, 0, 0]])).tolist()
            [True, False]
        """
        idx, inside = self.cell_indices(positions)
        return self.occupied.reshape(-1)[idx] & inside

    @torch.no_grad()
    def update(self, step: int, density_fn: Callable[[torch.Tensor], torch.Tensor], force: bool = False) -> bool:
        """Refresh the grid from ``density_fn`` if ``step`` is a multiple of ``update_every`` (or ``force``).

        Args:
            step: the training step (1-based, as the trainer counts).
            density_fn: ``(M, 3)`` world positions -> ``(M,)`` densities.

        Returns:
            whether the grid was refreshed.
        """
        warm = step <= self.warmup_steps
        every = max(1, self.update_every // 4) if warm else self.update_every
        if not force and step % every != 0:
            return False
        decay = 0.0 if warm else self.decay
        flat_density = self.density.reshape(-1)
        cells = None  # every cell
        if self.update_fraction < 1.0 and not bool((flat_density < 0).any()):
            cells = self._draw_cells()
        if cells is None:
            new = self._evaluate(None, density_fn)
            merged = torch.maximum(flat_density * decay, new)
        else:
            merged = flat_density.clone()
            merged[cells] = torch.maximum(flat_density[cells] * decay, self._evaluate(cells, density_fn))
        flat_density.copy_(merged)
        threshold = min(self.density_threshold, float(merged.mean()))
        R = self.resolution
        occ = (merged > threshold).reshape(R, R, R)
        if self.dilate:
            occ = F.max_pool3d(occ[None, None].float(), 3, stride=1, padding=1)[0, 0] > 0
        self.occupied.copy_(occ)
        return True

    def _draw_cells(self) -> Optional[torch.Tensor]:
        """The flat indices of a partial update: every occupied cell and ``update_fraction`` of the empty ones."""
        occupied = self.occupied.reshape(-1)
        empty = (~occupied).nonzero().squeeze(1)
        if empty.numel() == 0:
            return None  # all occupied: a full update
        draw = torch.rand(empty.numel(), device=empty.device) < self.update_fraction
        return torch.cat([occupied.nonzero().squeeze(1), empty[draw]])

    def _evaluate(self, cells: Optional[torch.Tensor], density_fn) -> torch.Tensor:
        """The density at a random point of each of ``cells`` (flat indices; ``None``: every cell), in chunks."""
        R, dev = self.resolution, self.occupied.device
        lo, hi = self.aabb[:3], self.aabb[3:]
        total = R ** 3 if cells is None else cells.numel()
        new = torch.empty(total, dtype=self.density.dtype, device=dev)
        for start in range(0, total, self.chunk):
            stop = min(start + self.chunk, total)
            idx = torch.arange(start, stop, device=dev) if cells is None else cells[start:stop]
            ijk = torch.stack([idx // (R * R), (idx // R) % R, idx % R], dim=-1).float()
            x = lo + (ijk + torch.rand_like(ijk)) / R * (hi - lo)
            sigma = density_fn(x).float().reshape(-1)
            new[start:stop] = torch.nan_to_num(sigma, nan=0.0, posinf=1e10, neginf=0.0).clamp_min(0.0)
        return new

    def occupied_along(self, rays: RayBundle, t: torch.Tensor) -> torch.Tensor:
        """Whether the points ``o + t d`` of a flat ``(N,)`` bundle lie in occupied cells: ``(N, S)`` bool.

        For points inside the box (samples of clipped rays): a point outside is counted in the cell
        it is clamped onto (use :meth:`lookup` for arbitrary points). The rays are moved into
        cell units once (``(N, 3)``), so each sample costs one multiply-add, a floor and a gather,
        and no world position is formed.

        Example:
            >>> grid = OccupancyGrid([0, 0, 0, 1, 1, 1], resolution=2)
            >>> _ = grid.occupied.zero_(); grid.occupied[1, 0, 0] = True
            >>> rays = RayBundle.from_tensors(torch.tensor([[0.0, 0.25, 0.25]]), torch.tensor([[1.0, 0, 0]]), 0.0, 1.0)
            >>> grid.occupied_along(rays, torch.tensor([[0.25, 0.75]])).tolist()
            [[False, True]]
        """
        R = self.resolution
        lo, hi = self.aabb[:3].to(rays.origins), self.aabb[3:].to(rays.origins)
        scale = R / (hi - lo)
        a, b = (rays.origins - lo) * scale, rays.directions * scale
        cell = None  # the flat cell index, built an axis at a time ((N, S) tensors, no (N, S, 3) one)
        for axis, stride in enumerate((R * R, R, 1)):
            q = torch.addcmul(a[:, axis:axis + 1], b[:, axis:axis + 1], t).floor_().clamp_(0, R - 1)
            cell = q.mul_(stride) if cell is None else cell.add_(q, alpha=stride)
        return self.occupied.reshape(-1)[cell.long()]

    def forward(self, rays: RayBundle, samples: RaySamples, density_fn: Optional[Callable] = None):
        clipped, hit = intersect_aabb(rays, self.aabb)
        # move the samples into the clipped interval, keeping their relative placement: one affine
        # map a ray (a ray of zero length maps every edge onto its clipped near)
        span = rays.far - rays.near
        scale = torch.where(span > 0, (clipped.far - clipped.near) / torch.where(span > 0, span, torch.ones_like(span)),
                            torch.zeros_like(span))
        new_edges = torch.addcmul(clipped.near, samples.edges - rays.near, scale)
        new_edges = torch.clamp(new_edges, min=clipped.near, max=clipped.far)
        moved = RaySamples.from_edges(clipped, new_edges)
        mask = hit & (moved.deltas > 0)
        if samples.mask is not None:
            mask = mask & samples.mask
        if self.skip_empty:
            mask = mask & self.occupied_along(clipped, moved.t_mids)
        samples = moved.with_mask(mask)
        if density_fn is not None:
            samples = self.terminate(clipped, samples, density_fn)
        return clipped, samples

    @torch.no_grad()
    def terminate(self, rays: RayBundle, samples: RaySamples, density_fn: Callable) -> RaySamples:
        """Early ray termination alone: a no-grad ``density_fn`` pass over the masked samples, and the mask
        less those behind which the transmittance is below ``early_stop_eps`` (no-op at ``eps = 0``).

        Example:
            >>> from toolkit.samplers import StratifiedSampler
            >>> grid = OccupancyGrid([-1, -1, -1, 1, 1, 1], resolution=2, early_stop_eps=1e-4)
            >>> rays = RayBundle.from_tensors(torch.tensor([[0.0, 0, -4]]), torch.tensor([[0.0, 0, 1]]), 2.0, 6.0)
            >>> rays, s = grid(rays, StratifiedSampler(8, jitter=False)(rays))
            >>> grid.terminate(rays, s, lambda x: torch.full(x.shape[:-1], 1e3)).mask.sum().item()   # opaque at once
            1
        """
        mask = samples.mask
        if self.early_stop_eps <= 0 or mask is None or not bool(mask.any()):
            return samples
        ray_idx, samp_idx = mask.nonzero(as_tuple=True)
        t = samples.t_mids[ray_idx, samp_idx]
        sigma = density_fn(rays.origins[ray_idx] + rays.directions[ray_idx] * t[:, None])
        keep = transmittance_mask(sigma.float().reshape(-1), samples.deltas[ray_idx, samp_idx].float(),
                                  self.early_stop_eps, ray_idx, mask.shape[0])
        mask = mask.index_put((ray_idx[~keep], samp_idx[~keep]), torch.zeros((), dtype=torch.bool, device=mask.device))
        return samples.with_mask(mask)
