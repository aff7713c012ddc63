"""The MLP radiance-field models: a sampler, a field and a renderer composed (presets ``vanilla``, ``hierarchical``).

:class:`RadianceFieldModel` runs ``rays -> samples -> field -> weights -> outputs`` with an optional
hierarchical fine pass (coarse weights -> :class:`~toolkit.samplers.PDFSampler` -> fine field) and an
optional *sample filter* (empty-space skipping: it masks samples that need no field evaluation).
Masked samples cost nothing: the field runs only on the unmasked positions, and masked ones get
zero density.

Presets (:data:`MLP_PRESETS`, registered in :mod:`toolkit.models.registry`): ``vanilla`` (the CS180
reference: PE 10/4, 8x256 with a skip at 4, 64 stratified samples) and ``hierarchical`` (a coarse
network half the size, 4x128, whose weights place 8 PDF samples a ray for the 8x256 fine network;
the seeds' two equal networks with 64 + 128 fine samples are ``coarse_width=256, coarse_depth=8,
num_fine_samples=128, merge_coarse_samples=true``).

Both presets filter their samples by default with the same :class:`~toolkit.occupancy.OccupancyGrid`
the ``fast`` preset uses (``occupancy: true``): rays are clipped to the scene box (``aabb``), samples
in empty cells are never evaluated, and while training a no-grad density pass drops the samples
behind which the transmittance is below ``early_stop_eps`` (early termination). The network is
unchanged (the CS180 layers, encodings, activations and initialisation); ``occupancy: false`` gives
the reference path (64 samples on ``[near, far]``, every one evaluated). The grid is refreshed by
:meth:`RadianceFieldModel.before_step` from the (coarse) field's density, on a share
(``occupancy_update_fraction``) of its empty cells per update and all of its occupied ones: a full
64^3 refresh of an 8x256 MLP costs about as much as a training step.
"""

from __future__ import annotations

from typing import Callable, Iterable, Optional

import torch
from torch import nn
from torch.nn import functional as F

from ..fields import NeRFField, field_frame
from ..occupancy import OccupancyGrid
from ..rays import RayBundle
from ..samplers import PDFSampler, RaySamples
from ..settings import NERF_DEFAULTS, preset_defaults
from .parts import SampledModel, background_parts, occupancy_grid, query_field

__all__ = ["query_field", "RadianceFieldModel", "occupancy_filter", "coarse_size", "MLP_PRESETS", "NERF_DEFAULTS"]


EARLY_STOP_RETRY = 16  # steps a pass skips a pre-pass that did not pay before measuring again


