"""Fields: the shared :class:`MLP`, the 2D :class:`NeuralField2D`, :class:`NeRFField` and :class:`VoxelField`.

The 2D field and the NeRF share the encoding and the MLP: the 2D case is the same kind of network
with a 2D input and no renderer. A radiance field answers ``field(positions, directions)`` with a
:class:`FieldOutputs` (density and colour per point) and ``field.density(positions)`` with the
density alone (what occupancy grids and the coarse-only passes need: no colour head is run).

:class:`VoxelField` stores density and colour directly in two dense grids over the scene box
(DVGO / Plenoxels): a point's density is ``density_scale * softplus(d(x))`` of the trilinearly
interpolated raw density (post-activation, so surfaces can be sharper than a voxel), and its colour
``sigmoid(sum_k c_k(x) Y_k(view) / Y_0)`` of interpolated spherical-harmonic coefficients (degree 0: no
view dependence; degree 1: 4 coefficients per channel). There is no MLP: a sample costs two gathers
of 8 table rows and their scatter-add backward, which made it the fastest candidate on a CPU
(``docs/performance.md``). It also answers :meth:`VoxelField.lookup` / ``density_at`` / ``rgb_at``,
so a model can find a sample's grid corners once and read density and colour from them.
"""

from __future__ import annotations

import math
from typing import NamedTuple, Optional, Sequence, Union

import torch
from torch import nn
from torch.nn import functional as F

from ._checks import check_aabb, check_last_dims, check_nonnegative_int, check_positive_int, check_positive_number
from .encodings import _C0, DenseGrid, SinusoidalEncoding, grid_corners, spherical_harmonics
from .rendering import volume_weights

__all__ = ["MLP", "NeuralField2D", "FieldOutputs", "NeRFField", "VoxelField", "DirectionalBackground", "GroundBackground",
           "ContractedBackground", "contract", "get_density_activation", "field_frame", "BACKGROUND_MODELS", "BACKGROUND_DEFAULTS",
           "background_field"]

#: what a model may put outside its scene box (``background_model``): nothing (a colour), a colour by
#: direction, the floor plane + a colour by direction, a contracted 3D outside, or the contracted
#: outside ended by the floor plane (a capture on a floor: what ``toolkit capture`` asks for)
BACKGROUND_MODELS = ("none", "directional", "ground", "contracted", "room")

#: the background settings every preset takes (:func:`background_field` reads them), declared in
#: :mod:`toolkit.settings` with the others
from .settings import BACKGROUND_DEFAULTS  # noqa: E402


class MLP(nn.Module):
    """``depth`` hidden ``Linear + ReLU`` layers of ``width``, with optional input skips and output layer.

    Args:
        in_dim: input channels.
        width: hidden channels.
        depth: number of hidden layers (``>= 1``).
        out_dim: if given, a final ``Linear(width, out_dim)`` (no activation).
        skips: hidden-layer indices whose input is ``cat([h, x])`` (NeRF: ``(4,)``).

    Shapes: ``(..., in_dim) -> (..., out_dim or width)``.

    Example:
        >>> mlp = MLP(63, 256, 8, skips=(4,))
        >>> mlp(torch.rand(10, 63)).shape, mlp.layers[4].in_features
        (torch.Size([10, 256]), 319)
    """

    def __init__(self, in_dim: int, width: int, depth: int, out_dim: Optional[int] = None, skips: Sequence[int] = ()):
        super().__init__()
        check_positive_int("in_dim", in_dim)
        check_positive_int("width", width)
        check_positive_int("depth", depth)
        self.skips = tuple(skips)
        for s in self.skips:
            if not 0 < s < depth:
                raise ValueError(f"skip layer {s} must lie in 1..{depth - 1}")
        self.layers = nn.ModuleList(
            nn.Linear((in_dim if i == 0 else width) + (in_dim if i in self.skips else 0), width) for i in range(depth)
        )
        self.out = nn.Linear(width, out_dim) if out_dim is not None else None
        self.out_dim = out_dim if out_dim is not None else width

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        h = x
        for i, layer in enumerate(self.layers):
            if i in self.skips:
                h = torch.cat([h, x], dim=-1)
            h = F.relu(layer(h))
        return self.out(h) if self.out is not None else h


