"""The fast radiance field: dense voxel grids with spherical-harmonic colour, and empty-space skipping.

:class:`FastNeRFField` stores density and colour directly in two dense grids over the scene box
(DVGO / Plenoxels): a point's density is ``density_scale * softplus(d(x))`` of the trilinearly
interpolated raw density (post-activation, so surfaces can be sharper than a voxel), and its colour
``sigmoid(sum_k c_k(x) Y_k(view) / Y_0)`` of interpolated spherical-harmonic coefficients (degree 0: no
view dependence; degree 1: 4 coefficients per channel). There is no MLP: a sample costs two gathers
of 8 table rows and their scatter-add backward (see :mod:`toolkit.grid_encodings`), which is what
made it the fastest candidate on a CPU (``docs/performance.md``).

:class:`FastNeRFModel` is a :class:`~toolkit.models.RadianceFieldModel` whose sample filter is an
:class:`~toolkit.occupancy.OccupancyGrid` (box clipping and empty-space skipping); it computes the
occupied samples' densities once, uses them for early ray termination (transmittance below
``early_stop_eps``), then reads colours only for the samples that are kept and renders them
packed. Training hooks: ``before_step`` (the occupancy update, and coarse sampling while the grid
warms up), ``param_groups`` (fused Adam for the big tables) and ``extra_loss`` (a small sparsity
regulariser: without it, black haze in front of the black background keeps cells occupied).
Importing this module registers the ``"fast"`` preset (:data:`FAST_DEFAULTS`) with
:func:`toolkit.models.register_model`.
"""

from __future__ import annotations

import math
from typing import Iterable, Optional, Sequence, Union

import torch
from torch import nn
from torch.nn import functional as F

from ._checks import check_last_dims, check_nonnegative_int
from .fields import FieldOutputs
from .grid_encodings import DenseGrid
from .models import RadianceFieldModel, register_model
from .occupancy import OccupancyGrid, normalize_aabb
from .rays import RayBundle
from .rendering import RENDER_OUTPUTS, render_depth, render_opacity, render_rgb, volume_weights

__all__ = ["FastNeRFField", "FastNeRFModel", "spherical_harmonics", "build_fast_model", "FAST_DEFAULTS"]

_C0 = 0.28209479177387814
_C1 = 0.4886025119029199
_C2 = (1.0925484305920792, -1.0925484305920792, 0.31539156525252005, -1.0925484305920792, 0.5462742152960396)


def spherical_harmonics(directions: torch.Tensor, degree: int) -> torch.Tensor:
    """Real spherical-harmonic basis up to ``degree`` (0, 1 or 2) of unit ``(..., 3)`` directions.

    Returns:
        ``(..., (degree + 1)^2)`` basis values (Plenoxels' ordering and signs).

    Example:
        >>> [round(v, 4) for v in spherical_harmonics(torch.tensor([[0.0, 0.0, 1.0]]), 1).abs()[0].tolist()]
        [0.2821, 0.0, 0.4886, 0.0]
    """
    check_last_dims("directions", directions, (3,))
    if degree not in (0, 1, 2):
        raise ValueError(f"degree must be 0, 1 or 2, got {degree}")
    d = directions.float()
    x, y, z = d.unbind(-1)
    out = [torch.full_like(x, _C0)]
    if degree >= 1:
        out += [-_C1 * y, _C1 * z, -_C1 * x]
    if degree >= 2:
        out += [_C2[0] * x * y, _C2[1] * y * z, _C2[2] * (2 * z * z - x * x - y * y), _C2[3] * x * z, _C2[4] * (x * x - y * y)]
    return torch.stack(out, dim=-1)


def _resolution3(resolution: Union[int, Sequence[int]]) -> tuple[int, int, int]:
    if isinstance(resolution, int) and not isinstance(resolution, bool):
        resolution = (resolution,) * 3
    res = tuple(int(r) for r in resolution)
    if len(res) != 3 or any(r < 2 for r in res):
        raise ValueError(f"resolution must be an int >= 2 or three of them, got {resolution!r}")
    return res