class RadianceFieldModel(SampledModel):
    """Stratified sampling, a radiance field and volume rendering, with an optional fine pass.

    The parts (sampler, filter, renderer, background) are :class:`~toolkit.models.parts.SampledModel`'s,
    which the voxel family (:class:`~toolkit.models.voxel.VoxelModel`) shares too.

    Args:
        field: the (coarse) radiance field: ``field(positions, directions) -> FieldOutputs`` and
            ``field.density(positions)``.
        num_samples: stratified samples per ray.
        fine_field: optional second field for the hierarchical pass (``None``: single pass).
        num_fine_samples: PDF samples of the fine pass.
        merge_coarse_samples: the fine pass evaluates the coarse samples' intervals too (NeRF's
            ``S + M``); ``False``: only the ``M`` PDF samples.
        sample_filter: optional module ``filter(rays, samples) -> (rays, samples)`` that may clip the
            rays (``near``/``far``) and set ``samples.mask`` (empty-space skipping). An
            :class:`~toolkit.occupancy.OccupancyGrid` is also refreshed by :meth:`before_step`.
        early_termination: while gradients are on (training), also mask the samples behind an
            opaque surface: the filter's ``terminate(rays, samples, density_fn)`` runs a no-grad
            density pass of the pass's field (:meth:`~toolkit.occupancy.OccupancyGrid.terminate`).
            With gradients off it is skipped: the pre-pass then costs more than it saves, because
            the density is most of an MLP's forward.
        early_stop_min_drop: the pre-pass pays only if it drops more samples than its own cost
            (a no-grad density pass is a sizeable share of an MLP's forward and backward;
            ``docs/performance.md``): when a pass's pre-pass drops less than this share of its samples
            (early in training, when nothing is opaque yet), that pass skips it for the next
            ``EARLY_STOP_RETRY`` steps (counted by :meth:`before_step`), then measures again. 0: always.
        grad_chunk: evaluate more than this many samples under autograd in checkpointed chunks of
            this many (0: never), bounding training memory; see :func:`query_field`.
        background: default background colour ``(3,)`` or ``None`` (black).
        background_field: optional module ``directions (N, 3) -> (N, 3)`` colours of what lies
            beyond the rendered interval (e.g. :class:`~toolkit.fields.DirectionalBackground`);
            it replaces the constant background.
        background_lr_scale: the background field's lr relative to the trainer's (its tables are
            voxel grids, which take a grid's lr, not a network's: see :meth:`param_groups`).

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
        merge_coarse_samples: bool = True,
        sample_filter: Optional[nn.Module] = None,
        background: Optional[Iterable[float]] = None,
        background_field: Optional[nn.Module] = None,
        early_termination: bool = False,
        grad_chunk: int = 0,
        early_stop_min_drop: float = 0.0,
        background_lr_scale: float = 1.0,
    ):
        super().__init__(field, num_samples, sample_filter, background, background_field, grad_chunk)
        self.early_termination = bool(early_termination)
        if not 0.0 <= early_stop_min_drop <= 1.0:
            raise ValueError(f"early_stop_min_drop must lie in [0, 1], got {early_stop_min_drop}")
        self.early_stop_min_drop = float(early_stop_min_drop)
        self.step = 0  # the training step, as before_step last saw it
        self._early_stop_skip_until = {"coarse": 0, "fine": 0}
        self.early_stop_drop = {}  # per pass: the share of samples its last pre-pass dropped
        self.fine_field = fine_field
        self.pdf_sampler = PDFSampler(num_fine_samples, include_coarse=merge_coarse_samples) \
            if fine_field is not None else None
        if not background_lr_scale > 0:
            raise ValueError(f"background_lr_scale must be > 0, got {background_lr_scale}")
        self.background_lr_scale = float(background_lr_scale)

    def param_groups(self, lr: float) -> list[dict]:
        """Optimiser groups: the fields at ``lr``, the background field at ``lr * background_lr_scale``."""
        bg = set() if self.background_field is None else {id(p) for p in self.background_field.parameters()}
        params = [p for p in self.parameters() if p.requires_grad]
        groups = [{"params": [p for p in params if id(p) not in bg], "lr": lr}]
        if bg:
            groups.append({"params": [p for p in params if id(p) in bg], "lr": lr * self.background_lr_scale})
        return groups

    def density(self, positions: torch.Tensor) -> torch.Tensor:
        """The density ``(...)`` the model renders at world ``positions`` ``(..., 3)``: its final pass's
        field's, and 0 in the cells an occupancy grid marks empty, where the renderer never evaluates
        the field (a fine field that sees only the PDF samples is untrained there)."""
        field = self.fine_field if self.fine_field is not None else self.field
        sigma = field.density(positions)
        if isinstance(self.sample_filter, OccupancyGrid):
            sigma = torch.where(self.sample_filter.lookup(positions), sigma, torch.zeros_like(sigma))
        return sigma

    def filter_samples(self, field, rays: RayBundle, samples: RaySamples, name: str = "coarse") -> tuple[RayBundle, RaySamples]:
        """Apply the sample filter, then (training, when it pays) early termination by ``field``'s density."""
        if self.sample_filter is None:
            return rays, samples
        rays, samples = self.sample_filter(rays, samples)
        if self.early_termination and torch.is_grad_enabled() and self.step >= self._early_stop_skip_until[name] \
                and samples.mask is not None:
            before = int(samples.mask.sum())
            samples = self.sample_filter.terminate(rays, samples, field.density)
            drop = 1.0 - int(samples.mask.sum()) / before if before else 0.0
            self.early_stop_drop[name] = drop
            if drop < self.early_stop_min_drop:
                self._early_stop_skip_until[name] = self.step + EARLY_STOP_RETRY
        return rays, samples

    def before_step(self, step: int, optimizer=None, fraction=None) -> None:
        """Training hook: refresh an occupancy-grid filter on its schedule from the (coarse) field's density."""
        self.step = int(step)
        if isinstance(self.sample_filter, OccupancyGrid):
            self.sample_filter.update(step, self.field.density)

    def forward(self, rays: RayBundle, outputs: Iterable[str] = ("rgb",), background=None, generator=None) -> dict:
        outputs = tuple(outputs)
        rays = rays.flatten()
        self.evaluations = 0
        if "rgb" in outputs:
            background = self.ray_background(rays, background)
        samples = self.sampler(rays, generator=generator)
        rays, samples = self.filter_samples(self.field, rays, samples)
        if self.fine_field is None:
            return self.render_pass(self.field, rays, samples, outputs, background)
        # the coarse pass needs its weights (for the PDF) and, while training, its colour (for the loss)
        coarse_outputs = ("rgb",) if self.training and "rgb" in outputs else ()
        coarse = self.render_pass(self.field, rays, samples, coarse_outputs, background)
        fine_samples = self.pdf_sampler(rays, samples, coarse["weights"], generator=generator)
        rays, fine_samples = self.filter_samples(self.fine_field, rays, fine_samples, "fine")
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


