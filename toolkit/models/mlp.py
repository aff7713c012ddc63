"""The MLP radiance-field models: a sampler, a field and a renderer composed (presets ``vanilla``, ``hierarchical``).

:class:`RadianceFieldModel` runs ``rays -> samples -> field -> weights -> outputs`` with an optional
hierarchical fine pass (coarse weights -> :class:`~toolkit.samplers.PDFSampler` -> fine field) and an
optional *sample filter* (empty-space skipping: it masks samples that need no field evaluation).
Masked samples cost nothing: the field runs only on the unmasked positions, and masked ones get
zero density.

Presets (:data:`MLP_PRESETS`, registered in :mod:`toolkit.models.registry`): ``vanilla`` (the CS180
reference: PE 10/4, 8x256 with a skip at 4, 64 stratified samples) and ``hierarchical`` (adds 128 PDF
samples and a fine field).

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
from torch.utils.checkpoint import checkpoint

from .._checks import check_aabb, check_nonnegative_int
from ..fields import BACKGROUND_DEFAULTS, FieldOutputs, NeRFField, background_field, field_frame
from ..occupancy import OccupancyGrid, sample_spacing
from ..rays import RayBundle
from ..rendering import VolumeRenderer, volume_weights
from ..samplers import PDFSampler, RaySamples, StratifiedSampler
from .base import Model

__all__ = ["query_field", "RadianceFieldModel", "occupancy_filter", "MLP_PRESETS", "NERF_DEFAULTS"]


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


EARLY_STOP_RETRY = 16  # steps a pass skips a pre-pass that did not pay before measuring again


class RadianceFieldModel(Model):
    """Stratified sampling, a radiance field and volume rendering, with an optional fine pass.

    Args:
        field: the (coarse) radiance field: ``field(positions, directions) -> FieldOutputs`` and
            ``field.density(positions)``.
        num_samples: stratified samples per ray.
        fine_field: optional second field for the hierarchical pass (``None``: single pass).
        num_fine_samples: PDF samples of the fine pass.
        sample_filter: optional module ``filter(rays, samples) -> (rays, samples)`` that may clip the
            rays (``near``/``far``) and set ``samples.mask`` (empty-space skipping). An
            :class:`~toolkit.occupancy.OccupancyGrid` is also refreshed by :meth:`before_step`.
        early_termination: while gradients are on (training), also mask the samples behind an
            opaque surface: the filter's ``terminate(rays, samples, density_fn)`` runs a no-grad
            density pass of the pass's field (:meth:`~toolkit.occupancy.OccupancyGrid.terminate`).
            With gradients off it is skipped: the pre-pass then costs more than it saves, because
            the density is most of an MLP's forward.
        early_stop_min_drop: the pre-pass pays only if it drops more samples than its own cost
            (a no-grad density pass of an 8x256 MLP costs about 0.37 of a forward and backward,
            measured on a CPU): when a pass's pre-pass drops less than this share of its samples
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
        sample_filter: Optional[nn.Module] = None,
        background: Optional[Iterable[float]] = None,
        background_field: Optional[nn.Module] = None,
        early_termination: bool = False,
        grad_chunk: int = 0,
        early_stop_min_drop: float = 0.0,
        background_lr_scale: float = 1.0,
    ):
        super().__init__()
        self.early_termination = bool(early_termination)
        if not 0.0 <= early_stop_min_drop <= 1.0:
            raise ValueError(f"early_stop_min_drop must lie in [0, 1], got {early_stop_min_drop}")
        self.early_stop_min_drop = float(early_stop_min_drop)
        self.step = 0  # the training step, as before_step last saw it
        self._early_stop_skip_until = {"coarse": 0, "fine": 0}
        self.early_stop_drop = {}  # per pass: the share of samples its last pre-pass dropped
        self._samples_evaluated = 0  # field evaluations of the last forward, every pass (samples_evaluated)
        self.grad_chunk = check_nonnegative_int("grad_chunk", grad_chunk)
        self.field = field
        self.fine_field = fine_field
        self.sampler = StratifiedSampler(num_samples)
        self.pdf_sampler = PDFSampler(num_fine_samples) if fine_field is not None else None
        self.sample_filter = sample_filter
        self.renderer = VolumeRenderer(background)
        self.background_field = background_field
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
        self._samples_evaluated += samples.t_starts.numel() if samples.mask is None else int(samples.mask.sum())
        out = query_field(field, samples, need_rgb=need_rgb, grad_chunk=self.grad_chunk)
        weights = volume_weights(out.density, samples.deltas)
        result = self.renderer(out.density, out.rgb, samples, outputs=tuple(outputs), background=background, weights=weights)
        result["weights"] = weights
        return result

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

    def before_step(self, step: int, optimizer=None) -> None:
        """Training hook: refresh an occupancy-grid filter on its schedule from the (coarse) field's density."""
        self.step = int(step)
        if isinstance(self.sample_filter, OccupancyGrid):
            self.sample_filter.update(step, self.field.density)

    def samples_evaluated(self) -> int:
        """The samples the last forward queried its fields on (coarse and fine passes; not the pre-passes)."""
        return self._samples_evaluated

    def forward(self, rays: RayBundle, outputs: Iterable[str] = ("rgb",), background=None, generator=None) -> dict:
        outputs = tuple(outputs)
        rays = rays.flatten()
        self._samples_evaluated = 0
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


