"""The parts both model families share: stratified sampling, a sample filter, a field query, the renderer, the background.

:class:`SampledModel` holds them (``sampler``, ``sample_filter``, ``renderer``, ``background_field``,
and the ``field``) and runs one generic pass, :meth:`SampledModel.render_pass`: query a field on
(masked) samples with :func:`query_field`, weights, outputs. It counts the samples each forward hands
its fields (:meth:`SampledModel.samples_evaluated`, which the trainer's ``batch_samples`` sizes its
batches by). :class:`~toolkit.models.mlp.RadianceFieldModel` (the MLP presets) and
:class:`~toolkit.models.voxel.VoxelModel` (``fast``) each add their own ``forward``.

:func:`occupancy_grid` and :func:`background_parts` build the shared parts from a preset's config.
"""

from __future__ import annotations

from typing import Iterable, Optional

import torch
from torch import nn
from torch.utils.checkpoint import checkpoint

from .._checks import check_aabb, check_nonnegative_int
from ..fields import FieldOutputs, background_field
from ..occupancy import OccupancyGrid, sample_spacing
from ..rays import RayBundle
from ..rendering import VolumeRenderer, volume_weights
from ..samplers import RaySamples, StratifiedSampler
from .base import Model

__all__ = ["query_field", "SampledModel", "occupancy_grid", "background_parts"]


def _evaluate(field: nn.Module, positions: torch.Tensor, directions: torch.Tensor, need_rgb: bool) -> torch.Tensor:
    """``(M, 1)`` density, or ``(M, 4)`` density and rgb, of ``field`` at flat positions/directions."""
    if need_rgb:
        out = field(positions, directions)
        return torch.cat([out.density[:, None], out.rgb.to(out.density.dtype)], dim=-1)
    return field.density(positions)[:, None]


def query_field(field: nn.Module, samples: RaySamples, need_rgb: bool = True, grad_chunk: int = 0) -> FieldOutputs:
    """Evaluate ``field`` at the samples' positions, only where ``samples.mask`` is set.

    Returns :class:`FieldOutputs` with ``density`` ``(N, S)`` and ``rgb`` ``(N, S, 3)`` (``rgb`` is
    ``None`` when ``need_rgb`` is False: only the density branch runs).

    ``grad_chunk > 0`` bounds the memory of a masked evaluation under autograd: when more than
    ``grad_chunk`` samples are evaluated with gradients on, the field runs on chunks of that many
    under activation checkpointing (:func:`torch.utils.checkpoint.checkpoint`): each chunk keeps
    only its inputs, and its activations are recomputed in the backward pass (one more forward,
    about a third more time; same values and gradients).

    Example:
        >>> from toolkit.fields import NeRFField
        >>> rays = RayBundle.from_tensors(torch.zeros(2, 3), torch.tensor([[0.0, 0, 1]]).expand(2, 3), 2.0, 6.0)
        >>> samples = StratifiedSampler(4, jitter=False)(rays)
        >>> mask = torch.tensor([[True, False, False, False], [False, False, False, False]])
        >>> out = query_field(NeRFField(width=16, depth=2, skips=()), samples.with_mask(mask))
        >>> out.density.shape, out.rgb.shape, float(out.density[1].detach().abs().sum())
        (torch.Size([2, 4]), torch.Size([2, 4, 3]), 0.0)
    """
    N, S = samples.t_starts.shape
    positions = samples.positions
    directions = samples.directions[:, None, :].expand(N, S, 3)
    mask = samples.mask
    if mask is None:
        if need_rgb:
            return field(positions, directions)
        return FieldOutputs(field.density(positions), None)
    density = torch.zeros(N, S, dtype=positions.dtype, device=positions.device)
    rgb = torch.zeros(N, S, 3, dtype=positions.dtype, device=positions.device) if need_rgb else None
    if bool(mask.any()):
        p, d = positions[mask], directions[mask]
        if grad_chunk > 0 and p.shape[0] > grad_chunk and torch.is_grad_enabled():
            out = torch.cat([checkpoint(_evaluate, field, p[i:i + grad_chunk], d[i:i + grad_chunk], need_rgb,
                                        use_reentrant=False, preserve_rng_state=False)
                             for i in range(0, p.shape[0], grad_chunk)])
        else:
            out = _evaluate(field, p, d, need_rgb)
        density = density.to(out.dtype).index_put((mask,), out[:, 0])
        if need_rgb:
            rgb = rgb.to(out.dtype).index_put((mask,), out[:, 1:])
    return FieldOutputs(density, rgb)


