"""Fused CPU kernels for a voxel model's candidate samples and its grids' 3-D corners.

Part of the one extension of :mod:`toolkit.kernels` (same build, cache, lock and switch); this
module is their Python wiring, ``toolkit/_sampling_source.py`` their C++ source.

* :func:`grid_corners3` computes what :func:`toolkit.encodings.grid_corners` returns for ``d = 3``
  (same corner order, clamping, ``i0 = min(floor(p), res - 2)`` and outer-product weights), in one
  pass over the points; given the box it also maps world points into ``[0, 1]^3`` first and returns
  the inside-the-box mask, as :meth:`toolkit.fields.VoxelField.lookup` does.
* :func:`sample_candidates` is the candidate pass of :class:`toolkit.models.voxel.VoxelModel`:
  stratified edges on ``[near, far]`` (evenly spaced, or jittered by the caller's uniforms),
  moved into the box-clipped interval (:class:`toolkit.occupancy.OccupancyGrid`), and the samples
  that lie in the box, are not empty and whose midpoint is in an occupied cell, as flat indices
  ``ray * S + k`` (ascending) with their two edges. Two parallel passes over the rays (count, then
  an exclusive scan and the write), so the output is ordered and deterministic.

Both run the reference's arithmetic operation for operation (the same roundings, and a fused
multiply-add exactly where ``torch.addcmul`` uses one on this machine: :func:`addcmul_fuses`), so
indices and masks match the PyTorch path exactly and the floats to the last bit.

The callers use them when the fused path is on (``TOOLKIT_FUSED_KERNELS``, :data:`FUSED`), the
tensors are on the CPU, no gradient to the coordinates is needed, and the extension loads;
otherwise the reference code runs.

Example:
    >>> import toolkit.kernels_sampling as KS
    >>> KS.addcmul_fuses(torch.float32) in (True, False)
    True
"""

from __future__ import annotations

import functools
from typing import Optional, Sequence

import torch

from . import kernels as _kernels

__all__ = ["FUSED", "enabled", "addcmul_fuses", "grid_corners3", "sample_candidates", "can_sample"]

#: False turns these kernels off while the gather kernel of :mod:`toolkit.kernels` stays on (for measuring)
FUSED = True


def enabled() -> bool:
    """Whether these kernels may run: :data:`FUSED` and the environment's switch (``TOOLKIT_FUSED_KERNELS``)."""
    return FUSED and _kernels.enabled()


@functools.lru_cache(maxsize=None)
def addcmul_fuses(dtype: torch.dtype) -> bool:
    """Whether ``torch.addcmul`` rounds once (a fused multiply-add) for ``dtype`` on this machine.

    It does in torch's AVX2/AVX512 kernels and not in the plain one; the kernels follow it, so the
    fused path's roundings are the reference's. Probed on a product whose rounding shows: with
    ``b = t = 1 + e``, ``b * t - 1`` is ``2e`` rounded twice and ``2e + e^2`` rounded once.
    """
    e = 2.0 ** -12 if dtype == torch.float32 else 2.0 ** -27
    a = torch.full((8, 1), -1.0, dtype=dtype)
    b = torch.full((8, 1), 1.0 + e, dtype=dtype)
    got = torch.addcmul(a, b, torch.full((8, 37), 1.0 + e, dtype=dtype))
    return bool((got == 2 * e + e * e).float().mean() > 0.5)


def _may_run(*tensors: torch.Tensor) -> bool:
    return (enabled() and all(t.device.type == "cpu" for t in tensors)
            and not (torch.is_grad_enabled() and any(t.requires_grad for t in tensors)))


