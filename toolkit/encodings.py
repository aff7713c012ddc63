"""Input encodings for coordinate networks: sinusoidal, dense and multiresolution grids, spherical harmonics.

* :class:`SinusoidalEncoding` is NeRF's positional encoding
  ``PE(x) = [x, sin(2^0 pi x), cos(2^0 pi x), ..., sin(2^(L-1) pi x), cos(2^(L-1) pi x)]``, applied to
  every coordinate; its output has ``d + 2 d L`` channels (L=10 on 2D: 42; on 3D: 63; L=4 on 3D
  directions: 27).
* Grid encodings: trainable feature tables interpolated at coordinates **normalised to**
  ``[0, 1]^d`` (points outside are clamped to the boundary cell). :class:`DenseGrid` is one dense
  ``d``-linear grid (DVGO / Plenoxels style); :class:`MultiResGridEncoding` has ``L`` levels of
  geometrically growing resolution (instant-ngp), levels that fit in ``2**log2_hashmap_size``
  entries stored densely, finer ones hashed; :func:`image_grid_encoding` is the 2D grid of
  ``toolkit fit-image --encoding grid``.
* :func:`spherical_harmonics`: the real SH basis of view directions (the voxel field's colour).

Why not ``torch.nn.functional.grid_sample``: on a CPU its backward (a dense scatter through a
generic kernel) is the bottleneck. Here interpolation is one gather of the ``2^d`` corner rows of a
channels-last table and the backward one 1-D ``scatter_add_`` into it (:func:`grid_interpolate`), which
is faster on a CPU (``benchmarks/encoding_throughput.py`` and ``docs/performance.md`` give the figures); the
same code runs on CUDA. Interpolation always runs in float32 (also under bf16/fp16 autocast).
Gradients flow to the tables and to the coordinates (through the interpolation weights).
"""

from __future__ import annotations

import math
from typing import Optional, Sequence

import torch
from torch import nn

from . import kernels as _kernels
from . import kernels_sampling as _sampling
from ._checks import check_last_dims, check_nonnegative_int, check_positive_int

__all__ = [
    "SinusoidalEncoding",
    "grid_interpolate",
    "grid_corners",
    "DenseGrid",
    "MultiResGridEncoding",
    "image_grid_encoding",
    "spherical_harmonics",
    "SH_C0",
]


class SinusoidalEncoding(nn.Module):
    """Sinusoidal positional encoding of ``in_dim``-dimensional coordinates with ``L`` octaves.

    Args:
        in_dim: ``d``, the number of coordinates.
        num_frequencies: ``L >= 0`` (0 keeps only the identity term).
        include_input: keep ``x`` itself as the first ``d`` channels.

    Shapes: ``(..., d) -> (..., out_dim)`` with ``out_dim = d + 2 d L`` (``2 d L`` without the input).
    Channels are ordered ``[x, sin(f_0 x), cos(f_0 x), sin(f_1 x), ...]`` with ``f_k = 2^k pi``.

    Example:
        >>> pe = SinusoidalEncoding(2, 10)
        >>> pe.out_dim, pe(torch.rand(5, 2)).shape
        (42, torch.Size([5, 42]))
        >>> SinusoidalEncoding(3, 10).out_dim, SinusoidalEncoding(3, 4).out_dim
        (63, 27)
        >>> SinusoidalEncoding(1, 1)(torch.tensor([[0.25]]))
        tensor([[0.2500, 0.7071, 0.7071]])
    """

    def __init__(self, in_dim: int, num_frequencies: int, include_input: bool = True):
        super().__init__()
        self.in_dim = check_positive_int("in_dim", in_dim)
        if isinstance(num_frequencies, int) and not isinstance(num_frequencies, bool) and num_frequencies < 0:
            raise ValueError(f"num_frequencies (L) must be >= 0, got {num_frequencies}")
        self.num_frequencies = check_nonnegative_int("num_frequencies", num_frequencies)
        self.include_input = include_input
        # float64 so that a float64 input gets exact frequencies (cast to the input's dtype on use)
        freqs = (2.0 ** torch.arange(num_frequencies, dtype=torch.float64)) * math.pi
        self.register_buffer("freqs", freqs, persistent=False)

    @property
    def out_dim(self) -> int:
        return self.in_dim * (int(self.include_input) + 2 * self.num_frequencies)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        check_last_dims("x", x, (self.in_dim,))
        parts = [x] if self.include_input else []
        if self.num_frequencies:
            xf = x[..., None, :] * self.freqs.to(x.dtype)[:, None]  # (..., L, d)
            sc = torch.stack([torch.sin(xf), torch.cos(xf)], dim=-2)  # (..., L, 2, d)
            parts.append(sc.flatten(-3))
        return torch.cat(parts, dim=-1) if len(parts) > 1 else parts[0]

    def extra_repr(self) -> str:
        return f"in_dim={self.in_dim}, L={self.num_frequencies}, out_dim={self.out_dim}"


