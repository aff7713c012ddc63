"""Meshes of a density field: the density sampled on a grid over a box, marching cubes at one
density, vertex colours.

* :func:`grid_shape` and :func:`sample_density`: the grid (cubic voxels) and the density on it, in
  chunks (memory is the float32 volume plus one chunk of points);
* :func:`default_level`: the density the surface is extracted at unless told;
* :func:`mesh_from_volume`: marching cubes (:func:`skimage.measure.marching_cubes`) of a sampled
  volume, the largest pieces kept, decimation;
* :func:`extract_mesh`: both, plus vertex colours (:func:`ray_colors` or a colour function).

The default level
-----------------
A density ``sigma`` (per world unit) makes a segment of length ``h`` absorb ``alpha = 1 - exp(-sigma h)``
of the light. :func:`default_level` is the density at which one voxel (``h`` = the grid spacing)
absorbs a tenth of it: ``sigma = -ln(0.9) / h`` (about ``0.105 / h``). The half-opacity level
``ln 2 / h`` sits deep inside the soft surfaces a trained field learns, so its mesh has holes where
the field renders opaque pixels (how much each level covers on a trained Lego field:
``benchmarks/results/export_mesh.md`` and ``docs/export.md``). A finer grid asks for a higher density.

Units are world units throughout (the same as the cameras' positions and the checkpoint's box).
"""

from __future__ import annotations

import math
from typing import Callable, Optional

import numpy as np
import torch

from .._checks import check_aabb
from ..errors import ToolkitError
from ..viz import import_pyvista

__all__ = ["DEFAULT_VOXEL_OPACITY", "box_array", "grid_shape", "default_level", "sample_density", "ray_colors",
           "mesh_from_volume", "extract_mesh"]

DEFAULT_VOXEL_OPACITY = 0.1


def box_array(aabb, name: str = "the box") -> np.ndarray:
    """The box ``[x0, y0, z0, x1, y1, z1]`` (world units) as six float64 numbers, checked by
    :func:`toolkit._checks.check_aabb` (six finite numbers, each maximum above its minimum).

    Raises:
        ToolkitError: the box is not such six numbers (the message names ``name``).

    Example:
        >>> box_array([0, 0, 0, 2, 1, 1]).tolist()
        [0.0, 0.0, 0.0, 2.0, 1.0, 1.0]
    """
    try:
        check_aabb(aabb, name)
    except ValueError as e:
        raise ToolkitError(str(e)) from None
    return np.asarray(aabb, dtype=np.float64).reshape(-1)


def _check_pieces(keep: Optional[int], target_faces: Optional[int]) -> None:
    """``keep`` and ``target_faces`` of :func:`extract_mesh`, checked before any sampling."""
    if keep is not None and keep < 1:
        raise ToolkitError(f"keep must be at least 1, got {keep}")
    if target_faces is not None and target_faces < 4:
        raise ToolkitError(f"target_faces must be at least 4, got {target_faces}")


def grid_shape(aabb, resolution: int) -> tuple[tuple[int, int, int], float]:
    """The sample grid over ``aabb``: ``resolution`` samples along its longest side, the same spacing
    (cubic voxels) along the others. Returns ``((nx, ny, nz), spacing)``.

    Example:
        >>> grid_shape([0, 0, 0, 2, 1, 1], 5)
        ((5, 3, 3), 0.5)
    """
    box = box_array(aabb)
    if not (isinstance(resolution, (int, np.integer)) and resolution >= 2):
        raise ToolkitError(f"the resolution must be an integer >= 2, got {resolution!r}")
    ext = box[3:] - box[:3]
    h = float(ext.max()) / (resolution - 1)
    shape = tuple(int(max(2, math.floor(e / h + 1e-6) + 1)) for e in ext)
    return shape, h



def default_level(voxel: float, opacity: float = DEFAULT_VOXEL_OPACITY) -> float:
    """The density at which one voxel of side ``voxel`` has ``opacity``: ``-ln(1 - opacity) / voxel``.

    Example:
        >>> round(default_level(0.01), 3)
        10.536
        >>> round(1 - math.exp(-default_level(0.01) * 0.01), 6)   # the opacity of one voxel
        0.1
    """
    if not 0.0 < opacity < 1.0:
        raise ValueError(f"opacity must lie in (0, 1), got {opacity}")
    return -math.log1p(-opacity) / voxel