class NeuralField2D(nn.Module):
    """A 2D neural field: pixel coordinates in ``[0, 1]^2`` to RGB in ``[0, 1]``.

    ``sigmoid(MLP(encoding(uv)))`` with ``num_layers`` linear layers in all (CS180: PE with L=10,
    width 256, 4 layers). Pass ``encoding=`` any module with an ``out_dim`` (e.g. a grid encoding)
    to replace the sinusoidal one.

    Args:
        num_frequencies: ``L`` of the default sinusoidal encoding.
        width: hidden width.
        num_layers: linear layers including the output layer (``>= 2``).
        encoding: optional encoding module ``(..., 2) -> (..., out_dim)``.

    Shapes: ``(..., 2) -> (..., 3)``.

    Example:
        >>> field = NeuralField2D(num_frequencies=10, width=64)
        >>> field.encoding.out_dim, field(torch.rand(7, 2)).shape
        (42, torch.Size([7, 3]))
    """

    def __init__(self, num_frequencies: int = 10, width: int = 256, num_layers: int = 4, encoding: Optional[nn.Module] = None, out_dim: int = 3):
        super().__init__()
        if num_layers < 2:
            raise ValueError(f"num_layers must be >= 2, got {num_layers}")
        self.encoding = encoding if encoding is not None else SinusoidalEncoding(2, num_frequencies)
        self.mlp = MLP(self.encoding.out_dim, width, num_layers - 1, out_dim=out_dim)

    def forward(self, uv: torch.Tensor) -> torch.Tensor:
        check_last_dims("uv", uv, (2,))
        return torch.sigmoid(self.mlp(self.encoding(uv)))


class FieldOutputs(NamedTuple):
    """What a radiance field returns per point: ``density`` ``(...)`` and ``rgb`` ``(..., 3)``.

    Example:
        >>> out = FieldOutputs(torch.zeros(4, 8), torch.zeros(4, 8, 3))
        >>> out.density.shape, out.rgb.shape
        (torch.Size([4, 8]), torch.Size([4, 8, 3]))
    """

    density: torch.Tensor
    rgb: torch.Tensor


def get_density_activation(name: str):
    """The density nonlinearity by name: ``"relu"`` or ``"softplus"`` (both non-negative).

    Example:
        >>> get_density_activation("relu")(torch.tensor([-1.0, 2.0]))
        tensor([0., 2.])
    """
    if name == "relu":
        return F.relu
    if name == "softplus":
        return F.softplus
    raise ValueError(f"density activation must be 'relu' or 'softplus', got {name!r}")


def field_frame(aabb, extent: Optional[float]) -> tuple[tuple[float, float, float], float]:
    """The ``(center, scale)`` of a network frame in which the scene box ``aabb`` spans ``extent``.

    The box's centre goes to the origin and its largest half-width to ``extent``: an MLP's
    positional encoding and density then see every scene at the size the network was tuned on.
    ``extent=None`` keeps world units.

    Example:
        >>> field_frame([-1.5, -1.5, -1.5, 1.5, 1.5, 1.5], 1.5)   # Lego's box: world units
        ((0.0, 0.0, 0.0), 1.0)
        >>> field_frame([0.0, 0.0, 0.0, 0.5, 0.25, 0.125], 1.5)   # a capture in metres
        ((0.25, 0.125, 0.0625), 6.0)
    """
    if extent is None:
        return (0.0, 0.0, 0.0), 1.0
    extent = float(extent)
    if not (math.isfinite(extent) and extent > 0):
        raise ValueError(f"field_extent must be a number > 0 or null, got {extent!r}")
    check_aabb(aabb)
    box = [float(v) for v in torch.as_tensor(aabb, dtype=torch.float64).flatten()]
    center = tuple((lo + hi) / 2 for lo, hi in zip(box[:3], box[3:]))
    half = max(hi - lo for lo, hi in zip(box[:3], box[3:])) / 2
    return center, extent / half


