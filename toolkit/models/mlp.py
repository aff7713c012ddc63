"""The MLP radiance-field models: a sampler, a field and a renderer composed (presets ``vanilla``, ``hierarchical``).

:class:`RadianceFieldModel` runs ``rays -> samples -> field -> weights -> outputs`` with an optional
hierarchical fine pass (coarse weights -> :class:`~toolkit.samplers.PDFSampler` -> fine field) and an
optional *sample filter* (empty-space skipping: it masks samples that need no field evaluation).
Masked samples cost nothing: the field runs only on the unmasked positions, and masked ones get
zero density.

Presets (:data:`MLP_PRESETS`, registered in :mod:`toolkit.models.registry`): ``vanilla`` (the CS180
reference: PE 10/4, 8x256 with a skip at 4, 64 stratified samples) and ``hierarchical`` (adds 128 PDF
samples and a fine field).
"""

from __future__ import annotations

from typing import Callable, Iterable, Optional

import torch
from torch import nn
from torch.nn import functional as F

from ..fields import FieldOutputs, NeRFField
from ..rays import RayBundle
from ..rendering import VolumeRenderer, volume_weights
from ..samplers import PDFSampler, RaySamples, StratifiedSampler
from .base import Model

__all__ = ["query_field", "RadianceFieldModel", "MLP_PRESETS", "NERF_DEFAULTS"]


def query_field(field: nn.Module, samples: RaySamples, need_rgb: bool = True) -> FieldOutputs:
    """Evaluate ``field`` at the samples' positions, only where ``samples.mask`` is set.

    Returns :class:`FieldOutputs` with ``density`` ``(N, S)`` and ``rgb`` ``(N, S, 3)`` (``rgb`` is
    ``None`` when ``need_rgb`` is False: only the density branch runs).

    Example:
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
        if need_rgb:
            out = field(positions[mask], directions[mask])
            density = density.to(out.density.dtype).index_put((mask,), out.density)
            rgb = rgb.to(out.rgb.dtype).index_put((mask,), out.rgb)
        else:
            d = field.density(positions[mask])
            density = density.to(d.dtype).index_put((mask,), d)
    return FieldOutputs(density, rgb)


class RadianceFieldModel(Model):
    """Stratified sampling, a radiance field and volume rendering, with an optional fine pass.

    Args:
        field: the (coarse) radiance field: ``field(positions, directions) -> FieldOutputs`` and
            ``field.density(positions)``.
        num_samples: stratified samples per ray.
        fine_field: optional second field for the hierarchical pass (``None``: single pass).
        num_fine_samples: PDF samples of the fine pass.
        sample_filter: optional module ``filter(rays, samples) -> (rays, samples)`` that may clip the
            rays (``near``/``far``) and set ``samples.mask`` (empty-space skipping).
        background: default background colour ``(3,)`` or ``None`` (black).
        background_field: optional module ``directions (N, 3) -> (N, 3)`` colours of what lies
            beyond the rendered interval (e.g. :class:`~toolkit.fields.DirectionalBackground`);
            it replaces the constant background.

    Call: ``model(rays, outputs=("rgb",), background=None) -> dict`` with the requested outputs of
    the final pass and, for a hierarchical model, the coarse pass under ``"coarse"`` (training
    supervises both: :meth:`loss_dict`).

    Example:
        >>> field = NeRFField(width=32, depth=2, skips=())
        >>> model = RadianceFieldModel(field, num_samples=8)
        >>> rays = RayBundle.from_tensors(torch.zeros(5, 3), torch.tensor([[0.0, 0, 1]]).expand(5, 3), 2.0, 6.0)
        >>> out = model(rays, outputs=("rgb", "depth"))
        >>> out["rgb"].shape, out["depth"].shape
        (torch.Size([5, 3]), torch.Size([5, 1]))
    """

    def __init__(
        self,
        field: nn.Module,
        num_samples: int = 64,
        fine_field: Optional[nn.Module] = None,
        num_fine_samples: int = 128,
        sample_filter: Optional[nn.Module] = None,
        background: Optional[Iterable[float]] = None,
        background_field: Optional[nn.Module] = None,
    ):
        super().__init__()
        self.field = field
        self.fine_field = fine_field
        self.sampler = StratifiedSampler(num_samples)
        self.pdf_sampler = PDFSampler(num_fine_samples) if fine_field is not None else None
        self.sample_filter = sample_filter
        self.renderer = VolumeRenderer(background)
        self.background_field = background_field

    def ray_background(self, rays: RayBundle, background=None):
        """The colour behind each ray: the background field's ``(N, 3)`` if the model has one, else ``background``."""
        if self.background_field is not None:
            return self.background_field(rays.directions, rays.origins)
        return background

    def density(self, positions: torch.Tensor) -> torch.Tensor:
        """The density ``(...)`` of the final pass's field at world ``positions`` ``(..., 3)``."""
        field = self.fine_field if self.fine_field is not None else self.field
        return field.density(positions)

    def render_pass(self, field, rays: RayBundle, samples: RaySamples, outputs, background) -> dict:
        """Query ``field`` on ``samples`` and render ``outputs`` (weights always included)."""
        need_rgb = "rgb" in outputs
        out = query_field(field, samples, need_rgb=need_rgb)
        weights = volume_weights(out.density, samples.deltas)
        result = self.renderer(out.density, out.rgb, samples, outputs=tuple(outputs), background=background, weights=weights)
        result["weights"] = weights
        return result

    def forward(self, rays: RayBundle, outputs: Iterable[str] = ("rgb",), background=None, generator=None) -> dict:
        outputs = tuple(outputs)
        rays = rays.flatten()
        if "rgb" in outputs:
            background = self.ray_background(rays, background)
        samples = self.sampler(rays, generator=generator)
        if self.sample_filter is not None:
            rays, samples = self.sample_filter(rays, samples)
        if self.fine_field is None:
            return self.render_pass(self.field, rays, samples, outputs, background)
        # the coarse pass needs its weights (for the PDF) and, while training, its colour (for the loss)
        coarse_outputs = ("rgb",) if self.training and "rgb" in outputs else ()
        coarse = self.render_pass(self.field, rays, samples, coarse_outputs, background)
        fine_samples = self.pdf_sampler(rays, samples, coarse["weights"], generator=generator)
        if self.sample_filter is not None:
            rays, fine_samples = self.sample_filter(rays, fine_samples)
        result = self.render_pass(self.fine_field, rays, fine_samples, outputs, background)
        result["coarse"] = coarse
        return result

    def loss_dict(self, outputs: dict, target: torch.Tensor) -> dict:
        """The colour MSE of the final pass, and of the coarse pass when it rendered colour."""
        losses = {"rgb": F.mse_loss(outputs["rgb"], target)}
        coarse = outputs.get("coarse")
        if coarse is not None and "rgb" in coarse:
            losses["coarse"] = F.mse_loss(coarse["rgb"], target)
        return losses