@torch.no_grad()
def sample_density(density_fn: Callable, aabb, resolution: int = 256, chunk: int = 262144, device=None) -> tuple[np.ndarray, float]:
    """The density on the grid of :func:`grid_shape`: a float32 ``(nx, ny, nz)`` volume and the spacing.

    ``density_fn`` maps positions ``(N, 3)`` (float32 tensors) to densities ``(N,)``. Positions are
    made ``chunk`` at a time from their flat indices, so memory beyond the volume is one chunk.
    A ``nan`` density is stored as 0, an infinite one as the largest float32.

    Example:
        >>> vol, h = sample_density(lambda x: x.norm(dim=-1), [-1, -1, -1, 1, 1, 1], 3, chunk=5)
        >>> vol.shape, h, float(vol[1, 1, 1]), round(float(vol[0, 0, 0]), 4)
        ((3, 3, 3), 1.0, 0.0, 1.7321)
    """
    (nx, ny, nz), h = grid_shape(aabb, resolution)
    if chunk < 1:
        raise ValueError(f"chunk must be positive, got {chunk}")
    lo = torch.tensor(box_array(aabb)[:3], dtype=torch.float32, device=device)
    vol = np.empty(nx * ny * nz, dtype=np.float32)
    total = vol.size
    for start in range(0, total, chunk):
        idx = torch.arange(start, min(start + chunk, total), device=device)
        ijk = torch.stack([idx // (ny * nz), (idx // nz) % ny, idx % nz], dim=-1)
        pts = lo + ijk.to(torch.float32) * h
        d = torch.nan_to_num(density_fn(pts).reshape(-1).float(), nan=0.0)  # inf -> the largest float32
        vol[start:start + len(idx)] = d.cpu().numpy()
    return vol.reshape(nx, ny, nz), h


@torch.no_grad()
def ray_colors(model, points, normals, length: float, chunk: int = 8192) -> np.ndarray:
    """The colour a ray model sees at surface ``points`` ``(N, 3)`` looking along ``-normals``.

    Each ray starts ``length / 2`` outside the point along its normal and runs ``length`` inwards;
    it is rendered on a black background and divided by its opacity, so the colour is the
    opacity-weighted mean colour of the surface it meets (not mixed with any background).
    ``model(rays, outputs=("rgb", "opacity"), background=...)`` is the toolkit's model contract.
    Returns ``(N, 3)`` floats in [0, 1] (black where a ray meets nothing).

    Example:
        >>> from toolkit.models import build_model
        >>> model = build_model({"model": "vanilla", "width": 8, "depth": 2, "skips": [], "num_samples": 4}).eval()
        >>> ray_colors(model, np.zeros((5, 3)), np.tile([0.0, 0, 1], (5, 1)), 0.1).shape
        (5, 3)
    """
    from ..rays import RayBundle

    dev = next(model.parameters()).device if any(True for _ in model.parameters()) else torch.device("cpu")
    p = torch.as_tensor(np.asarray(points), dtype=torch.float32, device=dev).reshape(-1, 3)
    n = torch.as_tensor(np.asarray(normals), dtype=torch.float32, device=dev).reshape(-1, 3)
    n = n / n.norm(dim=-1, keepdim=True).clamp_min(1e-12)
    out = np.zeros((len(p), 3), dtype=np.float32)
    black = torch.zeros(3, device=dev)
    was_training = model.training
    model.eval()
    try:
        for s in range(0, len(p), chunk):
            o = p[s:s + chunk] + 0.5 * length * n[s:s + chunk]
            rays = RayBundle.from_tensors(o, -n[s:s + chunk], 0.0, float(length))
            r = model(rays, outputs=("rgb", "opacity"), background=black)
            acc = r["opacity"].reshape(-1, 1).float()
            col = r["rgb"].reshape(-1, 3).float() / acc.clamp_min(1e-6)
            out[s:s + chunk] = col.clamp(0, 1).cpu().numpy()
    finally:
        model.train(was_training)
    return out


def _keep_largest(mesh, keep: int):
    """The ``keep`` connected pieces of ``mesh`` with the most faces."""
    conn = mesh.connectivity(extraction_mode="all")
    region = np.asarray(conn.cell_data["RegionId"])
    counts = np.bincount(region)
    if len(counts) <= keep:
        out = conn
    else:
        top = np.argsort(-counts, kind="stable")[:keep]
        out = conn.extract_cells(np.flatnonzero(np.isin(region, top))).extract_surface(algorithm="dataset_surface")
    for name in ("RegionId", "vtkOriginalPointIds", "vtkOriginalCellIds"):
        for data in (out.point_data, out.cell_data):
            if name in data:
                del data[name]
    return out


def mesh_from_volume(volume: np.ndarray, origin, voxel: float, level: Optional[float] = None, keep: Optional[int] = None,
                     target_faces: Optional[int] = None):
    """Marching cubes of a sampled density ``volume`` ``(nx, ny, nz)`` (sample ``[i, j, k]`` at
    ``origin + voxel * (i, j, k)``, world units), as from :func:`sample_density`.

    ``level`` defaults to :func:`default_level` of ``voxel``; ``keep`` and ``target_faces`` as in
    :func:`extract_mesh`. Sampling once and calling this for several levels tries levels cheaply.
    Returns a ``pyvista.PolyData`` of triangles with outward point normals (``"Normals"``);
    ``field_data`` records ``level`` and ``voxel``.

    Raises:
        ToolkitError: the volume never crosses ``level`` (an empty surface).

    Example:
        >>> vol, h = sample_density(lambda x: 100.0 * (x.norm(dim=-1) < 0.5).float(), [-1, -1, -1, 1, 1, 1], 24)
        >>> [mesh_from_volume(vol, (-1, -1, -1), h, level).n_points > 0 for level in (1.0, 50.0)]
        [True, True]
    """
    from skimage.measure import marching_cubes

    pv = import_pyvista()
    _check_pieces(keep, target_faces)
    volume = np.asarray(volume, dtype=np.float32)
    if volume.ndim != 3 or min(volume.shape) < 2:
        raise ValueError(f"volume must be (nx, ny, nz) with every size >= 2, got {volume.shape}")
    h = float(voxel)
    level = default_level(h) if level is None else float(level)
    vmin, vmax = float(volume.min()), float(volume.max())
    if not vmin < level < vmax:
        raise ToolkitError(f"empty surface: the density in the box lies in [{vmin:.4g}, {vmax:.4g}] and never crosses "
                           f"level {level:.4g}; choose a level in that range or check the box")
    verts, faces, _, _ = marching_cubes(volume, level=level, spacing=(h, h, h), gradient_direction="descent")
    verts = verts.astype(np.float64) + np.asarray(origin, dtype=np.float64).reshape(3)
    # skimage winds the triangles so that their normals point up the density's gradient; reversed,
    # the faces (and the point normals computed from them) point out of the dense region
    faces = faces[:, ::-1]
    cells = np.hstack([np.full((len(faces), 1), 3, dtype=np.int64), faces.astype(np.int64)]).ravel()
    mesh = pv.PolyData(verts, faces=cells)
    if keep is not None:
        mesh = _keep_largest(mesh, int(keep))
    if target_faces is not None and mesh.n_cells > target_faces:
        mesh = mesh.triangulate().decimate(1.0 - target_faces / mesh.n_cells)
    mesh = mesh.compute_normals(point_normals=True, cell_normals=False, split_vertices=False, auto_orient_normals=False,
                                consistent_normals=False)
    mesh.field_data["level"] = np.array([level])
    mesh.field_data["voxel"] = np.array([h])
    return mesh


def extract_mesh(density_fn: Callable, aabb, resolution: int = 256, level: Optional[float] = None,
                 chunk: int = 262144, keep: Optional[int] = None, target_faces: Optional[int] = None,
                 color_model=None, color_fn: Optional[Callable] = None, device=None):
    """A triangle mesh of the surface where the density equals ``level``, in world units.

    :func:`sample_density` over the box, then :func:`mesh_from_volume`, then vertex colours.

    Args:
        density_fn: positions ``(N, 3)`` -> densities ``(N,)`` (e.g. ``model.density``).
        aabb: the box ``[x0, y0, z0, x1, y1, z1]`` to sample.
        resolution: samples along the box's longest side (cubic voxels; see :func:`grid_shape`).
        level: the density of the surface; default :func:`default_level` of the voxel, ``-ln(0.9) / h``.
        chunk: positions per ``density_fn`` call (memory: the float32 volume plus one chunk).
        keep: keep only the ``keep`` connected pieces with the most faces (floaters go).
        target_faces: decimate (``pyvista.PolyData.decimate``) to about this many faces.
        color_model: a ray model (``model(rays, outputs, background)``); each vertex gets the colour
            seen looking at it along minus its normal (:func:`ray_colors`, rays 4 voxels long).
        color_fn: or positions ``(N, 3)`` -> colours ``(N, 3)`` in [0, 1], queried at the vertices.
        device: where the positions are made (the density function's device).

    Returns:
        a ``pyvista.PolyData`` of triangles with outward point normals (``"Normals"``) and, with a
        colour source, ``"rgb"`` ``(V, 3)`` uint8 point colours. ``mesh.field_data`` records
        ``level`` and ``voxel``.

    Raises:
        ToolkitError: the density never crosses ``level`` inside the box (an empty surface).

    Example:
        >>> sphere = lambda x: 100.0 * (x.norm(dim=-1) < 0.5).float()
        >>> mesh = extract_mesh(sphere, [-1, -1, -1, 1, 1, 1], resolution=32)
        >>> r = np.linalg.norm(mesh.points, axis=1)
        >>> mesh.n_faces > 100, bool(abs(r.mean() - 0.5) < float(mesh.field_data["voxel"][0]))
        (True, True)
    """
    _check_pieces(keep, target_faces)
    box = box_array(aabb)
    vol, h = sample_density(density_fn, box, resolution, chunk, device)
    mesh = mesh_from_volume(vol, box[:3], h, level, keep, target_faces)
    del vol
    if color_model is not None or color_fn is not None:
        if color_model is not None:
            rgb = ray_colors(color_model, mesh.points, mesh.point_data["Normals"], 4.0 * h)
        else:
            with torch.no_grad():
                rgb = color_fn(torch.as_tensor(np.asarray(mesh.points), dtype=torch.float32)).float().cpu().numpy()
        mesh.point_data["rgb"] = np.clip(np.round(rgb * 255.0), 0, 255).astype(np.uint8)
    return mesh
