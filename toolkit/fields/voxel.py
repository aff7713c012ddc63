"""A radiance field stored in dense voxel grids over the scene box (DVGO / Plenoxels): :class:`VoxelField`.

A point's density is ``density_scale * softplus(d(x))`` of the trilinearly interpolated raw density
(post-activation, so surfaces can be sharper than a voxel), and its colour
``sigmoid(sum_k c_k(x) Y_k(view) / Y_0)`` of interpolated spherical-harmonic coefficients (degree 0: no
view dependence; degree 1: 4 coefficients per channel). There is no MLP: a sample costs two gathers
of 8 table rows and their scatter-add backward, which is why it is the fast candidate on a CPU
(``docs/performance.md``). It also answers :meth:`VoxelField.lookup` / ``density_at`` / ``rgb_at``,
so a model can find a sample's grid corners once and read density and colour from them.
"""

from __future__ import annotations

import math
from typing import Optional, Sequence, Union

import torch
from torch import nn
from torch.nn import functional as F

from .._checks import check_aabb, check_last_dims
from ..encodings import SH_C0, DenseGrid, grid_corners, spherical_harmonics
from ..kernels_sampling import grid_corners3
from .base import FieldOutputs

__all__ = ["VoxelField", "resolution3"]


def resolution3(resolution: Union[int, Sequence[int]]) -> tuple[int, int, int]:
    """A grid's vertices per axis as three ints ``>= 2``, from one int (every axis) or three.

    Example:
        >>> resolution3(16), resolution3([8, 16, 32])
        ((16, 16, 16), (8, 16, 32))
    """
    if isinstance(resolution, int) and not isinstance(resolution, bool):
        resolution = (resolution,) * 3
    res = tuple(int(r) for r in resolution)
    if len(res) != 3 or any(r < 2 for r in res):
        raise ValueError(f"resolution must be an int >= 2 or three of them, got {resolution!r}")
    return res