def _corner_offsets(d: int, device=None) -> torch.Tensor:
    """``(2^d, d)`` 0/1 offsets of the corners of a unit cell (last coordinate fastest)."""
    k = torch.arange(2 ** d, device=device)
    return torch.stack([(k >> (d - 1 - i)) & 1 for i in range(d)], dim=-1)


def grid_corners(x: torch.Tensor, resolution: Sequence[int]) -> tuple[torch.Tensor, torch.Tensor]:
    """Corner indices and ``d``-linear weights of points in a dense grid (row-major, last axis fastest).

    Grid vertices sit at ``x = i / (resolution - 1)`` (``align_corners=True``); points outside
    ``[0, 1]^d`` are clamped onto the boundary. For ``d = 3`` a fused kernel computes the same
    (:func:`toolkit.kernels_sampling.grid_corners3`) on contiguous CPU points that need no gradient,
    unless ``TOOLKIT_FUSED_KERNELS=0``; otherwise the PyTorch code below.

    Args:
        x: ``(M, d)`` coordinates in ``[0, 1]^d``.
        resolution: ``d`` vertex counts, each ``>= 2``.

    Returns:
        ``(idx, w)``: ``(M, 2^d)`` long flat row indices and ``(M, 2^d)`` weights summing to 1 (float32;
        float64 for float64 input), differentiable in ``x``.

    Example:
        >>> idx, w = grid_corners(torch.tensor([[0.5, 0.0]]), (3, 2))
        >>> idx.tolist(), w.tolist()
        ([[2, 3, 4, 5]], [[1.0, 0.0, 0.0, 0.0]])
    """
    d = x.shape[-1]
    if d == 3 and x.ndim == 2:
        fused = _sampling.grid_corners3(x, resolution)  # None: not fusable here, the reference below
        if fused is not None:
            return fused
    res = torch.as_tensor(list(resolution), device=x.device)
    dtype = torch.float64 if x.dtype == torch.float64 else torch.float32
    p = x.to(dtype).clamp(0.0, 1.0) * (res - 1).to(dtype)
    i0 = torch.minimum(p.floor().long(), res - 2)
    frac = p - i0
    strides = [1] * d
    for i in range(d - 2, -1, -1):
        strides[i] = strides[i + 1] * int(resolution[i + 1])
    strides = torch.tensor(strides, device=x.device)
    idx = (i0 * strides).sum(-1, keepdim=True) + (_corner_offsets(d, x.device) * strides).sum(-1)
    # the weights as an outer product of the axes' (1 - f, f) pairs, first axis most significant
    # like the corner offsets: the same products as a where/prod over (M, 2^d, d), without forming that tensor
    w = None
    for i in range(d):
        pair = torch.cat([1.0 - frac[:, i:i + 1], frac[:, i:i + 1]], dim=1)
        w = pair if w is None else (w[:, :, None] * pair[:, None, :]).reshape(x.shape[0], 2 ** (i + 1))
    return idx, w


class _Interp(torch.autograd.Function):
    """``out[m] = sum_k w[m, k] * table[idx[m, k]]`` with a scatter-add backward into the table."""

    @staticmethod
    def forward(ctx, table, idx, w):
        M, K = idx.shape
        rows = table.index_select(0, idx.reshape(-1)).view(M, K, table.shape[1])
        # the coordinates' gradient needs the gathered rows again: keep them rather than gather twice
        ctx.save_for_backward(table, idx, w, rows if ctx.needs_input_grad[2] else None)
        return torch.bmm(w[:, None, :], rows)[:, 0]

    @staticmethod
    def backward(ctx, grad):
        table, idx, w, rows = ctx.saved_tensors
        grad_table = grad_w = None
        if ctx.needs_input_grad[0]:
            # one 1-D scatter-add over the flat table (element index row * C + channel): on a CPU
            # faster than index_add_ of rows for the few channels these tables have
            C = grad.shape[-1]
            src = (w[..., None] * grad[:, None, :].to(w.dtype)).reshape(-1)
            flat = idx.reshape(-1) if C == 1 else (idx.reshape(-1, 1) * C + torch.arange(C, device=idx.device)).reshape(-1)
            grad_table = torch.zeros(table.shape[0] * C, dtype=w.dtype, device=w.device).scatter_add_(0, flat, src)
            grad_table = grad_table.view(table.shape[0], C)
        if ctx.needs_input_grad[2]:  # only when the coordinates need a gradient (e.g. pose refinement)
            grad_w = torch.bmm(rows, grad[:, :, None].to(rows.dtype))[..., 0]
        return grad_table, None, grad_w