def grid_corners3(x: torch.Tensor, resolution: Sequence[int], aabb: Optional[torch.Tensor] = None):
    """:func:`toolkit.encodings.grid_corners` for ``(M, 3)`` points by the fused kernel, or ``None``
    where it does not run (the fused path off, not a contiguous CPU float32/float64 tensor, a
    gradient to ``x`` needed, or the extension does not load): the caller runs the reference then.

    With ``aabb`` (6,), ``x`` are world points, first mapped into ``[0, 1]^3`` by the box as
    :meth:`toolkit.fields.VoxelField.lookup` does, and the result is ``(idx, w, inside)``;
    without it ``(idx, w)``.
    """
    if (x.ndim != 2 or x.shape[1] != 3 or x.dtype not in (torch.float32, torch.float64) or not x.is_contiguous()
            or len(resolution) != 3 or any(int(r) < 2 for r in resolution) or not _may_run(x) or not _kernels.available()):
        return None
    res = torch.tensor([int(r) for r in resolution], dtype=torch.int64)
    if aabb is None:
        idx, w, _ = _kernels._ext.corners3(x, None, None, res)
        return idx, w
    lo, hi = aabb[:3].to(x.dtype), aabb[3:].to(x.dtype)
    return tuple(_kernels._ext.corners3(x, lo, hi - lo, res))


def can_sample(origins: torch.Tensor, directions: torch.Tensor, near: torch.Tensor, far: torch.Tensor,
               occupied: torch.Tensor) -> bool:
    """Whether :func:`sample_candidates` runs on these rays: the fused path on, CPU tensors of one
    float dtype (float32/float64), no gradient to the rays needed, and the extension loads."""
    dtype = origins.dtype
    return (dtype in (torch.float32, torch.float64) and all(t.dtype == dtype for t in (directions, near, far))
            and occupied.dtype in (torch.bool, torch.uint8) and _may_run(origins, directions, near, far, occupied)
            and _kernels.available())


def sample_candidates(origins: torch.Tensor, directions: torch.Tensor, near: torch.Tensor, far: torch.Tensor,
                      aabb: torch.Tensor, occupied: torch.Tensor, num_samples: int,
                      uniforms: Optional[torch.Tensor] = None, skip_empty: bool = True, packed: bool = False):
    """The kept samples of a voxel model's candidate pass: ``(flat, t0, t1)``, each ``(K,)``.

    Args:
        origins, directions: ``(N, 3)`` flat rays; near, far: ``(N, 1)``.
        aabb: ``(6,)`` the box; occupied: the ``(R, R, R)`` bit grid (bool or uint8, row-major).
        num_samples: ``S`` per ray.
        uniforms: ``None`` (evenly spaced edges) or the ``(N, S + 1)`` uniforms of the stratified
            sampler's jitter (``torch.rand`` as :class:`toolkit.samplers.StratifiedSampler` draws them).
        skip_empty: mask samples whose midpoint lies in an empty cell (``False``: box clipping only).
        packed: return what :class:`toolkit.models.voxel.VoxelModel` reads instead (below).

    Returns:
        ``flat`` int64 indices ``ray * S + k`` into the ``(N, S)`` samples, ascending, and each
        kept sample's two edges ``t0 < t1`` in the box-clipped interval: what
        ``OccupancyGrid.forward``'s mask and moved edges give for ``StratifiedSampler``'s samples.
        ``packed``: ``(ray, k, t_mid, delta, positions)`` instead: ``flat``'s ray and sample
        indices, ``0.5 (t0 + t1)``, ``t1 - t0`` and ``o + d t_mid`` ``(K, 3)``.
        Call it after :func:`can_sample`; it raises where the extension is not available.
    """
    if _kernels._load() is None:
        raise RuntimeError(f"toolkit.kernels: the fused kernels are not available ({_kernels._failed})")
    S = int(num_samples)
    if S < 1:
        raise ValueError(f"num_samples must be >= 1, got {num_samples}")
    dtype = origins.dtype
    R = occupied.shape[0]
    box = aabb.to(dtype)
    lo, hi = box[:3], box[3:]
    cell_scale = R / (hi - lo)  # OccupancyGrid.occupied_along's arithmetic
    occ = occupied.reshape(-1)
    occ = (occ.view(torch.uint8) if occ.dtype == torch.bool else occ).contiguous()
    u = torch.linspace(0.0, 1.0, S + 1, dtype=dtype)
    return tuple(_kernels._ext.candidates(
        origins.contiguous(), directions.contiguous(), near.contiguous(), far.contiguous(), box.contiguous(),
        cell_scale.contiguous(), occ, R, u, None if uniforms is None else uniforms.contiguous(), bool(skip_empty),
        addcmul_fuses(dtype), bool(packed)))
