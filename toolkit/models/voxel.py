"""The voxel radiance-field model (preset ``fast``): dense grids, empty-space skipping, early termination.

:class:`VoxelModel` composes the parts the MLP models use (:class:`~toolkit.models.parts.SampledModel`:
sampler, sample filter, renderer, background) with a :class:`~toolkit.fields.VoxelField` as its field
and an :class:`~toolkit.occupancy.OccupancyGrid` as its filter (box clipping and empty-space skipping),
and a forward of its own. It computes the
occupied samples' grid corners and densities once, uses the densities for early ray termination
(:func:`~toolkit.rendering.weights_and_termination`), reads colours only for the samples that are kept,
and renders them packed with the one rendering kernel (:mod:`toolkit.rendering`). Training hooks:
``before_step`` (coarse-to-fine resampling of the grids and the box, the occupancy update, and
coarse sampling while the grid warms up),
``param_groups`` (fused Adam for the big tables) and ``loss_dict`` (colour MSE and a small sparsity
regulariser: without it, black haze in front of the black background keeps cells occupied; and
optionally total variation of the tables).
"""

from __future__ import annotations

import math
from typing import Iterable, Optional, Sequence

import torch
from torch import nn
from torch.nn import functional as F
from torch.profiler import record_function

from .. import kernels_sampling as _sampling
from .._checks import check_aabb, check_nonnegative_int, check_positive_number
from ..fields import VoxelField, background_field, resolution3  # noqa: F401  (background_field: importable here)
from ..occupancy import OccupancyGrid, intersect_aabb, sample_spacing
from ..rays import RayBundle
from ..rendering import RENDER_OUTPUTS, accumulate, over_background, volume_weights, weights_and_termination
from ..samplers import StratifiedSampler
from ..settings import VOXEL_DEFAULTS, starts_coarse
from .parts import SampledModel, background_parts, occupancy_grid

__all__ = ["VoxelModel", "build_voxel_model", "background_field", "resolution_for", "starts_coarse", "VOXEL_DEFAULTS",
           "VOXEL_PRESETS"]



def _real(x: torch.Tensor) -> torch.Tensor:
    """float32 for rendering, except float64 stays float64 (a float64 model checks its gradients exactly)."""
    return x if x.dtype == torch.float64 else x.float()

def resolution_for(vertices: int, aabb: torch.Tensor) -> tuple[int, int, int]:
    """Vertices per axis for about ``vertices`` grid vertices over ``aabb`` with cubic voxels.

    Example:
        >>> resolution_for(128 ** 3, torch.tensor([-1.5, -1.5, -1.5, 1.5, 1.5, 1.5])), resolution_for(1000, torch.tensor([0, 0, 0, 1, 2, 4.0]))
        ((128, 128, 128), (5, 10, 20))
    """
    sides = (aabb[3:] - aabb[:3]).double()
    voxel = float((sides.prod() / vertices) ** (1.0 / 3.0))
    return tuple(max(2, round(float(side) / voxel)) for side in sides)