class FastNeRFField(nn.Module):
    """A radiance field stored in dense voxel grids over a box: density and SH colour, no MLP.

    Args:
        aabb: the box ``[xmin, ymin, zmin, xmax, ymax, zmax]`` (world units); outside it the
            density is 0.
        resolution: grid vertices per axis (an int or three ints).
        sh_degree: 0 (diffuse colour) .. 2 (view-dependent colour).
        density_scale: ``sigma = density_scale * softplus(raw)`` (larger: faster to become opaque).
        initial_density: the density everywhere at initialisation.

    Shapes: ``positions (..., 3)`` world points and ``directions (..., 3)`` unit view directions
    -> :class:`~toolkit.fields.FieldOutputs` with ``density (...)`` (float32, finite, ``>= 0``) and
    ``rgb (..., 3)`` in ``[0, 1]``; ``field.density(positions) -> (...)``. Positions are mapped to
    ``[0, 1]^3`` by the box before the grid lookup.

    Example:
        >>> field = FastNeRFField([-1, -1, -1, 1, 1, 1], resolution=16, sh_degree=1)
        >>> out = field(torch.rand(4, 8, 3), torch.nn.functional.normalize(torch.randn(4, 8, 3), dim=-1))
        >>> out.density.shape, out.rgb.shape, field.density(torch.zeros(5, 3)).shape
        (torch.Size([4, 8]), torch.Size([4, 8, 3]), torch.Size([5]))
        >>> float(field.density(torch.tensor([[3.0, 0.0, 0.0]])).detach())   # outside the box
        0.0
    """

    def __init__(
        self,
        aabb: Sequence[float],
        resolution: Union[int, Sequence[int]] = 128,
        sh_degree: int = 1,
        density_scale: float = 25.0,
        initial_density: float = 0.01,
    ):
        super().__init__()
        if sh_degree not in (0, 1, 2):
            raise ValueError(f"sh_degree must be 0, 1 or 2, got {sh_degree}")
        if not density_scale > 0:
            raise ValueError(f"density_scale must be positive, got {density_scale}")
        if not initial_density > 0:
            raise ValueError(f"initial_density must be positive, got {initial_density}")
        self.register_buffer("aabb", normalize_aabb(aabb))
        self.resolution = _resolution3(resolution)
        self.sh_degree = sh_degree
        self.num_sh = (sh_degree + 1) ** 2
        self.density_scale = float(density_scale)
        # softplus^-1(initial_density / density_scale)
        raw0 = math.log(math.expm1(initial_density / density_scale))
        self.density_grid = DenseGrid(self.resolution, 1, init_value=raw0)
        self.color_grid = DenseGrid(self.resolution, 3 * self.num_sh)

    def _normalize(self, positions: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        check_last_dims("positions", positions, (3,))
        flat = positions.reshape(-1, 3).float()
        lo, hi = self.aabb[:3], self.aabb[3:]
        x = (flat - lo) / (hi - lo)
        inside = ((x >= 0) & (x <= 1)).all(dim=-1)
        return x, inside

    def _activate(self, raw: torch.Tensor, inside: torch.Tensor) -> torch.Tensor:
        sigma = self.density_scale * F.softplus(raw.clamp(-60.0, 60.0))
        return torch.where(inside, sigma, torch.zeros_like(sigma))

    def lookup(self, positions: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """Grid corners of flat ``(M, 3)`` world positions: ``(idx (M, 8), w (M, 8), inside (M,))``.

        Shared by :meth:`density_at` and :meth:`rgb_at`, so a sample's corners are found once.
        """
        x, inside = self._normalize(positions)
        idx, w = self.density_grid.corners(x)
        return idx, w, inside

    def density_at(self, idx: torch.Tensor, w: torch.Tensor, inside: torch.Tensor) -> torch.Tensor:
        """``(M,)`` densities from :meth:`lookup`'s corners."""
        return self._activate(self.density_grid.interpolate(idx, w)[:, 0], inside)

    def rgb_at(self, idx: torch.Tensor, w: torch.Tensor, directions: Optional[torch.Tensor]) -> torch.Tensor:
        """``(M, 3)`` colours from :meth:`lookup`'s corners and ``(M, 3)`` unit view directions."""
        coeffs = self.color_grid.interpolate(idx, w).view(-1, 3, self.num_sh)
        if self.num_sh == 1:
            return torch.sigmoid(coeffs[..., 0])
        if directions is None:
            raise ValueError("directions are required when sh_degree > 0")
        # the basis divided by Y_0, so that the DC coefficient is the logit itself (an lr of 0.1
        # moves a colour as fast as a density; with Y_0 = 0.28 colours would learn 3.5x slower)
        basis = spherical_harmonics(directions.reshape(-1, 3), self.sh_degree) / _C0
        return torch.sigmoid((coeffs * basis[:, None, :]).sum(-1))

    def density(self, positions: torch.Tensor) -> torch.Tensor:
        """Density ``(...)`` at world ``positions`` ``(..., 3)``; the colour grid is not read."""
        return self.density_at(*self.lookup(positions)).reshape(positions.shape[:-1])

    def forward(self, positions: torch.Tensor, directions: Optional[torch.Tensor] = None) -> FieldOutputs:
        lead = positions.shape[:-1]
        idx, w, inside = self.lookup(positions)
        sigma = self.density_at(idx, w, inside)
        if directions is not None:
            check_last_dims("directions", directions, (3,))
            directions = directions.expand(*lead, 3)
        rgb = self.rgb_at(idx, w, directions)
        return FieldOutputs(sigma.reshape(lead), rgb.reshape(*lead, 3))


class FastNeRFModel(RadianceFieldModel):
    """A single-pass radiance-field model whose samples are filtered by an occupancy grid.

    Same call as :class:`~toolkit.models.RadianceFieldModel`: ``model(rays, outputs=("rgb",),
    background=None, generator=None) -> dict`` of ``(N, 3)``/``(N, 1)``/``(N, S)`` tensors. A field
    without ``lookup``/``density_at``/``rgb_at`` (e.g. :class:`~toolkit.fields.NeRFField`) takes
    the generic path: sampler, occupancy filter (with early termination) and ``render_pass``.

    Args:
        field: a field with ``density()`` (e.g. :class:`FastNeRFField`).
        occupancy: the :class:`~toolkit.occupancy.OccupancyGrid`.
        num_samples: stratified samples per ray over the *clipped* interval.
        warmup_samples: samples per ray while the occupancy grid warms up (0: ``num_samples``).
        sparsity_weight: weight of the mean-opacity regulariser returned by ``extra_loss``.
        background: default background colour or ``None``.
        grid_lr_scale: lr of the grid tables relative to the trainer's lr.

    Training hooks: ``before_step(step)`` refreshes the occupancy grid; ``param_groups(lr)`` gives
    the Adam groups (fused Adam where the device supports it); ``extra_loss(outputs)`` is the
    sparsity regulariser (a scalar tensor).

    Example:
        >>> model = build_fast_model(dict(FAST_DEFAULTS, resolution=16, occupancy_resolution=8, num_samples=32))
        >>> rays = RayBundle.from_tensors(torch.tensor([[0.0, 0, -4]]).expand(6, 3), torch.tensor([[0.0, 0, 1]]).expand(6, 3), 2.0, 6.0)
        >>> out = model(rays, outputs=("rgb", "depth", "opacity"))
        >>> out["rgb"].shape, out["depth"].shape, out["opacity"].shape
        (torch.Size([6, 3]), torch.Size([6, 1]), torch.Size([6, 1]))
    """

    def __init__(self, field: nn.Module, occupancy: OccupancyGrid, num_samples: int = 256,
                 background: Optional[Iterable[float]] = None, grid_lr_scale: float = 1.0, warmup_samples: int = 0,
                 sparsity_weight: float = 0.0):
        super().__init__(field, num_samples=num_samples, sample_filter=occupancy, background=background)
        self.num_samples = num_samples
        self.warmup_samples = check_nonnegative_int("warmup_samples", warmup_samples)
        if not sparsity_weight >= 0:
            raise ValueError(f"sparsity_weight must be >= 0, got {sparsity_weight}")
        self.sparsity_weight = float(sparsity_weight)
        self._sparsity = None
        self.grid_lr_scale = float(grid_lr_scale)

    def forward(self, rays: RayBundle, outputs: Iterable[str] = ("rgb",), background=None, generator=None) -> dict:
        outputs = tuple(outputs)
        unknown = set(outputs) - set(RENDER_OUTPUTS)
        if unknown:
            raise ValueError(f"unknown outputs {sorted(unknown)}; choose from {RENDER_OUTPUTS}")
        rays = rays.flatten()
        if not all(hasattr(self.field, n) for n in ("lookup", "density_at", "rgb_at")):
            samples = self.sampler(rays, generator=generator)
            rays, samples = self.sample_filter(rays, samples, density_fn=self.field.density)
            return self.render_pass(self.field, rays, samples, outputs, background)
        return self._fused_forward(rays, outputs, background, generator)

    def _fused_forward(self, rays: RayBundle, outputs, background, generator) -> dict:
        """Clip, sample, skip empty cells, terminate early and render, touching each sample once.

        Equivalent to the generic path (sampler -> occupancy filter with early termination ->
        field on the unmasked samples -> volume rendering), but the densities of the occupied
        samples are computed once (with gradient) and reused for the early-termination test, the
        grid corners once for density and colour, and rendering runs on the kept samples packed
        to the left of ``(N, K)`` arrays (masked samples have zero density, so no weight changes).
        """
        occ: OccupancyGrid = self.sample_filter
        field = self.field
        samples = self.sampler(rays, generator=generator)  # (N, S) on [near, far]
        clipped, samples = occ(rays, samples, density_fn=None)  # clip to the box, mask empty cells
        mask = samples.mask
        N, S = mask.shape
        dev = rays.origins.device
        ray_idx, samp_idx = mask.nonzero(as_tuple=True)
        t_mid = samples.t_mids[ray_idx, samp_idx]
        delta = samples.deltas[ray_idx, samp_idx].float()
        d = clipped.directions[ray_idx]
        idx, w, inside = field.lookup(clipped.origins[ray_idx] + d * t_mid[:, None])
        sigma = field.density_at(idx, w, inside)
        slot = (torch.cumsum(mask, dim=1) - 1)[ray_idx, samp_idx]
        if occ.early_stop_eps > 0 and slot.numel():
            K = int(slot.max()) + 1
            tau = torch.zeros(N, K, device=dev).index_put((ray_idx, slot), sigma.detach().float() * delta)
            excl = torch.cat([torch.zeros_like(tau[:, :1]), torch.cumsum(tau[:, :-1], dim=-1)], dim=-1)
            keep = (excl <= -math.log(occ.early_stop_eps))[ray_idx, slot]
            if not bool(keep.all()):
                sel = keep.nonzero(as_tuple=True)[0]
                ray_idx, samp_idx, t_mid, delta, d = ray_idx[sel], samp_idx[sel], t_mid[sel], delta[sel], d[sel]
                idx, w, sigma, slot = idx[sel], w[sel], sigma[sel], slot[sel]
        K = int(slot.max()) + 1 if slot.numel() else 0

        def pack(v, width=None):
            shape = (N, K) if width is None else (N, K, width)
            return torch.zeros(shape, dtype=v.dtype, device=dev).index_put((ray_idx, slot), v)

        weights = volume_weights(pack(sigma.float()), pack(delta))
        if self.training and self.sparsity_weight > 0:
            # for extra_loss: the mean opacity of the evaluated samples (pushes unneeded density to 0)
            alpha = -torch.expm1(-(sigma.float() * delta).clamp(max=80.0))
            self._sparsity = alpha.mean() if alpha.numel() else alpha.sum()
        result = {}
        if "rgb" in outputs:
            rgb = field.rgb_at(idx, w, d).float()
            bg = background if background is not None else self.renderer.background
            result["rgb"] = render_rgb(weights, pack(rgb, 3), bg)
        if "depth" in outputs:
            result["depth"] = render_depth(weights, pack(t_mid.float()))
        if "opacity" in outputs:
            result["opacity"] = render_opacity(weights)
        if "weights" in outputs:
            full = torch.zeros(N, S, dtype=weights.dtype, device=dev)
            result["weights"] = full.index_put((ray_idx, samp_idx), weights[ray_idx, slot])
        return result

    def extra_loss(self, outputs: dict) -> torch.Tensor:
        """Training hook: ``sparsity_weight * mean(alpha)`` over the last forward's samples.

        Without it, density that the photometric loss cannot see (black haze in front of a black
        background, space no training ray crosses) stays where it started and keeps cells occupied.
        """
        reg = getattr(self, "_sparsity", None)
        self._sparsity = None
        if reg is None:
            return torch.zeros((), device=outputs["rgb"].device)
        return self.sparsity_weight * reg

    def before_step(self, step: int) -> None:
        """Training hook: refresh the occupancy grid on its schedule; coarse sampling during its warm-up."""
        warm = step <= self.sample_filter.warmup_steps
        self.sampler.num_samples = self.warmup_samples if warm and self.warmup_samples else self.num_samples
        self.sample_filter.update(step, self.field.density)

    def param_groups(self, lr: float) -> list[dict]:
        """Adam parameter groups: every table at ``lr * grid_lr_scale``, fused on CPU/CUDA."""
        params = [p for p in self.parameters() if p.requires_grad]
        fused = all(p.device.type in ("cpu", "cuda") and p.dtype == torch.float32 for p in params)
        return [{"params": params, "lr": lr * self.grid_lr_scale, "fused": fused or None}]


FAST_DEFAULTS = {
    # field
    "aabb": [-1.5, -1.5, -1.5, 1.5, 1.5, 1.5],
    "resolution": 128,
    "sh_degree": 0,
    "density_scale": 25.0,
    "initial_density": 0.01,
    # sampling and empty-space skipping
    "num_samples": 192,
    "occupancy_resolution": 64,
    "occupancy_alpha_threshold": 1e-3,
    "occupancy_decay": 0.95,
    "occupancy_update_every": 16,
    "occupancy_warmup_steps": 64,
    "warmup_samples": 48,
    "sparsity_weight": 1e-2,
    "early_stop_eps": 1e-4,
    "background": None,
    # training (read by toolkit.pipelines.train_nerf)
    "batch_rays": 4096,
    "lr": 0.1,
    "lr_final": 0.01,
}


def build_fast_model(cfg: dict) -> FastNeRFModel:
    """Build the ``"fast"`` preset from a config dict (missing keys take :data:`FAST_DEFAULTS`).

    Example:
        >>> m = build_fast_model({"resolution": 8, "occupancy_resolution": 4})
        >>> m.field.resolution, m.sample_filter.resolution
        ((8, 8, 8), 4)
    """
    cfg = dict(FAST_DEFAULTS, **{k: v for k, v in cfg.items() if k != "model"})
    check_nonnegative_int("num_samples", cfg["num_samples"])
    field = FastNeRFField(cfg["aabb"], cfg["resolution"], cfg["sh_degree"], cfg["density_scale"], cfg["initial_density"])
    box = normalize_aabb(cfg["aabb"])
    # the typical sample spacing: the box diagonal over the samples (an upper bound on a ray's step)
    step = float((box[3:] - box[:3]).norm()) / max(cfg["num_samples"], 1)
    occ = OccupancyGrid(cfg["aabb"], cfg["occupancy_resolution"], step_size=step,
                        alpha_threshold=cfg["occupancy_alpha_threshold"], decay=cfg["occupancy_decay"],
                        update_every=cfg["occupancy_update_every"],
                        warmup_steps=cfg["occupancy_warmup_steps"], early_stop_eps=cfg["early_stop_eps"])
    return FastNeRFModel(field, occ, num_samples=cfg["num_samples"], background=cfg.get("background"),
                         warmup_samples=cfg["warmup_samples"], sparsity_weight=cfg["sparsity_weight"])


register_model("fast", FAST_DEFAULTS, build_fast_model)