def grid_interpolate(table: torch.Tensor, idx: torch.Tensor, w: torch.Tensor, fused: bool = True) -> torch.Tensor:
    """Weighted gather of table rows: ``(T, C)`` table, ``(M, K)`` indices and weights -> ``(M, C)``.

    ``fused=False`` always takes PyTorch's own ops (the reference path); by default the fused
    kernels of :mod:`toolkit.kernels` run where they can.

    Differentiable in ``table`` (its gradient is a scatter-add) and in ``w`` (a second gather,
    run only when ``w`` requires a gradient, so the coordinates behind it get one too).
    Runs in float32 whatever the autocast state (float64 when table and weights are float64).

    Example:
        >>> table = torch.arange(6.0).view(3, 2).requires_grad_()
        >>> out = grid_interpolate(table, torch.tensor([[0, 2]]), torch.tensor([[0.25, 0.75]]))
        >>> out.tolist()
        [[3.0, 4.0]]
        >>> out.sum().backward(); table.grad[:, 0].tolist()
        [0.25, 0.0, 0.75]
    """
    if idx.shape != w.shape or idx.ndim != 2:
        raise ValueError(f"idx and w must both have shape (M, K), got {tuple(idx.shape)} and {tuple(w.shape)}")
    if table.ndim != 2:
        raise ValueError(f"table must have shape (T, C), got {tuple(table.shape)}")
    dtype = torch.float64 if table.dtype == torch.float64 and w.dtype == torch.float64 else torch.float32
    with torch.autocast(device_type=table.device.type, enabled=False):
        table, w = table.to(dtype), w.to(dtype)
        # the fused C++ kernels (toolkit.kernels) on contiguous CPU tensors unless TOOLKIT_FUSED_KERNELS=0
        if fused and _kernels.can_fuse(table, idx, w):
            return _kernels.fused_interpolate(table, idx, w)
        return _Interp.apply(table, idx, w)


def _check_coords(x: torch.Tensor, d: int) -> None:
    check_last_dims("x", x, (d,))
    if not x.is_floating_point():
        raise ValueError(f"x must be a floating-point tensor of coordinates in [0, 1]^{d}, got {x.dtype}")