class SampledModel(Model):
    """A field, a stratified sampler, an optional sample filter, the volume renderer and the background.

    Args:
        field: the radiance field: ``field(positions, directions) -> FieldOutputs`` and ``field.density(positions)``.
        num_samples: stratified samples per ray.
        sample_filter: optional module ``filter(rays, samples) -> (rays, samples)`` that may clip the
            rays (``near``/``far``) and set ``samples.mask`` (empty-space skipping).
        background: default background colour ``(3,)`` or ``None`` (black).
        background_field: optional module ``directions (N, 3) -> (N, 3)`` colours of what lies
            beyond the rendered interval (e.g. :class:`~toolkit.fields.DirectionalBackground`);
            it replaces the constant background.
        grad_chunk: :meth:`render_pass` evaluates more than this many samples under autograd in
            checkpointed chunks of this many (0: never); see :func:`query_field`.

    Subclasses write ``forward``; they reset :attr:`evaluations` at its start and add the samples
    they hand a field (:meth:`render_pass` adds its own).

    Example:
        >>> from toolkit.fields import NeRFField
        >>> model = SampledModel(NeRFField(width=16, depth=2, skips=()), num_samples=8)
        >>> rays = RayBundle.from_tensors(torch.zeros(5, 3), torch.tensor([[0.0, 0, 1]]).expand(5, 3), 2.0, 6.0)
        >>> out = model.render_pass(model.field, rays, model.sampler(rays), ("rgb", "depth"), None)
        >>> out["rgb"].shape, out["weights"].shape, model.samples_evaluated()
        (torch.Size([5, 3]), torch.Size([5, 8]), 40)
    """

    def __init__(self, field: nn.Module, num_samples: int = 64, sample_filter: Optional[nn.Module] = None,
                 background: Optional[Iterable[float]] = None, background_field: Optional[nn.Module] = None,
                 grad_chunk: int = 0):
        super().__init__()
        self.field = field
        self.sampler = StratifiedSampler(num_samples)
        self.sample_filter = sample_filter
        self.renderer = VolumeRenderer(background)
        self.background_field = background_field
        self.grad_chunk = check_nonnegative_int("grad_chunk", grad_chunk)
        self.evaluations = 0  # samples the last forward handed its fields (samples_evaluated)

    def density(self, positions: torch.Tensor) -> torch.Tensor:
        """The field's density ``(...)`` at world ``positions`` ``(..., 3)``."""
        return self.field.density(positions)

    def ray_background(self, rays: RayBundle, background=None):
        """The colour behind each ray: the background field's ``(N, 3)`` if the model has one, else ``background``."""
        if self.background_field is not None:
            return self.background_field(rays.directions, rays.origins)
        return background

    def render_pass(self, field, rays: RayBundle, samples: RaySamples, outputs, background) -> dict:
        """Query ``field`` on ``samples`` (the unmasked ones) and render ``outputs`` (weights always included)."""
        need_rgb = "rgb" in outputs
        self.evaluations += samples.t_starts.numel() if samples.mask is None else int(samples.mask.sum())
        out = query_field(field, samples, need_rgb=need_rgb, grad_chunk=self.grad_chunk)
        weights = volume_weights(out.density, samples.deltas)
        result = self.renderer(out.density, out.rgb, samples, outputs=tuple(outputs), background=background, weights=weights)
        result["weights"] = weights
        return result

    def samples_evaluated(self) -> int:
        """The samples the last forward handed its fields (every pass; not a pre-pass or an occupancy update)."""
        return self.evaluations


def occupancy_grid(cfg: dict) -> OccupancyGrid:
    """The :class:`~toolkit.occupancy.OccupancyGrid` of a preset's config (its ``aabb``, ``occupancy_*`` and
    ``early_stop_eps`` settings; ``occupancy_update_fraction`` where the preset has it, else every cell).

    Its ``step_size`` (which turns ``occupancy_alpha_threshold`` into a density) is the box diagonal
    over ``num_samples``, the longest step a clipped ray can take.

    Example:
        >>> from toolkit.settings import VOXEL_DEFAULTS
        >>> grid = occupancy_grid(dict(VOXEL_DEFAULTS, occupancy_resolution=8))
        >>> grid.resolution, grid.update_fraction, grid.warmup_steps
        (8, 1.0, 64)
    """
    box = check_aabb(cfg["aabb"])
    num_samples = check_nonnegative_int("num_samples", cfg["num_samples"])
    return OccupancyGrid(cfg["aabb"], cfg["occupancy_resolution"], step_size=sample_spacing(box, num_samples),
                         alpha_threshold=cfg["occupancy_alpha_threshold"], decay=cfg["occupancy_decay"],
                         update_every=cfg["occupancy_update_every"], warmup_steps=cfg["occupancy_warmup_steps"],
                         early_stop_eps=cfg["early_stop_eps"], update_fraction=cfg.get("occupancy_update_fraction", 1.0))


def background_parts(cfg: dict) -> dict:
    """The ``background`` colour and ``background_field`` of a preset's config, as constructor arguments.

    Example:
        >>> background_parts({"background": [1, 1, 1]})
        {'background': [1, 1, 1], 'background_field': None}
    """
    return {"background": cfg.get("background"), "background_field": background_field(cfg)}