def _nerf_field(cfg: dict, width: Optional[int] = None, depth: Optional[int] = None) -> NeRFField:
    """The config's NeRF field, ``width`` x ``depth`` when given (``None``: the config's own)."""
    center, scale = field_frame(cfg["aabb"], cfg["field_extent"])
    width = cfg["width"] if width is None else width
    depth = cfg["depth"] if depth is None else depth
    return NeRFField(
        position_frequencies=cfg["position_frequencies"],
        direction_frequencies=cfg["direction_frequencies"],
        width=width,
        depth=depth,
        skips=tuple(s for s in cfg["skips"] if 0 < s < depth),  # a skip past the last layer is dropped
        density_activation=cfg["density_activation"],
        view_dependent=cfg["view_dependent"],
        center=center,
        scale=scale,
    )


def occupancy_filter(cfg: dict) -> Optional[OccupancyGrid]:
    """The MLP presets' sample filter from their config: an :class:`~toolkit.occupancy.OccupancyGrid`
    (:func:`~toolkit.models.parts.occupancy_grid`), or ``None`` when ``cfg["occupancy"]`` is false (the
    reference path).

    Example:
        >>> grid = occupancy_filter(dict(NERF_DEFAULTS, occupancy_resolution=8))
        >>> grid.resolution, grid.update_fraction, occupancy_filter(dict(NERF_DEFAULTS, occupancy=False))
        (8, 0.125, None)
    """
    return occupancy_grid(cfg) if cfg.get("occupancy", False) else None


def _background_settings(cfg: dict) -> dict:
    return {**background_parts(cfg), "background_lr_scale": cfg["background_lr"] / cfg["lr"]}


def _filter_settings(cfg: dict, grid: Optional[OccupancyGrid]) -> dict:
    # the reference path (no grid) evaluates as the seeds do: no early termination, no checkpointing
    if grid is None:
        return {}
    return {"sample_filter": grid, "early_termination": grid.early_stop_eps > 0, "grad_chunk": cfg["grad_chunk"],
            "early_stop_min_drop": cfg["early_stop_min_drop"]}


def _build_vanilla(cfg: dict) -> RadianceFieldModel:
    grid = occupancy_filter(cfg)
    return RadianceFieldModel(_nerf_field(cfg), num_samples=cfg["num_samples"], **_background_settings(cfg),
                              **_filter_settings(cfg, grid))


def coarse_size(cfg: dict) -> tuple[int, int]:
    """The hierarchical coarse network's ``(width, depth)``: the config's, or half the fine network's.

    Example:
        >>> coarse_size({"width": 256, "depth": 8, "coarse_width": None, "coarse_depth": None})
        (128, 4)
        >>> coarse_size({"width": 16, "depth": 1, "coarse_width": 64, "coarse_depth": None})
        (64, 1)
    """
    width, depth = cfg.get("coarse_width"), cfg.get("coarse_depth")
    return (-(-cfg["width"] // 2) if width is None else width, max(cfg["depth"] // 2, 1) if depth is None else depth)


def _build_hierarchical(cfg: dict) -> RadianceFieldModel:
    grid = occupancy_filter(cfg)
    return RadianceFieldModel(
        _nerf_field(cfg, *coarse_size(cfg)),
        num_samples=cfg["num_samples"],
        fine_field=_nerf_field(cfg),
        num_fine_samples=cfg["num_fine_samples"],
        merge_coarse_samples=cfg["merge_coarse_samples"],
        **_background_settings(cfg),
        **_filter_settings(cfg, grid),
    )


# what a config written before a setting existed means by its absence (a checkpoint of the reference
# path, from before the MLP presets had a sample filter, is rebuilt without one); a function of the
# stored config where the old model's value depended on it
MLP_LEGACY_SETTINGS = {"occupancy": False, "batch_samples": 0, "field_extent": None}
#: a hierarchical checkpoint from before the coarse network had its own size: two equal networks,
#: the fine pass over the coarse samples too
HIERARCHICAL_LEGACY_SETTINGS = {"coarse_width": lambda cfg: cfg.get("width", NERF_DEFAULTS["width"]),
                                "coarse_depth": lambda cfg: cfg.get("depth", NERF_DEFAULTS["depth"]),
                                "merge_coarse_samples": True}

# the presets' defaults are declared in toolkit.settings (PRESETS), with every setting's doc and range
MLP_PRESETS: dict[str, tuple[dict, Callable[[dict], nn.Module]]] = {
    "vanilla": (dict(NERF_DEFAULTS), _build_vanilla),
    "hierarchical": (preset_defaults("hierarchical"), _build_hierarchical),
}