class DenseGrid(nn.Module):
    """A dense ``d``-linear grid of ``channels`` trainable features over ``[0, 1]^d``.

    Args:
        resolution: vertex counts per axis (``d`` ints, each ``>= 2``), e.g. ``(128, 128, 128)``.
        channels: features per vertex.
        init_std: standard deviation of the normal initialisation (0: zeros).
        init_value: constant added to the initialisation.

    Shapes: ``(..., d)`` in ``[0, 1]^d`` -> ``(..., channels)`` (float32).

    :meth:`corners` and :meth:`interpolate` split the lookup so that several grids of the same
    resolution share one index computation (the fast field does this).

    Example:
        >>> grid = DenseGrid((4, 5, 6), channels=3)
        >>> grid.out_dim, grid(torch.rand(2, 7, 3)).shape, grid.table.shape
        (3, torch.Size([2, 7, 3]), torch.Size([120, 3]))
    """

    uses_fused_kernels = True  # its lookups go through grid_interpolate (toolkit.kernels.prepare builds them early)

    def __init__(self, resolution: Sequence[int], channels: int, init_std: float = 0.0, init_value: float = 0.0):
        super().__init__()
        resolution = tuple(int(r) for r in resolution)
        if not resolution or any(r < 2 for r in resolution):
            raise ValueError(f"resolution must be a non-empty sequence of ints >= 2, got {resolution}")
        check_positive_int("channels", channels)
        self.resolution = resolution
        self.in_dim = len(resolution)
        self.out_dim = channels
        table = torch.randn(math.prod(resolution), channels) * init_std + init_value
        self.table = nn.Parameter(table)

    def corners(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """``(M, d)`` coordinates -> ``(M, 2^d)`` corner indices and weights (see :func:`grid_corners`)."""
        return grid_corners(x, self.resolution)

    def interpolate(self, idx: torch.Tensor, w: torch.Tensor) -> torch.Tensor:
        """Features ``(M, channels)`` from precomputed corners."""
        return grid_interpolate(self.table, idx, w)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        _check_coords(x, self.in_dim)
        lead = x.shape[:-1]
        flat = x.reshape(-1, self.in_dim)
        return self.interpolate(*self.corners(flat)).reshape(*lead, self.out_dim)

    def total_variation(self, num_vertices: Optional[int] = None, generator: Optional[torch.Generator] = None) -> torch.Tensor:
        """Mean over vertices of the squared differences to their ``+1`` neighbours, summed over axes (per channel).

        The smoothness prior of Plenoxels and DVGO: it fills a table's unobserved or noisy vertices
        from their neighbours. ``num_vertices`` random vertices (drawn anew per call, as Plenoxels
        does; ``None``: all) keep its cost fixed whatever the resolution; the estimate is unbiased.

        Example:
            >>> g = DenseGrid((3, 3), 1)
            >>> with torch.no_grad():
            ...     _ = g.table.copy_(torch.arange(9.0)[:, None])   # value = 3 row + column
            >>> round(float(g.total_variation()), 3)   # 6 steps of 3 down, 6 of 1 across, over 9 vertices
            6.667
        """
        res = self.resolution
        n = math.prod(res)
        dev = self.table.device
        if num_vertices is None or num_vertices >= n:
            ids = torch.arange(n, device=dev)
        else:
            ids = torch.randint(n, (int(num_vertices),), generator=generator).to(dev)
        lows, highs, stride = [], [], 1
        for axis in range(self.in_dim - 1, -1, -1):
            coord = (ids // stride) % res[axis]
            ok = ids[coord < res[axis] - 1]
            lows.append(ok)
            highs.append(ok + stride)
            stride *= res[axis]
        low = torch.cat(lows)
        # one gather for every pair: each indexing of the table costs a table-sized gradient in backward
        rows = self.table.index_select(0, torch.cat([low, *highs]))
        diff = rows[low.numel():] - rows[:low.numel()]
        return diff.square().sum() / max(ids.numel(), 1) / self.out_dim


_PRIMES = (1, 2654435761, 805459861, 3674653429)


class MultiResGridEncoding(nn.Module):
    """instant-ngp's multiresolution grid: ``L`` levels of ``F`` features, concatenated.

    Level ``l`` has ``N_l = floor(base * b^l)`` cells per axis with ``b`` chosen so that the last
    level has ``max_resolution``; its ``(N_l + 1)^d`` vertices are stored densely when they fit in
    ``2**log2_hashmap_size`` rows, else hashed into that many rows (spatial hash with instant-ngp's
    primes). All levels live in one table, so a lookup is one gather.

    Args:
        in_dim: ``d`` (2 or 3 typically).
        num_levels: ``L``.
        features_per_level: ``F``.
        base_resolution, max_resolution: cells per axis of the coarsest and finest levels.
        log2_hashmap_size: rows per level at most (``None``: all levels dense).
        init_scale: features start uniform in ``[-init_scale, init_scale]`` (instant-ngp: 1e-4).

    Shapes: ``(..., d)`` in ``[0, 1]^d`` -> ``(..., L * F)`` (float32).

    Example:
        >>> enc = MultiResGridEncoding(2, num_levels=4, features_per_level=2, base_resolution=4, max_resolution=32)
        >>> enc.resolutions, enc.out_dim, enc(torch.rand(10, 2)).shape
        ([4, 8, 16, 32], 8, torch.Size([10, 8]))
    """

    uses_fused_kernels = True  # its lookups go through grid_interpolate

    def __init__(
        self,
        in_dim: int,
        num_levels: int = 8,
        features_per_level: int = 2,
        base_resolution: int = 16,
        max_resolution: int = 512,
        log2_hashmap_size: Optional[int] = None,
        init_scale: float = 1e-4,
    ):
        super().__init__()
        self.in_dim = check_positive_int("in_dim", in_dim)
        check_positive_int("num_levels", num_levels)
        check_positive_int("features_per_level", features_per_level)
        check_positive_int("base_resolution", base_resolution)
        if max_resolution < base_resolution:
            raise ValueError(f"max_resolution ({max_resolution}) must be >= base_resolution ({base_resolution})")
        if in_dim > len(_PRIMES):
            raise ValueError(f"in_dim must be <= {len(_PRIMES)}, got {in_dim}")
        growth = (max_resolution / base_resolution) ** (1.0 / max(num_levels - 1, 1))
        self.resolutions = [int(math.floor(base_resolution * growth ** l + 1e-6)) for l in range(num_levels)]
        self.resolutions[-1] = int(max_resolution)
        cap = None if log2_hashmap_size is None else 2 ** int(log2_hashmap_size)
        sizes, hashed = [], []
        for r in self.resolutions:
            dense = (r + 1) ** in_dim
            hashed.append(cap is not None and dense > cap)
            sizes.append(cap if hashed[-1] else dense)
        self.level_sizes, self.hashed = sizes, hashed
        offsets = torch.tensor([0] + sizes[:-1]).cumsum(0)
        self.register_buffer("level_offsets", offsets, persistent=False)
        self.features_per_level = features_per_level
        self.out_dim = num_levels * features_per_level
        self.table = nn.Parameter((torch.rand(sum(sizes), features_per_level) * 2 - 1) * init_scale)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        _check_coords(x, self.in_dim)
        lead, d = x.shape[:-1], self.in_dim
        flat = x.reshape(-1, d).float().clamp(0.0, 1.0)
        offs = _corner_offsets(d, x.device)
        idx_all, w_all = [], []
        for l, r in enumerate(self.resolutions):
            p = flat * r
            i0 = torch.clamp(p.floor().long(), max=r - 1)
            frac = p - i0
            c = i0[:, None, :] + offs  # (M, 2^d, d)
            if self.hashed[l]:
                h = c[..., 0] * _PRIMES[0]
                for i in range(1, d):
                    h = h ^ (c[..., i] * _PRIMES[i])
                idx = h % self.level_sizes[l]
            else:
                idx = c[..., 0]
                for i in range(1, d):
                    idx = idx * (r + 1) + c[..., i]
            idx_all.append(idx + self.level_offsets[l])
            w_all.append(torch.where(offs.bool(), frac[:, None, :], 1.0 - frac[:, None, :]).prod(-1))
        L, K, M = len(self.resolutions), 2 ** d, flat.shape[0]
        idx = torch.stack(idx_all, 1).reshape(M * L, K)
        w = torch.stack(w_all, 1).reshape(M * L, K)
        feats = grid_interpolate(self.table, idx, w)  # (M * L, F)
        return feats.reshape(*lead, self.out_dim)


def image_grid_encoding(height: int, width: int) -> MultiResGridEncoding:
    """The 2D encoding for fitting an ``height x width`` image: a dense multiresolution grid.

    8 levels of 4 features from 16 cells up to the image's larger side (so the finest level can
    hold every pixel), all stored densely (a 512x512 image: 0.6 M rows of 4 floats).

    Example:
        >>> enc = image_grid_encoding(512, 512)
        >>> enc.resolutions[0], enc.resolutions[-1], enc.out_dim
        (16, 512, 32)
    """
    check_positive_int("height", height)
    check_positive_int("width", width)
    top = max(height, width, 16)
    return MultiResGridEncoding(2, num_levels=8, features_per_level=4, base_resolution=16, max_resolution=top,
                                log2_hashmap_size=None)


#: ``Y_0 = 1 / (2 sqrt(pi))``, the constant degree-0 spherical harmonic (a voxel field divides its
#: basis by it, so that a DC coefficient is the colour logit itself)
SH_C0 = 0.28209479177387814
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
    d = directions if directions.dtype == torch.float64 else directions.float()
    x, y, z = d.unbind(-1)
    out = [torch.full_like(x, SH_C0)]
    if degree >= 1:
        out += [-_C1 * y, _C1 * z, -_C1 * x]
    if degree >= 2:
        out += [_C2[0] * x * y, _C2[1] * y * z, _C2[2] * (2 * z * z - x * x - y * y), _C2[3] * x * z, _C2[4] * (x * x - y * y)]
    return torch.stack(out, dim=-1)