class VoxelModel(SampledModel):
    """A single-pass voxel radiance field whose samples are filtered by an occupancy grid.

    Same call as :class:`~toolkit.models.RadianceFieldModel`: ``model(rays, outputs=("rgb",),
    background=None, generator=None) -> dict`` of ``(N, 3)``/``(N, 1)``/``(N, S)`` tensors.
    :meth:`samples_evaluated` counts the occupied samples whose density the last forward looked up.

    Args:
        field: the :class:`~toolkit.fields.VoxelField`.
        occupancy: the :class:`~toolkit.occupancy.OccupancyGrid`.
        num_samples: stratified samples per ray over the *clipped* interval.
        warmup_samples: samples per ray while the occupancy grid warms up (0: ``num_samples``).
        sparsity_weight: weight of the mean-opacity regulariser in :meth:`loss_dict`.
        background: default background colour or ``None``.
        background_field: optional learned background by view direction (see
            :class:`~toolkit.fields.DirectionalBackground`) for what lies outside the box.
        grid_lr_scale: lr of the grid tables relative to the trainer's lr.
        density_lr_scale: the density table's lr relative to the other tables'.
        sparse_adam: the grid tables' Adam skips the rows no sample of a step touched.
        final_resolution: coarse-to-fine: the grids grow from the field's resolution to about
            ``prod(final_resolution)`` vertices (cubic voxels over the current box) at ``upsample_steps``
            and at ``upsample_fractions`` (shares of the run's budget, passed to :meth:`before_step`).
        shrink_step: the step at which the box shrinks onto the occupied region (:meth:`shrink_box`; 0: never).
        shrink_alpha, shrink_margin: what counts as occupied there (one voxel at least this opaque)
            and the padding in occupancy cells.

    Example:
        >>> model = build_voxel_model(dict(VOXEL_DEFAULTS, resolution=16, occupancy_resolution=8, num_samples=32))
        >>> rays = RayBundle.from_tensors(torch.tensor([[0.0, 0, -4]]).expand(6, 3), torch.tensor([[0.0, 0, 1]]).expand(6, 3), 2.0, 6.0)
        >>> out = model(rays, outputs=("rgb", "depth", "opacity"))
        >>> out["rgb"].shape, out["depth"].shape, out["opacity"].shape
        (torch.Size([6, 3]), torch.Size([6, 1]), torch.Size([6, 1]))
    """

    def __init__(self, field: VoxelField, occupancy: OccupancyGrid, num_samples: int = 256,
                 background: Optional[Iterable[float]] = None, grid_lr_scale: float = 1.0, warmup_samples: int = 0,
                 sparsity_weight: float = 0.0, background_field: Optional[nn.Module] = None,
                 tv_weight: float = 0.0, tv_color_weight: float = 0.0, tv_vertices: int = 65536,
                 final_resolution=None, upsample_steps: Sequence[int] = (), upsample_fractions: Sequence[float] = (),
                 shrink_step: int = 0,
                 shrink_alpha: float = 0.1, shrink_margin: int = 2, density_lr_scale: float = 1.0, sparse_adam: bool = False,
                 view_lr_scale: float = 1.0):
        if not isinstance(field, VoxelField):
            raise TypeError(f"VoxelModel needs a VoxelField, got {type(field).__name__}; "
                            "use RadianceFieldModel(field, sample_filter=OccupancyGrid(...)) for other fields")
        super().__init__(field, num_samples=num_samples, sample_filter=occupancy, background=background,
                         background_field=background_field)
        self.num_samples = num_samples
        self.warmup_samples = check_nonnegative_int("warmup_samples", warmup_samples)
        self.train_samples = num_samples  # samples a ray in training (before_step: fewer in the warm-up)
        if not sparsity_weight >= 0:
            raise ValueError(f"sparsity_weight must be >= 0, got {sparsity_weight}")
        self.sparsity_weight = float(sparsity_weight)
        for name, v in (("tv_weight", tv_weight), ("tv_color_weight", tv_color_weight)):
            if not v >= 0:
                raise ValueError(f"{name} must be >= 0, got {v}")
        self.tv_weight, self.tv_color_weight = float(tv_weight), float(tv_color_weight)
        self.tv_vertices = check_nonnegative_int("tv_vertices", tv_vertices)
        self.grid_lr_scale = check_positive_number("grid_lr_scale", grid_lr_scale)
        self.density_lr_scale = check_positive_number("density_lr_scale", density_lr_scale)
        self.view_lr_scale = check_positive_number("view_lr_scale", view_lr_scale)
        self.sparse_adam = bool(sparse_adam)
        # coarse-to-fine: the grids' vertex count grows geometrically from the field's start to
        # prod(final_resolution) at the upsample events; the box may shrink once onto the occupied region
        self.start_vertices = math.prod(field.resolution)
        self.final_vertices = math.prod(resolution3(final_resolution)) if final_resolution is not None else self.start_vertices
        self.upsample_steps = sorted(check_nonnegative_int("upsample_steps", int(t)) for t in upsample_steps)
        if len(set(self.upsample_steps)) != len(self.upsample_steps) or 0 in self.upsample_steps:
            raise ValueError(f"upsample_steps must be distinct steps >= 1, got {list(upsample_steps)}")
        self.upsample_fractions = sorted(float(f) for f in upsample_fractions)
        if len(set(self.upsample_fractions)) != len(self.upsample_fractions) or not all(0 < f <= 1 for f in self.upsample_fractions):
            raise ValueError(f"upsample_fractions must be distinct shares in (0, 1], got {list(upsample_fractions)}")
        if self.final_vertices != self.start_vertices and not self.upsample_events:
            raise ValueError("a final_resolution other than the field's needs upsample_steps or upsample_fractions")
        self.shrink_step = check_nonnegative_int("shrink_step", shrink_step)
        if not 0.0 < shrink_alpha < 1.0:
            raise ValueError(f"shrink_alpha must lie in (0, 1), got {shrink_alpha}")
        self.shrink_alpha = float(shrink_alpha)
        self.shrink_margin = check_nonnegative_int("shrink_margin", shrink_margin)
        self.register_load_state_dict_post_hook(lambda module, keys: module._fit_occupancy_to_box())

    def forward(self, rays: RayBundle, outputs: Iterable[str] = ("rgb",), background=None, generator=None) -> dict:
        """Clip, sample, skip empty cells, terminate early and render, touching each sample once.

        Equivalent to sampler -> occupancy filter with early termination -> field on the kept
        samples -> volume rendering, but the occupied samples' densities are computed once (with
        gradient) and reused for the early-termination test, the grid corners once for density
        and colour, and rendering runs on the kept samples packed (``(M,)`` with ray indices).
        In training mode with ``sparsity_weight > 0`` the result also holds ``"sparsity"``.
        """
        outputs = tuple(outputs)
        unknown = set(outputs) - set(RENDER_OUTPUTS)
        if unknown:
            raise ValueError(f"unknown outputs {sorted(unknown)}; choose from {RENDER_OUTPUTS}")
        rays = rays.flatten()
        occ: OccupancyGrid = self.sample_filter
        field: VoxelField = self.field
        if "rgb" in outputs:
            background = self.ray_background(rays, background)
        with record_function("voxel.sample_filter"):
            # the warm-up's coarse sampling is for training only: a render always takes num_samples
            S = self.train_samples if self.training else self.num_samples
            N = rays.shape[0]
            ray_idx, samp_idx, t_mid, delta, positions, d = self._candidates(rays, S, generator)
            self.evaluations = ray_idx.numel()  # each kept sample's density is looked up once
        with record_function("voxel.density"):
            idx, w, inside = field.lookup(positions)
            sigma = field.density_at(idx, w, inside)
        with record_function("voxel.weights"):
            # weights and early termination from one cumulative sum; colour only for the kept samples
            if occ.early_stop_eps > 0 and sigma.numel():
                weights, keep = weights_and_termination(_real(sigma), delta, occ.early_stop_eps, ray_idx, N)
                if not bool(keep.all()):
                    sel = keep.nonzero().squeeze(1)
                    ray_idx, samp_idx, t_mid, delta, d, idx, w, sigma, weights = (
                        None if x is None else x.index_select(0, sel)
                        for x in (ray_idx, samp_idx, t_mid, delta, d, idx, w, sigma, weights))
            else:
                weights = volume_weights(_real(sigma), delta, ray_idx, N)
        with record_function("voxel.colour"):
            rgb = _real(field.rgb_at(idx, w, d)) if "rgb" in outputs else None
        with record_function("voxel.render"):
            deferred = field.view_grid is not None and "rgb" in outputs
            result = self.renderer.render(weights, rgb, _real(t_mid), [o for o in outputs if o != "weights" and not (deferred and o == "rgb")],
                                          background, ray_indices=ray_idx, num_rays=N)
            if deferred:
                result["rgb"] = self._deferred_view_colour(rays, weights, rgb, _real(t_mid), ray_idx, background)
        if "weights" in outputs:
            result["weights"] = weights.new_zeros(N, S).index_put((ray_idx, samp_idx), weights)
        if self.training and self.sparsity_weight > 0:
            # the mean opacity of the evaluated samples (pushes density nothing needs towards 0)
            alpha = -torch.expm1(-(_real(sigma) * delta).clamp(max=80.0))
            result["sparsity"] = alpha.mean() if alpha.numel() else alpha.sum()
        return result

    def _candidates(self, rays: RayBundle, S: int, generator) -> tuple:
        """The kept samples of the sampler and the occupancy filter, packed:
        ``(ray_idx, samp_idx, t_mid, delta, positions, d)``, each ``(M,)`` or ``(M, 3)``.

        One fused kernel (:func:`toolkit.kernels_sampling.sample_candidates`) where the fused path
        runs and the parts are the stock sampler and grid (the same samples, the same random
        draws); the PyTorch reference otherwise. ``d`` (the samples' directions) is ``None`` on the
        fused path when the field's colour does not read it (``sh_degree = 0``).
        """
        occ = self.sample_filter
        if (S > 0 and type(self.sampler) is StratifiedSampler and type(occ) is OccupancyGrid
                and _sampling.can_sample(rays.origins, rays.directions, rays.near, rays.far, occ.occupied)):
            return self._fused_candidates(rays, S, generator)
        return self._reference_candidates(rays, S, generator)

    def _reference_candidates(self, rays: RayBundle, S: int, generator) -> tuple:
        occ: OccupancyGrid = self.sample_filter
        # only the rays that cross the box are sampled (a render's background rays cost nothing)
        crossing, sub = self._crossing_rays(rays)
        samples = self.sampler(sub, generator=generator, num_samples=S)  # (n, S) on [near, far]
        clipped, samples = occ(sub, samples, density_fn=None)  # clip to the box, mask empty cells
        # the kept samples as flat indices: 1-D gathers (a 2-D advanced index costs twice as much)
        flat = samples.mask.reshape(-1).nonzero().squeeze(1)
        sub_idx = flat.div(S, rounding_mode="floor")
        edges = samples.edges.reshape(-1)  # (n, S + 1): a sample's ends are edges flat + row, + 1
        t0, t1 = edges.index_select(0, flat + sub_idx), edges.index_select(0, flat + sub_idx + 1)
        samp_idx = flat - sub_idx * S
        t_mid, delta = 0.5 * (t0 + t1), _real(t1 - t0)
        d = clipped.directions.index_select(0, sub_idx)
        o = clipped.origins.index_select(0, sub_idx)
        ray_idx = sub_idx if crossing is None else crossing.index_select(0, sub_idx)
        return ray_idx, samp_idx, t_mid, delta, torch.addcmul(o, d, t_mid[:, None]), d

    def _crossing_rays(self, rays: RayBundle) -> tuple:
        """``(crossing, sub)``: the indices of the rays that cross the box (``None`` when all do) and those rays."""
        hit = intersect_aabb(rays, self.sample_filter.aabb)[1][:, 0]
        crossing = None if bool(hit.all()) else hit.nonzero().squeeze(1)
        return crossing, (rays if crossing is None else rays[crossing])

    def _fused_candidates(self, rays: RayBundle, S: int, generator) -> tuple:
        occ: OccupancyGrid = self.sample_filter
        crossing, sub, uniforms = None, rays, None
        if self.sampler.training and self.sampler.jitter:
            # the sampler's random draw, for the same rays (those that cross the box): the same stream
            crossing, sub = self._crossing_rays(rays)
            dtype = sub.origins.dtype
            uniforms = torch.rand(sub.shape[0], S + 1, dtype=dtype, generator=generator).to(sub.origins.device)
        # without jitter every ray goes in: one that misses the box keeps no sample
        sub_idx, samp_idx, t_mid, delta, positions = _sampling.sample_candidates(
            sub.origins, sub.directions, sub.near, sub.far, occ.aabb, occ.occupied, S, uniforms, occ.skip_empty, packed=True)
        d = sub.directions.index_select(0, sub_idx) if self.field.num_sh > 1 else None
        ray_idx = sub_idx if crossing is None else crossing.index_select(0, sub_idx)
        return ray_idx, samp_idx, t_mid, delta, positions, d

    def _deferred_view_colour(self, rays: RayBundle, weights, rgb, t_mid, ray_idx, background) -> torch.Tensor:
        """``(N, 3)`` colours with the view-dependent term added once per ray (deferred shading, as SNeRG does).

        The samples carry diffuse colour; their composite ``C`` (over black) and opacity ``A`` give
        the ray's colour ``A sigmoid(logit(C / A) + v(p, d))``, ``v`` the view grid's logits at the
        ray's expected surface point ``p`` (the weights' mean depth). With ``v = 0`` this is the
        plain composite, so a fresh view grid changes nothing; one lookup a ray instead of one a
        sample keeps view dependence at the cost of a few thousand lookups a step.
        """
        N = rays.shape[0]
        fg = accumulate(weights, rgb, ray_idx, N)
        acc = accumulate(weights, None, ray_idx, N)
        a = acc.clamp_min(1e-6)
        depth = accumulate(weights, t_mid[:, None], ray_idx, N) / a
        d = F.normalize(rays.directions, dim=-1)
        surface = torch.addcmul(rays.origins, rays.directions, depth)
        logit = torch.logit((fg / a).clamp(1e-5, 1.0 - 1e-5)) + self.field.view_logits(surface, d)
        return over_background(acc * torch.sigmoid(logit), acc, background if background is not None else self.renderer.background)

    def loss_dict(self, outputs: dict, target: torch.Tensor) -> dict:
        """Colour MSE, plus ``sparsity_weight * mean(alpha)`` over the evaluated samples when training.

        Without the second term, density that the photometric loss cannot see (black haze in front
        of a black background, space no training ray crosses) stays where it started and keeps
        cells occupied.
        """
        losses = {"rgb": F.mse_loss(outputs["rgb"], target)}
        if "sparsity" in outputs:
            losses["sparsity"] = self.sparsity_weight * outputs["sparsity"]
        if self.training and self.tv_weight > 0:
            losses["tv"] = self.tv_weight * self.field.density_grid.total_variation(self.tv_vertices or None)
        if self.training and self.tv_color_weight > 0:
            losses["tv_color"] = self.tv_color_weight * self.field.color_grid.total_variation(self.tv_vertices or None)
        return losses

    def before_step(self, step: int, optimizer: Optional[torch.optim.Optimizer] = None,
                    fraction: Optional[float] = None) -> None:
        """Training hook: the coarse-to-fine events of ``step``, then the occupancy refresh on its schedule.

        At ``shrink_step`` the box shrinks onto the occupied region (:meth:`shrink_box`); once a step
        of ``upsample_steps`` or a share of ``upsample_fractions`` is reached (``fraction``: how much
        of the run's budget is spent; ``None`` reaches none of them) the grids get more vertices
        (:meth:`upsample`). Both resample the tables in place; given the ``optimizer``, its state of
        the two tables is dropped (Adam restarts on them). Coarse sampling during the occupancy
        grid's warm-up.
        """
        if step == self.shrink_step:
            self.shrink_box(optimizer)
        due = self.upsamples_due(step, fraction)
        if due and self.grown_below(due):
            self.upsample(due, optimizer)
        warm = step <= self.sample_filter.warmup_steps
        self.train_samples = self.warmup_samples if warm and self.warmup_samples else self.num_samples
        self.sample_filter.update(step, self.field.density)

    @property
    def upsample_events(self) -> int:
        """How many times the grids grow over a run: ``len(upsample_steps) + len(upsample_fractions)``."""
        return len(self.upsample_steps) + len(self.upsample_fractions)

    def upsamples_due(self, step: int, fraction: Optional[float] = None) -> int:
        """The upsample events reached by ``step`` and budget ``fraction``, in whichever order they came.

        Example:
            >>> m = build_voxel_model(dict(VOXEL_DEFAULTS, resolution=16, coarse_resolution=8, occupancy_resolution=4,
            ...                            upsample_steps=[150], upsample_fractions=[0.5]))
            >>> m.upsamples_due(149, 0.1), m.upsamples_due(150, 0.1), m.upsamples_due(150, 0.5), m.upsamples_due(20, 0.6)
            (0, 1, 2, 1)
        """
        due = sum(s <= step for s in self.upsample_steps)
        return due + (sum(f <= fraction for f in self.upsample_fractions) if fraction is not None else 0)

    def grown_below(self, k: int) -> bool:
        """Whether the grids hold fewer vertices than the ``k``-th upsample gives them (so it is still to
        come: a resumed model that grew before its checkpoint does not grow twice)."""
        between = math.sqrt(self.vertices_after(k - 1) * self.vertices_after(k))
        return math.prod(self.field.resolution) < between

    def vertices_after(self, upsamples: int) -> int:
        """The grids' vertex count after ``upsamples`` of the upsample events (geometric from start to final)."""
        k, K = upsamples, self.upsample_events
        if K == 0 or k >= K:
            return self.final_vertices
        return round(self.start_vertices * (self.final_vertices / self.start_vertices) ** (k / K))

    def upsample(self, k: int, optimizer: Optional[torch.optim.Optimizer] = None) -> tuple[int, int, int]:
        """Resample the grids to :meth:`vertices_after` ``(k)`` vertices over the current box (cubic voxels)."""
        res = resolution_for(self.vertices_after(k), self.field.aabb)
        self._resample(None, res, optimizer)
        return res

    @torch.no_grad()
    def shrink_box(self, optimizer: Optional[torch.optim.Optimizer] = None) -> Optional[list]:
        """Shrink the box onto the occupied region and keep the vertex count there (finer voxels).

        The region: the occupancy cells whose stored density makes one voxel of the current grid at
        least ``shrink_alpha`` opaque (haze stays out), padded by ``shrink_margin`` cells and cut to
        the box. Nothing happens if the grid has not been evaluated, finds nothing, or the region
        is not at least 10 % smaller. Returns the new box or ``None``.
        """
        occ: OccupancyGrid = self.sample_filter
        box = self.field.aabb
        voxel = float(((box[3:] - box[:3]) / (torch.tensor(self.field.resolution, device=box.device) - 1)).mean())
        sigma = -math.log1p(-self.shrink_alpha) / voxel
        cells = (occ.density > sigma).nonzero()  # none before the first update (density -1)
        if cells.numel() == 0:
            return None
        R = occ.resolution
        lo_cell = (cells.min(0).values - self.shrink_margin).clamp(0, R)
        hi_cell = (cells.max(0).values + 1 + self.shrink_margin).clamp(0, R)
        cell = (occ.aabb[3:] - occ.aabb[:3]) / R
        new = torch.cat([occ.aabb[:3] + lo_cell * cell, occ.aabb[:3] + hi_cell * cell])
        new = torch.cat([torch.maximum(new[:3], box[:3]), torch.minimum(new[3:], box[3:])])
        if float((new[3:] - new[:3]).prod()) > 0.9 * float((box[3:] - box[:3]).prod()):
            return None
        res = resolution_for(math.prod(self.field.resolution), new)
        self._resample(new, res, optimizer)
        self._fit_occupancy_to_box()
        return new.tolist()

    def _resample(self, aabb, resolution, optimizer) -> None:
        replaced = self.field.resampled_grids(aabb)
        self.field.resample(aabb, resolution)
        if optimizer is not None:
            # Adam starts afresh on the new tables (as DVGO does): moments carried over from larger
            # voxels, whose gradients summed more samples, would hold the finer grid's steps far
            # below the lr for hundreds of steps (benchmarks/results/performance_history.md)
            for grid in replaced:
                optimizer.state.pop(grid.table, None)

    def _fit_occupancy_to_box(self) -> None:
        """The occupancy grid over the field's box, its step size the box diagonal over the samples."""
        occ: OccupancyGrid = self.sample_filter
        box = self.field.aabb
        step = sample_spacing(box, self.num_samples)
        if torch.equal(occ.aabb, box):
            occ.set_step_size(step)  # a resumed shrunk model: its buffers were loaded, its threshold was not
        else:
            occ.set_box(box, step)

    def param_groups(self, lr: float) -> list[dict]:
        """Adam parameter groups: every table at ``lr * grid_lr_scale`` (the density table times
        ``density_lr_scale`` more), fused on CPU/CUDA; with ``sparse_adam`` the two grid tables
        update only the rows a step touched (:class:`toolkit.optim.RowSparseAdam`)."""
        params = [p for p in self.parameters() if p.requires_grad]
        fused = all(p.device.type in ("cpu", "cuda") and p.dtype == torch.float32 for p in params) or None
        tables = [t for t in (self.field.density_grid.table, self.field.color_grid.table) if t.requires_grad]
        view = self.field.view_grid.table if self.field.view_grid is not None and self.field.view_grid.table.requires_grad else None
        rest = [p for p in params if not any(p is t for t in tables) and p is not view]
        sparse = {"skip_zero_rows": True} if self.sparse_adam else {}
        groups = [{"params": [t], "lr": lr * self.grid_lr_scale * (self.density_lr_scale if i == 0 else 1.0),
                   "fused": fused, **sparse} for i, t in enumerate(tables)]
        if view is not None:
            groups.append({"params": [view], "lr": lr * self.grid_lr_scale * self.view_lr_scale, "fused": fused})
        if rest:
            groups.append({"params": rest, "lr": lr * self.grid_lr_scale, "fused": fused})
        return groups