def _remap_table(table: torch.Tensor, old_box: torch.Tensor, old_res: tuple, box: torch.Tensor, res: tuple,
                 chunk: int = 2 ** 18) -> torch.Tensor:
    """A ``(prod(old_res), C)`` grid table over ``old_box`` resampled (trilinear) onto ``res`` vertices over ``box``."""
    if table.shape[0] != math.prod(old_res):
        raise ValueError(f"remap takes ({math.prod(old_res)}, C) tables, got {tuple(table.shape)}")
    axes = [torch.linspace(float(box[i]), float(box[i + 3]), res[i], dtype=torch.float64, device=box.device) for i in range(3)]
    old_lo, old_hi = old_box[:3].double(), old_box[3:].double()
    out = table.new_empty(math.prod(res), table.shape[1])
    flat = torch.arange(math.prod(res), device=table.device)
    for start in range(0, flat.numel(), chunk):
        ids = flat[start:start + chunk]
        ijk = torch.stack([ids // (res[1] * res[2]), (ids // res[2]) % res[1], ids % res[2]], dim=-1)
        world = torch.stack([axes[a][ijk[:, a]] for a in range(3)], dim=-1)
        idx, w = grid_corners((world - old_lo) / (old_hi - old_lo), old_res)
        rows = table.index_select(0, idx.reshape(-1)).view(*idx.shape, table.shape[1])
        out[start:start + chunk] = (w.to(table.dtype)[..., None] * rows).sum(1)
    return out


class VoxelField(nn.Module):
    """A radiance field stored in dense voxel grids over a box: density and SH colour, no MLP.

    Args:
        aabb: the box ``[xmin, ymin, zmin, xmax, ymax, zmax]`` (world units); outside it the
            density is 0.
        resolution: grid vertices per axis (an int or three ints).
        sh_degree: 0 (diffuse colour) .. 2 (view-dependent colour).
        density_scale: ``sigma = density_scale * softplus(raw)`` (larger: faster to become opaque).
        initial_density: the density everywhere at initialisation.
        view_sh_degree: 0, or 1 .. 2 with ``sh_degree=0``: the view-dependent part of the colour
            (the SH bands above the diffuse one) in a grid of its own of ``view_resolution``
            vertices per axis over the same box, zero at the start (the field starts diffuse).
            :meth:`forward` adds it per sample; :class:`~toolkit.models.voxel.VoxelModel` once per
            ray (deferred shading), so view dependence costs a lookup a ray, not one a sample.
        view_resolution: vertices per axis of that grid (an int or three ints); it keeps them when
            the other grids are upsampled, and moves with the box.

    Shapes: ``positions (..., 3)`` world points and ``directions (..., 3)`` unit view directions
    -> :class:`~toolkit.fields.FieldOutputs` with ``density (...)`` (float32, finite, ``>= 0``) and
    ``rgb (..., 3)`` in ``[0, 1]``; ``field.density(positions) -> (...)``. Positions are mapped to
    ``[0, 1]^3`` by the box before the grid lookup.

    Example:
        >>> field = VoxelField([-1, -1, -1, 1, 1, 1], resolution=16, sh_degree=1)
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
        view_sh_degree: int = 0,
        view_resolution: Union[int, Sequence[int]] = 32,
    ):
        super().__init__()
        if sh_degree not in (0, 1, 2):
            raise ValueError(f"sh_degree must be 0, 1 or 2, got {sh_degree}")
        if view_sh_degree not in (0, 1, 2):
            raise ValueError(f"view_sh_degree must be 0, 1 or 2, got {view_sh_degree}")
        if view_sh_degree and sh_degree:
            raise ValueError("view_sh_degree needs sh_degree=0 (the view-dependent bands live in one grid or the other)")
        if not density_scale > 0:
            raise ValueError(f"density_scale must be positive, got {density_scale}")
        if not initial_density > 0:
            raise ValueError(f"initial_density must be positive, got {initial_density}")
        self.register_buffer("aabb", check_aabb(aabb))
        self.resolution = resolution3(resolution)
        self.sh_degree = sh_degree
        self.num_sh = (sh_degree + 1) ** 2
        self.density_scale = float(density_scale)
        # softplus^-1(initial_density / density_scale)
        raw0 = math.log(math.expm1(initial_density / density_scale))
        self.density_grid = DenseGrid(self.resolution, 1, init_value=raw0)
        self.color_grid = DenseGrid(self.resolution, 3 * self.num_sh)
        self.view_sh_degree = int(view_sh_degree)
        self.view_grid = (DenseGrid(resolution3(view_resolution), 3 * ((view_sh_degree + 1) ** 2 - 1))
                          if view_sh_degree else None)
        # the grids' vertex counts, in the state dict: a checkpoint of a resampled field loads into a
        # field built at its starting box and resolution (see _load_from_state_dict)
        self.register_buffer("grid_resolution", torch.tensor(self.resolution))

    @torch.no_grad()
    def resampled_grids(self, aabb: Optional[Sequence[float]] = None) -> list:
        """The grids :meth:`resample` onto ``aabb`` replaces: density and colour always, the view grid
        only when the box moves (it keeps its vertex count through an upsample).

        Example:
            >>> f = VoxelField([-1, -1, -1, 1, 1, 1], resolution=4, sh_degree=0, view_sh_degree=1, view_resolution=2)
            >>> len(f.resampled_grids()), len(f.resampled_grids([-1, -1, -1, 1, 1, 1])), len(f.resampled_grids([0, -1, -1, 1, 1, 1]))
            (2, 2, 3)
        """
        grids = [self.density_grid, self.color_grid]
        if self.view_grid is not None and aabb is not None and not torch.equal(check_aabb(aabb).to(self.aabb), self.aabb):
            grids.append(self.view_grid)
        return grids

    def resample(self, aabb: Optional[Sequence[float]] = None, resolution: Union[int, Sequence[int], None] = None,
                 chunk: int = 2 ** 18):
        """Move the grids onto a new box and/or resolution, keeping the field they hold (trilinear).

        Coarse-to-fine training (DVGO, Plenoxels) and shrinking the box onto the occupied region
        are both this one operation. The parameters stay the same objects (an optimiser keeps
        holding them); their contents are swapped for the new tables. Raw values are interpolated, so a vertex of the new
        grid gets the field's raw density and colour coefficients at its place (outside the old box:
        those of the nearest boundary point).

        Returns:
            ``remap(table) -> table``: the same resampling for any ``(T_old, C)`` tensor laid out
            like the old grids, e.g. an optimiser's moments.

        Example:
            >>> f = VoxelField([-1, -1, -1, 1, 1, 1], resolution=5)
            >>> with torch.no_grad():
            ...     _ = f.density_grid.table.copy_(torch.linspace(-1, 1, 5).repeat_interleave(25)[:, None])  # raw = x
            >>> remap = f.resample([0, -1, -1, 1, 1, 1], (3, 4, 4))
            >>> f.resolution, f.density_grid.table.shape, f.density_grid.table[::16, 0].tolist()
            ((3, 4, 4), torch.Size([48, 1]), [0.0, 0.5, 1.0])
        """
        box = self.aabb if aabb is None else check_aabb(aabb).to(self.aabb)
        res = self.resolution if resolution is None else resolution3(resolution)
        old_box, old_res = self.aabb.clone(), self.resolution

        def remap(table: torch.Tensor) -> torch.Tensor:
            return _remap_table(table, old_box, old_res, box, res, chunk)

        for grid in self.resampled_grids(aabb):
            grid_res = grid.resolution if grid is self.view_grid else res  # the view grid keeps its vertices
            # swapped, not .data-assigned: the parameter stays the object an optimiser holds, while
            # autograd sees a new leaf (a graph still alive keeps the old shape's gradient node)
            new = nn.Parameter(_remap_table(grid.table.detach(), old_box, grid.resolution, box, grid_res, chunk),
                               grid.table.requires_grad)
            try:
                torch.utils.swap_tensors(grid.table, new)
            except RuntimeError as e:
                raise RuntimeError("VoxelField.resample: the tables are still held elsewhere (an autograd graph "
                                   "not yet back-propagated, or a reference of your own); drop it first") from e
            grid.resolution = grid_res
        self.resolution = res
        self.grid_resolution = torch.tensor(res, device=self.grid_resolution.device)
        self.aabb.copy_(box)
        return remap

    def _load_from_state_dict(self, state_dict, prefix, local_metadata, strict, missing_keys, unexpected_keys, error_msgs):
        # a resampled field's checkpoint: take its box and resolution first, then load its tables
        key = prefix + "grid_resolution"
        if key not in state_dict:  # written before grids could be resampled: the build's resolution
            state_dict[key] = self.grid_resolution.clone()
        res = tuple(int(r) for r in state_dict[key].tolist())
        box = state_dict.get(prefix + "aabb")
        if res != self.resolution or (box is not None and not torch.equal(box.to(self.aabb), self.aabb)):
            self.resample(box, res)
        super()._load_from_state_dict(state_dict, prefix, local_metadata, strict, missing_keys, unexpected_keys, error_msgs)

    def _normalize(self, positions: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        check_last_dims("positions", positions, (3,))
        flat = positions.reshape(-1, 3)
        flat = flat if flat.dtype == torch.float64 else flat.float()
        lo, hi = self.aabb[:3].to(flat.dtype), self.aabb[3:].to(flat.dtype)
        x = (flat - lo) / (hi - lo)
        inside = ((x >= 0) & (x <= 1)).all(dim=-1)
        return x, inside

    def _activate(self, raw: torch.Tensor, inside: torch.Tensor) -> torch.Tensor:
        sigma = self.density_scale * F.softplus(raw.clamp(-60.0, 60.0))
        return torch.where(inside, sigma, torch.zeros_like(sigma))

    def lookup(self, positions: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """Grid corners of flat ``(M, 3)`` world positions: ``(idx (M, 8), w (M, 8), inside (M,))``.

        Shared by :meth:`density_at` and :meth:`rgb_at`, so a sample's corners are found once.
        Positions that need no gradient go through one fused kernel (box mapping and corners:
        :func:`toolkit.kernels_sampling.grid_corners3`) where the fused path runs.
        """
        check_last_dims("positions", positions, (3,))
        flat = positions.reshape(-1, 3)
        fused = grid_corners3(flat if flat.dtype == torch.float64 else flat.float(), self.density_grid.resolution, self.aabb)
        if fused is not None:
            return fused
        x, inside = self._normalize(positions)
        idx, w = self.density_grid.corners(x)
        return idx, w, inside

    def density_at(self, idx: torch.Tensor, w: torch.Tensor, inside: torch.Tensor) -> torch.Tensor:
        """``(M,)`` densities from :meth:`lookup`'s corners."""
        return self._activate(self.density_grid.interpolate(idx, w)[:, 0], inside)

    def rgb_at(self, idx: torch.Tensor, w: torch.Tensor, directions: Optional[torch.Tensor]) -> torch.Tensor:
        """``(M, 3)`` colours from :meth:`lookup`'s corners and ``(M, 3)`` unit view directions.

        With a view grid (``view_sh_degree > 0``) this is the diffuse colour only: the view-dependent
        part is :meth:`view_logits`, added by the caller where it chooses (per sample in
        :meth:`forward`; once per ray by :class:`~toolkit.models.voxel.VoxelModel`).
        """
        coeffs = self.color_grid.interpolate(idx, w).view(-1, 3, self.num_sh)
        if self.num_sh == 1:
            return torch.sigmoid(coeffs[..., 0])
        if directions is None:
            raise ValueError("directions are required when sh_degree > 0")
        # the basis divided by Y_0, so that the DC coefficient is the logit itself: an lr moves a
        # colour as fast as a density (with the plain basis, a colour's steps would be Y_0 times smaller)
        basis = spherical_harmonics(directions.reshape(-1, 3), self.sh_degree) / SH_C0
        return torch.sigmoid((coeffs * basis[:, None, :]).sum(-1))

    def view_logits(self, positions: torch.Tensor, directions: torch.Tensor) -> torch.Tensor:
        """``(M, 3)`` view-dependent colour logits at ``(M, 3)`` world points seen along ``(M, 3)`` unit directions.

        The view grid's SH bands 1 .. ``view_sh_degree`` (the colour grid's basis scaling), to be
        added to the diffuse logit; zeros without a view grid.
        """
        if self.view_grid is None:
            return positions.new_zeros(positions.shape[0], 3)
        x, _ = self._normalize(positions)
        basis = spherical_harmonics(directions.reshape(-1, 3), self.view_sh_degree)[:, 1:] / SH_C0
        coeffs = self.view_grid.interpolate(*self.view_grid.corners(x)).view(-1, 3, basis.shape[1])
        return (coeffs * basis[:, None, :]).sum(-1)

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
        if self.view_grid is not None:
            if directions is None:
                raise ValueError("directions are required when view_sh_degree > 0")
            rgb = torch.sigmoid(torch.logit(rgb) + self.view_logits(positions.reshape(-1, 3), directions.reshape(-1, 3)))
        return FieldOutputs(sigma.reshape(lead), rgb.reshape(*lead, 3))