class NeRFField(nn.Module):
    """NeRF's radiance MLP: position (and view direction) to density and colour.

    ``PE_L(x)`` -> ``depth`` layers of ``width`` (input re-injected at ``skips``) -> density head
    (ReLU or softplus) and a feature vector; colour = ``sigmoid`` of a ``width/2`` layer on the
    feature, concatenated with ``PE_Ldir(d)`` when ``view_dependent``. With ``view_dependent=False``
    the direction is ignored and never encoded.

    Args:
        position_frequencies: ``L`` for positions (10).
        direction_frequencies: ``L`` for directions (4).
        width, depth, skips: the trunk (256, 8, ``(4,)``).
        density_activation: ``"relu"`` or ``"softplus"``.
        view_dependent: condition colour on the view direction.
        center, scale: the network's own frame: it encodes ``(x - center) * scale`` and returns
            ``scale`` times its density, so that density stays per world unit (the defaults: world
            units). A scene of any size then looks to the network like one of the size it was tuned
            on: the same field in a world ``k`` times larger, with ``scale / k``, renders the same
            colours and ``k`` times the depth (:func:`field_frame` gives the frame of a scene box).

    Shapes: ``positions (..., 3)``, ``directions (..., 3)`` (unit) ->
    :class:`FieldOutputs` with ``density (...)`` and ``rgb (..., 3)``.

    Example:
        >>> field = NeRFField(width=32, depth=4, skips=(2,))
        >>> out = field(torch.rand(4, 16, 3), torch.nn.functional.normalize(torch.rand(4, 16, 3), dim=-1))
        >>> out.density.shape, out.rgb.shape, field.density(torch.rand(5, 3)).shape
        (torch.Size([4, 16]), torch.Size([4, 16, 3]), torch.Size([5]))
    """

    def __init__(
        self,
        position_frequencies: int = 10,
        direction_frequencies: int = 4,
        width: int = 256,
        depth: int = 8,
        skips: Sequence[int] = (4,),
        density_activation: str = "relu",
        view_dependent: bool = True,
        center: Sequence[float] = (0.0, 0.0, 0.0),
        scale: float = 1.0,
    ):
        super().__init__()
        center = tuple(float(c) for c in center)
        if len(center) != 3 or not all(math.isfinite(c) for c in center):
            raise ValueError(f"center must be three finite numbers, got {center!r}")
        if not (math.isfinite(float(scale)) and float(scale) > 0):
            raise ValueError(f"scale must be a finite number > 0, got {scale!r}")
        # plain numbers, not buffers: the frame comes from the config, and older checkpoints load as they are
        self.center, self.scale = center, float(scale)
        self.position_encoding = SinusoidalEncoding(3, position_frequencies)
        self.trunk = MLP(self.position_encoding.out_dim, width, depth, skips=skips)
        self.density_head = nn.Linear(width, 1)
        # a small positive bias keeps a ReLU density alive at initialisation (a dead ReLU has no gradient)
        nn.init.constant_(self.density_head.bias, 0.1)
        self._density_act = get_density_activation(density_activation)
        self.view_dependent = view_dependent
        half = max(width // 2, 1)
        if view_dependent:
            self.direction_encoding = SinusoidalEncoding(3, direction_frequencies)
            self.feature = nn.Linear(width, width)
            self.color_hidden = nn.Linear(width + self.direction_encoding.out_dim, half)
        else:
            self.direction_encoding = None
            self.feature = None
            self.color_hidden = nn.Linear(width, half)
        self.color_out = nn.Linear(half, 3)

    def _trunk(self, positions: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        check_last_dims("positions", positions, (3,))
        if self.center != (0.0, 0.0, 0.0) or self.scale != 1.0:
            positions = (positions - positions.new_tensor(self.center)) * self.scale
        h = self.trunk(self.position_encoding(positions))
        sigma = self._density_act(self.density_head(h))[..., 0]
        return h, sigma * self.scale if self.scale != 1.0 else sigma

    def density(self, positions: torch.Tensor) -> torch.Tensor:
        """Density ``(...)`` at ``positions`` ``(..., 3)``; the colour branch is not run."""
        return self._trunk(positions)[1]

    def forward(self, positions: torch.Tensor, directions: Optional[torch.Tensor] = None) -> FieldOutputs:
        h, sigma = self._trunk(positions)
        if self.view_dependent:
            if directions is None:
                raise ValueError("directions are required by a view-dependent field")
            check_last_dims("directions", directions, (3,))
            directions = directions.expand(*positions.shape[:-1], 3)
            c = torch.cat([self.feature(h), self.direction_encoding(directions)], dim=-1)
        else:
            c = h
        rgb = torch.sigmoid(self.color_out(F.relu(self.color_hidden(c))))
        return FieldOutputs(sigma, rgb)


def _resolution3(resolution: Union[int, Sequence[int]]) -> tuple[int, int, int]:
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
        self.resolution = _resolution3(resolution)
        self.sh_degree = sh_degree
        self.num_sh = (sh_degree + 1) ** 2
        self.density_scale = float(density_scale)
        # softplus^-1(initial_density / density_scale)
        raw0 = math.log(math.expm1(initial_density / density_scale))
        self.density_grid = DenseGrid(self.resolution, 1, init_value=raw0)
        self.color_grid = DenseGrid(self.resolution, 3 * self.num_sh)
        self.view_sh_degree = int(view_sh_degree)
        self.view_grid = (DenseGrid(_resolution3(view_resolution), 3 * ((view_sh_degree + 1) ** 2 - 1))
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
        res = self.resolution if resolution is None else _resolution3(resolution)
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
        """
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
        # the basis divided by Y_0, so that the DC coefficient is the logit itself (an lr of 0.1
        # moves a colour as fast as a density; with Y_0 = 0.28 colours would learn 3.5x slower)
        basis = spherical_harmonics(directions.reshape(-1, 3), self.sh_degree) / _C0
        return torch.sigmoid((coeffs * basis[:, None, :]).sum(-1))

    def view_logits(self, positions: torch.Tensor, directions: torch.Tensor) -> torch.Tensor:
        """``(M, 3)`` view-dependent colour logits at ``(M, 3)`` world points seen along ``(M, 3)`` unit directions.

        The view grid's SH bands 1 .. ``view_sh_degree`` (the colour grid's basis scaling), to be
        added to the diffuse logit; zeros without a view grid.
        """
        if self.view_grid is None:
            return positions.new_zeros(positions.shape[0], 3)
        x, _ = self._normalize(positions)
        basis = spherical_harmonics(directions.reshape(-1, 3), self.view_sh_degree)[:, 1:] / _C0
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


def _flat_rays(directions: torch.Tensor, origins: Optional[torch.Tensor], who: str):
    """``(lead shape, (N, 3) float directions, (N, 3) float origins)`` of a background field's rays."""
    check_last_dims("directions", directions, (3,))
    if origins is None:
        raise ValueError(f"{who} needs the rays' origins")
    check_last_dims("origins", origins, (3,))
    d = directions.reshape(-1, 3).float()
    return directions.shape[:-1], d, origins.reshape(-1, 3).float().expand_as(d)


class DirectionalBackground(nn.Module):
    """What lies outside the scene box, as a colour by view direction: a learned environment map.

    A real capture sees the floor and the room beyond any box; with nothing to explain them, a
    field fills the box with floaters. This field gives each ray a colour ``sigmoid(g(u, v))`` of a
    bilinear ``(H, W)`` grid over the direction's equirectangular coordinates (azimuth about
    ``up``, elevation), blended behind the box's content by the remaining transmittance (see
    :func:`toolkit.rendering.render_rgb`'s per-ray background). It costs one 4-row gather a ray.

    Args:
        resolution: ``(H, W)`` grid vertices (elevation, azimuth).
        up: the world's up axis (``(0, 0, 1)``: a tag lying on the floor; Lego's z is up too).

    Shapes: ``directions (..., 3)`` unit vectors -> ``(..., 3)`` colours in ``[0, 1]``.

    Example:
        >>> bg = DirectionalBackground((8, 16))
        >>> bg(torch.nn.functional.normalize(torch.randn(5, 3), dim=-1)).shape
        torch.Size([5, 3])
    """

    def __init__(self, resolution: Sequence[int] = (64, 128), up: Sequence[float] = (0.0, 0.0, 1.0)):
        super().__init__()
        res = tuple(int(r) for r in resolution)
        if len(res) != 2 or any(r < 2 for r in res):
            raise ValueError(f"resolution must be two ints >= 2, got {resolution!r}")
        up_t = torch.as_tensor(up, dtype=torch.float32)
        if up_t.shape != (3,) or not bool(torch.isfinite(up_t).all()) or float(up_t.norm()) == 0:
            raise ValueError(f"up must be a non-zero 3-vector, got {up!r}")
        up_t = up_t / up_t.norm()
        # an orthonormal frame (e1, e2, up) for the azimuth
        helper = torch.tensor([1.0, 0.0, 0.0]) if abs(float(up_t[0])) < 0.9 else torch.tensor([0.0, 1.0, 0.0])
        e1 = F.normalize(helper - (helper @ up_t) * up_t, dim=0)
        self.register_buffer("frame", torch.stack([e1, torch.linalg.cross(up_t, e1), up_t]), persistent=False)
        self.resolution = res
        self.grid = DenseGrid(res, 3)

    def forward(self, directions: torch.Tensor, origins: Optional[torch.Tensor] = None) -> torch.Tensor:
        """Colours ``(..., 3)`` of unit ``directions`` ``(..., 3)`` (``origins`` are not needed: the map is at infinity)."""
        check_last_dims("directions", directions, (3,))
        lead = directions.shape[:-1]
        d = F.normalize(directions.reshape(-1, 3).float(), dim=-1) @ self.frame.T
        # azimuth and elevation by atan2 on inputs kept off (0, 0): at the poles (straight up or
        # down) asin's and atan2's gradients are infinite or NaN, and pose refinement reads them
        h2 = d[:, 0] ** 2 + d[:, 1] ** 2
        off_pole = h2 > 1e-12
        u = torch.atan2(torch.where(off_pole, d[:, 1], torch.zeros_like(h2)),
                        torch.where(off_pole, d[:, 0], torch.ones_like(h2))) / (2 * math.pi) + 0.5
        elevation = torch.atan2(d[:, 2], torch.where(off_pole, h2, torch.ones_like(h2)).sqrt())
        v = torch.where(off_pole, elevation, torch.sign(d[:, 2]) * (math.pi / 2)) / math.pi + 0.5
        return torch.sigmoid(self.grid(torch.stack([v, u], dim=-1))).reshape(*lead, 3)


class GroundBackground(nn.Module):
    """What lies outside the scene box of a capture on a floor: the ground plane, and the room as a colour by direction.

    A capture's world frame is the tag's, so the floor the object stands on is the plane ``z = 0``.
    A ray that goes down meets it at ``o + t d``; its colour there is ``sigmoid(g(q))`` of a bilinear
    ``R x R`` grid over the plane, contracted around the box (mip-NeRF 360's contraction in 2D:
    ``q = p`` inside the box's footprint, ``q = (2 - 1/r) p / r`` beyond, with ``p`` the hit point
    relative to the box's centre in units of its half side and ``r = |p|_inf``), so the grid is
    fine near the object and coarse far away, and the whole infinite floor fits. Unlike a colour
    by direction, the floor seen from many places stays one floor (parallax). Rays that go up (or
    run parallel to the floor) take the colour of a :class:`DirectionalBackground`.

    A real floor is glossy: varnished wood shows the room's lights in a sheen that moves with the
    camera, which a texture cannot hold (it keeps the floor's mean look). With
    ``reflection_resolution > 0`` the floor's colour logit gets a reflection term
    ``k(q) * m(r)``: ``m`` a bilinear map of what the floor reflects by the mirrored view direction
    ``r = (dx, dy, -dz)`` (a ``reflection_resolution``-square grid over the stereographic projection
    of the upper hemisphere, ``(rx, ry) / (1 + rz)`` in the unit disk; zero at the start), ``k`` a
    ``gloss_resolution``-square grid of how glossy the floor is where the ray meets it (over the
    texture's contracted square, 1 at the start: a printed page can turn it off). One map serves
    every point of the floor, so the sheen seen in one photo predicts it in the next (Ref-NeRF
    parametrises view dependence by the reflected direction for the same reason).
    :meth:`floor_logits` gives the texture's logit and the term, which :class:`ContractedBackground`
    adds to the colour of every ray that ends on the floor.

    Args:
        aabb: the scene box ``[xmin, ymin, zmin, xmax, ymax, zmax]`` (world units, z up).
        resolution: grid vertices per side of the plane's contracted square.
        sky_resolution: ``(H, W)`` of the directional map for rays that do not meet the floor.
        height: the floor's ``z`` (0: the tag's plane).
        reflection_resolution: vertices per side of the reflection map ``m`` (0: a matte floor, no
            reflection term).
        gloss_resolution: vertices per side of the gloss grid ``k``.
        reflection_lr_scale: the map's table is read times this factor, so that Adam (whose steps do
            not depend on a gradient's scale) moves ``m`` at this fraction of its group's lr; the
            table starts at zero, so nothing else changes.

    Shapes: ``directions (..., 3)`` and ``origins (..., 3)`` -> ``(..., 3)`` colours in ``[0, 1]``.

    Example:
        >>> bg = GroundBackground([-1, -1, 0, 1, 1, 1], resolution=8, sky_resolution=(4, 8))
        >>> o = torch.tensor([[0.0, 0.0, 2.0], [0.0, 0.0, 2.0]])
        >>> d = torch.tensor([[0.0, 0.6, -0.8], [0.0, 0.6, 0.8]])   # down to the floor, up to the room
        >>> bg(d, o).shape, bg.hits_floor(d, o)[0].tolist()
        (torch.Size([2, 3]), [True, False])
    """

    def __init__(self, aabb: Sequence[float], resolution: int = 256, sky_resolution: Sequence[int] = (64, 128),
                 height: float = 0.0, reflection_resolution: int = 0, gloss_resolution: int = 16,
                 reflection_lr_scale: float = 1.0):
        super().__init__()
        box = check_aabb(aabb)
        check_positive_int("resolution", resolution)
        if resolution < 2:
            raise ValueError(f"resolution must be >= 2, got {resolution}")
        check_nonnegative_int("reflection_resolution", reflection_resolution)
        if reflection_resolution:
            check_positive_int("gloss_resolution", gloss_resolution)
            if reflection_resolution < 2 or gloss_resolution < 2:
                raise ValueError(f"reflection_resolution and gloss_resolution must be >= 2 (or the first 0: no "
                                 f"reflection), got {reflection_resolution} and {gloss_resolution}")
        self.register_buffer("center", (box[:2] + box[3:5]) / 2, persistent=False)
        self.register_buffer("half_side", ((box[3:5] - box[:2]) / 2).max(), persistent=False)
        self.height = float(height)
        self.plane = DenseGrid((resolution, resolution), 3)
        self.sky = DirectionalBackground(sky_resolution)
        self.reflection_map = self.gloss = None
        if reflection_resolution:
            self.reflection_map = DenseGrid((reflection_resolution, reflection_resolution), 3)
            self.gloss = DenseGrid((gloss_resolution,) * 2, 1, init_value=1.0)
        self.reflection_lr_scale = check_positive_number("reflection_lr_scale", reflection_lr_scale)

    def hits_floor(self, directions: torch.Tensor, origins: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Whether each ray meets the floor in front of its origin (``(...)`` bool) and where: ``(..., 2)`` xy."""
        t = self.floor_distance(directions, origins)
        hit = torch.isfinite(t)
        xy = origins[..., :2] + torch.where(hit, t, torch.zeros_like(t)).clamp(max=1e6)[..., None] * directions[..., :2]
        return hit, xy

    def floor_distance(self, directions: torch.Tensor, origins: torch.Tensor) -> torch.Tensor:
        """``(...)`` distance along each ray to the floor (``inf`` for a ray that does not meet it in front)."""
        dz = directions[..., 2]
        t = (self.height - origins[..., 2]) / torch.where(dz.abs() > 1e-6, dz, torch.full_like(dz, -1e-6))
        return torch.where((dz < -1e-6) & (t > 0), t, torch.full_like(t, float("inf")))

    def forward(self, directions: torch.Tensor, origins: Optional[torch.Tensor] = None) -> torch.Tensor:
        lead, d, o = _flat_rays(directions, origins, "GroundBackground")
        hit, xy = self.hits_floor(d, o)
        texture, reflection = self.floor_logits(d, xy)
        floor = torch.sigmoid(texture if reflection is None else texture + reflection)
        return torch.where(hit[:, None], floor, self.sky(d)).reshape(*lead, 3)

    def _texture_coords(self, xy: torch.Tensor) -> torch.Tensor:
        """``(M, 2)`` coordinates in ``[0, 1]^2`` of floor points ``xy`` ``(M, 2)``: the contracted square."""
        return contract((xy - self.center) / self.half_side) / 4 + 0.5

    def floor_logits(self, directions: torch.Tensor, xy: torch.Tensor) -> tuple[torch.Tensor, Optional[torch.Tensor]]:
        """The floor's colour logits for rays ``directions`` ``(M, 3)`` that meet it at ``xy`` ``(M, 2)`` (world units).

        Returns ``(texture, reflection)``, each ``(M, 3)``: the contracted texture's logit ``g(q)``, and the
        reflection term ``k(q) * m(r)`` added to it (see the class text; ``None`` for a matte floor).
        The floor's colour is ``sigmoid(texture + reflection)``.
        """
        q = self._texture_coords(xy)
        texture = self.plane(q)
        if self.reflection_map is None:
            return texture, None
        r = F.normalize(directions, dim=-1)
        # the mirrored direction (dx, dy, -dz) points up for every ray that meets the floor; its
        # stereographic projection (x, y) / (1 + z) fills the unit disk, smooth everywhere (no pole,
        # no seam: the directions' gradients stay finite for a ray straight down)
        up = (-r[:, 2]).clamp_min(0.0)
        disk = r[:, :2] / (1.0 + up[:, None])
        m = self.reflection_map((disk.clamp(-1.0, 1.0) + 1.0) / 2) * self.reflection_lr_scale
        return texture, self.gloss(q) * m


def _with_logit_added(rgb: torch.Tensor, logit: torch.Tensor) -> torch.Tensor:
    """``sigmoid(logit(rgb) + logit)``: colours ``rgb`` in ``[0, 1]`` moved by a logit offset (clamped off 0 and 1).

    Example:
        >>> _with_logit_added(torch.tensor([[0.5, 0.25, 1.0]]), torch.zeros(1, 3))
        tensor([[0.5000, 0.2500, 0.9999]])
    """
    return torch.sigmoid(torch.logit(rgb.clamp(1e-4, 1 - 1e-4)) + logit)


def contract(x: torch.Tensor) -> torch.Tensor:
    """mip-NeRF 360's contraction with the max norm: ``x`` if ``|x|_inf <= 1``, else ``(2 - 1/r) x / r``.

    Maps all of space into the cube ``[-2, 2]^3``: the unit cube stays as it is, and the space
    beyond it is squeezed so that distance ``r`` lands at ``2 - 1/r`` (infinity on the cube's
    surface). The max norm (MERF, Zip-NeRF) makes the contracted space a cube a dense grid fills.

    Example:
        >>> contract(torch.tensor([[0.5, -0.5, 0.0], [2.0, 0.0, 0.0], [0.0, -1e6, 1e6]]))
        tensor([[ 0.5000, -0.5000,  0.0000],
                [ 1.5000,  0.0000,  0.0000],
                [ 0.0000, -2.0000,  2.0000]])
    """
    r = x.abs().amax(dim=-1, keepdim=True)
    return torch.where(r <= 1, x, (2 - 1 / r.clamp_min(1.0)) * x / r.clamp_min(1e-12))


class ContractedBackground(nn.Module):
    """Everything outside the scene box, as a voxel radiance field in contracted space (mip-NeRF 360, DVGO v2).

    A real capture sees the floor, the walls and the furniture beyond the box. This field holds
    them at their true distances: world points are expressed in contraction units (``p = (x - c) / u``
    with ``u = contraction * h``, ``h`` the box's half extents: with ``contraction = 1`` the box becomes
    the cube ``[-1, 1]^3``), contracted by :func:`contract` into ``[-2, 2]^3`` and looked
    up in a dense :class:`VoxelField` over that cube (fine near the box, coarse far away, the whole
    unbounded scene in one table). Each ray is rendered from where it leaves the box (or, when it
    misses the box, from where it passes nearest the box's centre) to infinity with ``num_samples`` samples spaced
    ``t = t0 + U q / (1 - q)``, ``U`` the largest unit (half of them within one unit of ``t0``, the rest
    ever sparser out to about 1000 units) and jittered in training; intervals are measured in
    contracted space, and the last sample, on the cube's surface (infinity), is opaque: the sky.
    The result is the colour behind the box's content, composited by the box's transmittance
    (:func:`toolkit.rendering.render_rgb`'s per-ray background), which is exact volume rendering
    for everything behind the box. Unlike a colour by direction, a wall seen from many places
    stays one wall (parallax).

    Args:
        aabb: the scene box ``[xmin, ymin, zmin, xmax, ymax, zmax]`` (world units).
        resolution: grid vertices per axis over the contracted cube (with ``contraction = 1`` the box
            itself is its inner half, which rays behind the box never sample: the outside gets ``7/8``
            of the table).
        num_samples: samples per ray outside the box.
        density_scale, initial_density: densities per contracted unit (see :class:`VoxelField`).
        floor_resolution: ``None`` (no floor) or the texture side of the floor plane that ends
            the rays going down (a :class:`GroundBackground`'s); floor_height: its ``z``.
        reflection_resolution, gloss_resolution, reflection_lr_scale: the floor's reflection term
            (:class:`GroundBackground`), added to the colour of every ray that ends on the floor,
            whether the texture or the voxels in front of it paint it (0: a matte floor).
        contraction: the contraction's unit in box half-sides (1: the box is the unit cube; ``k > 1``
            keeps space linear out to ``k`` half-sides and gives the far room more of the table).

    Shapes: ``directions (..., 3)`` unit vectors and ``origins (..., 3)`` -> ``(..., 3)`` colours in
    ``[0, 1]``.

    Example:
        >>> bg = ContractedBackground([-1, -1, -1, 1, 1, 1], resolution=8, num_samples=8)
        >>> o = torch.tensor([[0.0, 0.0, -3.0], [5.0, 0.0, -3.0]])   # one ray through the box, one beside it
        >>> d = torch.tensor([[0.0, 0.0, 1.0], [0.0, 0.0, 1.0]])
        >>> bg(d, o).shape, bg.start_distance(d, o).tolist()
        (torch.Size([2, 3]), [4.0, 3.0])
    """

    def __init__(self, aabb: Sequence[float], resolution: int = 64, num_samples: int = 32,
                 density_scale: float = 20.0, initial_density: float = 0.01, floor_resolution: Optional[int] = None,
                 floor_height: float = 0.0, contraction: float = 1.0, reflection_resolution: int = 0,
                 gloss_resolution: int = 16, reflection_lr_scale: float = 1.0):
        super().__init__()
        box = check_aabb(aabb)
        if not contraction >= 1.0:
            raise ValueError(f"contraction must be >= 1, got {contraction}")
        check_positive_int("resolution", resolution)
        check_positive_int("num_samples", num_samples)
        if resolution < 2 or num_samples < 2:
            raise ValueError(f"resolution and num_samples must be >= 2, got {resolution} and {num_samples}")
        self.register_buffer("aabb", box, persistent=False)
        self.register_buffer("center", (box[:3] + box[3:]) / 2, persistent=False)
        # the contraction's unit per axis: the box's half extents times `contraction` (1: space beyond
        # the box is contracted; k > 1: linear out to k half-sides, the far room gets more of the table)
        self.register_buffer("unit", (box[3:] - box[:3]) / 2 * float(contraction), persistent=False)
        self.num_samples = int(num_samples)
        self.field = VoxelField([-2.0, -2.0, -2.0, 2.0, 2.0, 2.0], resolution, sh_degree=0,
                                density_scale=density_scale, initial_density=initial_density)
        # the floor: an opaque plane that ends the rays going down (its texture a GroundBackground's)
        if reflection_resolution and floor_resolution is None:
            raise ValueError("reflection_resolution needs a floor (floor_resolution)")
        self.floor = None if floor_resolution is None else GroundBackground(
            aabb, floor_resolution, (2, 2), floor_height, reflection_resolution, gloss_resolution, reflection_lr_scale)

    def start_distance(self, directions: torch.Tensor, origins: torch.Tensor) -> torch.Tensor:
        """``(N,)`` distances along each ray where the outside begins: the box's exit, or 0 for a ray that misses it."""
        inv = 1.0 / torch.where(directions.abs() < 1e-12, torch.full_like(directions, 1e-12), directions)
        t0 = (self.aabb[:3] - origins) * inv
        t1 = (self.aabb[3:] - origins) * inv
        t_enter = torch.minimum(t0, t1).amax(dim=-1)
        t_exit = torch.maximum(t0, t1).amin(dim=-1)
        hit = (t_exit > t_enter) & (t_exit > 0)
        # a ray beside the box starts where it passes the box's centre: the space between a camera
        # and the scene is free, and samples there would let floaters explain single photos
        t_closest = ((self.center - origins) * directions).sum(-1).clamp_min(0.0)
        return torch.where(hit, t_exit, t_closest)

    def forward(self, directions: torch.Tensor, origins: Optional[torch.Tensor] = None) -> torch.Tensor:
        lead, d, o = _flat_rays(directions, origins, "ContractedBackground")
        n, s = d.shape[0], self.num_samples
        scale = self.unit.max()
        t0 = self.start_distance(d, o)
        # u in [0, u_end): t = t0 + scale u / (1 - u) runs from t0 to 1000 units (u_max), or to
        # the floor; jittered within each bin in training
        u_max = 1000.0 / 1001.0
        u_end = torch.full_like(t0, u_max)
        if self.floor is not None:
            t_floor = self.floor.floor_distance(d, o)
            on_floor = torch.isfinite(t_floor)
            gap = (torch.where(on_floor, t_floor, t0) - t0).clamp_min(0.0)
            u_end = torch.where(on_floor, (gap / (scale + gap)).clamp(max=u_max), u_end)
        u = torch.arange(s, device=d.device, dtype=d.dtype).expand(n, s)
        u = (u + (torch.rand(n, s, device=d.device) if self.training else 0.5)) * (u_end[:, None] / s)
        t = t0[:, None] + scale * u / (1 - u)
        x = contract((o[:, None, :] + t[..., None] * d[:, None, :] - self.center) / self.unit)
        # the last sample is opaque: the floor where the ray meets it, else the cube's surface (infinity)
        x = torch.cat([x, contract(d[:, None, :] / self.unit * 1e9)], dim=1)
        deltas = torch.cat([(x[:, 1:-1] - x[:, :-2]).norm(dim=-1), (x[:, -2] - x[:, -3]).norm(dim=-1)[:, None]], dim=1)
        idx, w, _ = self.field.lookup(x.reshape(-1, 3))
        # densities of the interior samples only: the last one is opaque whatever its density
        inner_idx = idx.view(n, s + 1, -1)[:, :-1].reshape(n * s, -1)
        inner_w = w.view(n, s + 1, -1)[:, :-1].reshape(n * s, -1)
        sigma = self.field.density_at(inner_idx, inner_w, torch.ones(n * s, dtype=torch.bool, device=d.device))
        weights = volume_weights(sigma.view(n, s), deltas)
        weights = torch.cat([weights, (1 - weights.sum(dim=1, keepdim=True)).clamp_min(0.0)], dim=1)
        rgb = self.field.rgb_at(idx, w, None).view(n, s + 1, 3)
        reflection = None
        if self.floor is not None:
            hit_xy = o[:, :2] + torch.where(on_floor, t_floor, torch.zeros_like(t_floor))[:, None] * d[:, :2]
            texture, reflection = self.floor.floor_logits(d, hit_xy)
            last = torch.where(on_floor[:, None], torch.sigmoid(texture), rgb[:, -1])
            rgb = torch.cat([rgb[:, :-1], last[:, None]], dim=1)
        out = (weights[..., None] * rgb).sum(dim=1)
        if reflection is not None:
            # the floor's reflection on whatever paints it: the texture or the voxels in front of it
            out = torch.where(on_floor[:, None], _with_logit_added(out, reflection), out)
        return out.reshape(*lead, 3)


def background_field(cfg: dict) -> Optional[nn.Module]:
    """A model's field outside its box from ``cfg["background_model"]`` (:data:`BACKGROUND_MODELS`;
    ``None`` for ``"none"``), sized by the :data:`BACKGROUND_DEFAULTS` keys ``cfg`` sets.

    ``"ground"``, ``"contracted"`` and ``"room"`` need ``cfg["aabb"]``, the scene box.

    Example:
        >>> type(background_field({"background_model": "directional", "background_resolution": [4, 8]})).__name__
        'DirectionalBackground'
        >>> background_field({}) is None
        True
    """
    cfg = dict(BACKGROUND_DEFAULTS, **cfg)
    kind = cfg["background_model"]
    if kind == "none":
        return None
    if kind == "directional":
        return DirectionalBackground(cfg["background_resolution"])
    if kind == "ground":
        return GroundBackground(cfg["aabb"], cfg["ground_resolution"], cfg["background_resolution"],
                                reflection_resolution=cfg["reflection_resolution"],
                                gloss_resolution=cfg["gloss_resolution"],
                                reflection_lr_scale=cfg["reflection_lr_scale"])
    if kind in ("contracted", "room"):
        room = kind == "room"
        return ContractedBackground(cfg["aabb"], cfg["outer_resolution"], cfg["outer_samples"],
                                    floor_resolution=cfg["ground_resolution"] if room else None,
                                    contraction=cfg["outer_contraction"],
                                    reflection_resolution=cfg["reflection_resolution"] if room else 0,
                                    gloss_resolution=cfg["gloss_resolution"],
                                    reflection_lr_scale=cfg["reflection_lr_scale"])
    raise ValueError(f"background_model must be one of {list(BACKGROUND_MODELS)}, got {kind!r}")