def build_voxel_model(cfg: dict) -> VoxelModel:
    """Build the ``"fast"`` preset from a config dict (missing keys take :data:`VOXEL_DEFAULTS`).

    A config with ``sh_degree > 0`` holds its view dependence in the fine colour grid and gets no
    view grid (``view_sh_degree`` is then ignored).

    ``box_density_scale`` and ``box_initial_density`` are densities per box side: the field gets
    them divided by the box's longest side, so a scene in metres and one in Lego's units start
    equally transparent and become opaque equally fast (no preset hard-codes one scene's units).

    Example:
        >>> m = build_voxel_model({"resolution": 8, "occupancy_resolution": 4})
        >>> m.field.resolution, m.sample_filter.resolution
        ((8, 8, 8), 4)
    """
    cfg = dict(VOXEL_DEFAULTS, **{k: v for k, v in cfg.items() if k != "model"})
    if cfg["sh_degree"]:
        cfg["view_sh_degree"] = 0  # view dependence in the fine colour grid: no view grid
    check_nonnegative_int("num_samples", cfg["num_samples"])
    box = check_aabb(cfg["aabb"])
    side = float((box[3:] - box[:3]).max())
    coarse = starts_coarse(cfg)
    start = cfg["coarse_resolution"] if coarse else cfg["resolution"]
    field = VoxelField(cfg["aabb"], start, cfg["sh_degree"], cfg["box_density_scale"] / side, cfg["box_initial_density"] / side,
                       view_sh_degree=cfg["view_sh_degree"], view_resolution=cfg["view_resolution"])
    occ = occupancy_grid(cfg)
    return VoxelModel(field, occ, num_samples=cfg["num_samples"], **background_parts(cfg),
                      warmup_samples=cfg["warmup_samples"], sparsity_weight=cfg["sparsity_weight"],
                      tv_weight=cfg["tv_weight"], grid_lr_scale=cfg["grid_lr_scale"],
                      tv_color_weight=cfg["tv_color_weight"], tv_vertices=cfg["tv_vertices"],
                      final_resolution=cfg["resolution"], upsample_steps=cfg["upsample_steps"] if coarse else (),
                      upsample_fractions=cfg["upsample_fractions"] if coarse else (),
                      shrink_step=cfg["shrink_step"], shrink_alpha=cfg["shrink_alpha"], shrink_margin=cfg["shrink_margin"],
                      density_lr_scale=cfg["density_lr_scale"], sparse_adam=cfg["sparse_adam"],
                      view_lr_scale=cfg["view_lr_scale"])


VOXEL_PRESETS = {"fast": (VOXEL_DEFAULTS, build_voxel_model)}  # its defaults: toolkit.settings (PRESETS)