def _nerf_field(cfg: dict) -> NeRFField:
    return NeRFField(
        position_frequencies=cfg["position_frequencies"],
        direction_frequencies=cfg["direction_frequencies"],
        width=cfg["width"],
        depth=cfg["depth"],
        skips=tuple(s for s in cfg["skips"] if 0 < s < cfg["depth"]),  # a skip past the last layer is dropped
        density_activation=cfg["density_activation"],
        view_dependent=cfg["view_dependent"],
    )


def _build_vanilla(cfg: dict) -> RadianceFieldModel:
    return RadianceFieldModel(_nerf_field(cfg), num_samples=cfg["num_samples"], background=cfg.get("background"))


def _build_hierarchical(cfg: dict) -> RadianceFieldModel:
    return RadianceFieldModel(
        _nerf_field(cfg),
        num_samples=cfg["num_samples"],
        fine_field=_nerf_field(cfg),
        num_fine_samples=cfg["num_fine_samples"],
        background=cfg.get("background"),
    )


NERF_DEFAULTS = {
    "position_frequencies": 10,
    "direction_frequencies": 4,
    "width": 256,
    "depth": 8,
    "skips": [4],
    "density_activation": "relu",
    "view_dependent": True,
    "num_samples": 64,
    "background": None,
    # training defaults (CS180): 4096 rays a step, Adam 5e-4 decaying by 10x over the run
    "batch_rays": 4096,
    "lr": 5e-4,
    "lr_final": 5e-5,
}

MLP_PRESETS: dict[str, tuple[dict, Callable[[dict], nn.Module]]] = {
    "vanilla": (dict(NERF_DEFAULTS), _build_vanilla),
    "hierarchical": (dict(NERF_DEFAULTS, num_fine_samples=128), _build_hierarchical),
}