def _nerf_field(cfg: dict) -> NeRFField:
    center, scale = field_frame(cfg["aabb"], cfg["field_extent"])
    return NeRFField(
        position_frequencies=cfg["position_frequencies"],
        direction_frequencies=cfg["direction_frequencies"],
        width=cfg["width"],
        depth=cfg["depth"],
        skips=tuple(s for s in cfg["skips"] if 0 < s < cfg["depth"]),  # a skip past the last layer is dropped
        density_activation=cfg["density_activation"],
        view_dependent=cfg["view_dependent"],
        center=center,
        scale=scale,
    )


def occupancy_filter(cfg: dict) -> Optional[OccupancyGrid]:
    """The MLP presets' sample filter from their config: an :class:`~toolkit.occupancy.OccupancyGrid`, or
    ``None`` when ``cfg["occupancy"]`` is false (the reference path).

    Its ``step_size`` (which turns ``occupancy_alpha_threshold`` into a density) is the box diagonal
    over ``num_samples``, the longest step a clipped ray can take.

    Example:
        >>> grid = occupancy_filter(dict(NERF_DEFAULTS, occupancy_resolution=8))
        >>> grid.resolution, grid.update_fraction, occupancy_filter(dict(NERF_DEFAULTS, occupancy=False))
        (8, 0.125, None)
    """
    if not cfg.get("occupancy", False):
        return None
    box = check_aabb(cfg["aabb"])
    num_samples = check_nonnegative_int("num_samples", cfg["num_samples"])
    step = sample_spacing(box, num_samples)
    return OccupancyGrid(cfg["aabb"], cfg["occupancy_resolution"], step_size=step,
                         alpha_threshold=cfg["occupancy_alpha_threshold"], decay=cfg["occupancy_decay"],
                         update_every=cfg["occupancy_update_every"], warmup_steps=cfg["occupancy_warmup_steps"],
                         early_stop_eps=cfg["early_stop_eps"], update_fraction=cfg["occupancy_update_fraction"])


def _background_settings(cfg: dict) -> dict:
    return {"background": cfg.get("background"), "background_field": background_field(cfg),
            "background_lr_scale": cfg["background_lr"] / cfg["lr"]}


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


def _build_hierarchical(cfg: dict) -> RadianceFieldModel:
    grid = occupancy_filter(cfg)
    return RadianceFieldModel(
        _nerf_field(cfg),
        num_samples=cfg["num_samples"],
        fine_field=_nerf_field(cfg),
        num_fine_samples=cfg["num_fine_samples"],
        **_background_settings(cfg),
        **_filter_settings(cfg, grid),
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
    # what lies outside the box (toolkit.fields.background_field; a capture asks for "room"), its
    # tables learning at a voxel grid's lr (the fast preset's), not the network's
    **BACKGROUND_DEFAULTS,
    "background_lr": 0.1,
    # the sample filter (toolkit.occupancy.OccupancyGrid, as the fast preset's); occupancy: false is
    # the reference path, every one of the num_samples samples on [near, far] evaluated
    "occupancy": True,
    "aabb": [-1.5, -1.5, -1.5, 1.5, 1.5, 1.5],
    # the network sees the box centred and its largest half-width as this many of its units (1.5:
    # Lego's box, on which it sees world units, as the seeds' network does); a capture in metres is
    # scaled up to the same size, densities scaled back (toolkit.fields.field_frame); null: world units
    "field_extent": 1.5,
    "occupancy_resolution": 64,
    "occupancy_alpha_threshold": 1e-3,
    "occupancy_decay": 0.95,
    "occupancy_update_every": 16,
    "occupancy_warmup_steps": 128,
    "occupancy_update_fraction": 0.125,
    "early_stop_eps": 1e-4,
    "early_stop_min_drop": 0.35,
    # with the filter on, more samples than this under autograd are evaluated in checkpointed chunks
    # (bounds training memory while the grid is still all occupied; 0: never)
    "grad_chunk": 0,
    # training defaults (CS180): 4096 rays a step, Adam 5e-4 (the seeds keep it constant), here
    # decaying by 2x over the run
    "batch_rays": 4096,
    # with the filter, a step's field evaluations the trainer aims at (0: always batch_rays rays):
    # fewer rays while the occupancy grid still holds most of the box (64 samples a ray: 640 rays),
    # batch_rays once it is carved (about 9 a ray); toolkit.pipelines.train_nerf.next_batch.
    # Measured on Lego side by side, 1 thread each: 16.33 against 12.04 dB at 5 minutes, 17.65 against
    # 13.78 at 10; alone on 2 threads 22.25 dB at 20 minutes (docs/performance.md)
    "batch_samples": 40960,
    "lr": 5e-4,
    # 2x, not 10x: over a 20-minute run on a CPU (about 1600 steps) a 10x decay had the train PSNR flat
    # from step 1000; on Lego, alone on 2 threads, 22.25 -> 24.04 dB at 20 minutes (docs/performance.md)
    "lr_final": 2.5e-4,
}

# what a config written before a setting existed means by its absence (a checkpoint of the reference
# path, from before the MLP presets had a sample filter, is rebuilt without one)
MLP_LEGACY_SETTINGS = {"occupancy": False, "batch_samples": 0, "field_extent": None}

MLP_PRESETS: dict[str, tuple[dict, Callable[[dict], nn.Module]]] = {
    "vanilla": (dict(NERF_DEFAULTS), _build_vanilla),
    # hierarchical keeps a fixed batch until a batch_samples target is measured for it (its fine pass
    # evaluates most of its 192 samples a ray even in a carved box)
    "hierarchical": (dict(NERF_DEFAULTS, num_fine_samples=128, grad_chunk=131072, batch_samples=0), _build_hierarchical),
}
