"""Taking a trained field out: meshes, coloured point clouds and camera scenes other 3D tools open.

* :func:`extract_mesh`: the density sampled on a grid over a box (in chunks: memory is the float32
  volume plus one chunk of points), marching cubes (:func:`skimage.measure.marching_cubes`) at a
  density ``level``, optional vertex colours, the largest pieces kept, decimation.
* :func:`extract_points`: one point per training pixel at its expected depth, with its colour.
* :func:`camera_scene`: camera frustums (with their images), the scene box and the tag, built by
  :func:`toolkit.viz.build_scene`.
* :func:`save_mesh` / :func:`save_scene`: ``.ply``, ``.obj``, ``.stl``, ``.vtk``, ``.glb``, written
  atomically (a failed write leaves no file behind).

The default level
-----------------
A density ``sigma`` (per world unit) makes a segment of length ``h`` absorb ``alpha = 1 - exp(-sigma h)``
of the light. :func:`default_level` is the density at which one voxel (``h`` = the grid spacing)
absorbs a tenth of it: ``sigma = -ln(0.9) / h`` (about ``0.105 / h``). The half-opacity level
``ln 2 / h`` sits deep inside the soft surfaces a trained field learns: on a 4-minute ``fast`` Lego
run its mesh covers only 16 % of the pixels the field renders opaque, a sixth of it about 95 %
(``benchmarks/results/export_mesh.md``). A finer grid asks for a higher density.

Units are world units throughout (the same as the cameras' positions and the checkpoint's box).
"""

from __future__ import annotations

import math
import os
from pathlib import Path
from typing import Callable, Optional

import numpy as np
import torch

from ._atomic import atomic_path
from .errors import ToolkitError

__all__ = ["MESH_FORMATS", "SCENE_FORMATS", "grid_shape", "default_level", "sample_density", "mesh_from_volume", "extract_mesh",
           "ray_colors", "extract_points", "render_mesh", "camera_scene", "scene_polydata", "save_mesh", "save_scene"]

MESH_FORMATS = (".ply", ".obj", ".stl", ".vtk", ".glb")
SCENE_FORMATS = (".glb", ".ply", ".obj", ".stl", ".vtk")


def _pv():
    import pyvista as pv

    from .viz import has_display

    if not has_display():
        pv.OFF_SCREEN = True
    return pv


def _aabb(aabb) -> np.ndarray:
    box = np.asarray(aabb, dtype=np.float64).reshape(-1)
    if box.shape != (6,) or not np.isfinite(box).all() or (box[3:] <= box[:3]).any():
        raise ToolkitError(f"the box must be 6 finite numbers x0,y0,z0,x1,y1,z1 with x1>x0, y1>y0, z1>z0, got {box.tolist()}")
    return box


def grid_shape(aabb, resolution: int) -> tuple[tuple[int, int, int], float]:
    """The sample grid over ``aabb``: ``resolution`` samples along its longest side, the same spacing
    (cubic voxels) along the others. Returns ``((nx, ny, nz), spacing)``.

    Example:
        >>> grid_shape([0, 0, 0, 2, 1, 1], 5)
        ((5, 3, 3), 0.5)
    """
    box = _aabb(aabb)
    if not (isinstance(resolution, (int, np.integer)) and resolution >= 2):
        raise ToolkitError(f"the resolution must be an integer >= 2, got {resolution!r}")
    ext = box[3:] - box[:3]
    h = float(ext.max()) / (resolution - 1)
    shape = tuple(int(max(2, math.floor(e / h + 1e-6) + 1)) for e in ext)
    return shape, h


DEFAULT_VOXEL_OPACITY = 0.1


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
    lo = torch.tensor(_aabb(aabb)[:3], dtype=torch.float32, device=device)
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
    from .rays import RayBundle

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

    pv = _pv()
    if keep is not None and keep < 1:
        raise ToolkitError(f"keep must be at least 1, got {keep}")
    if target_faces is not None and target_faces < 4:
        raise ToolkitError(f"target_faces must be at least 4, got {target_faces}")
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
    if keep is not None and keep < 1:
        raise ToolkitError(f"keep must be at least 1, got {keep}")
    if target_faces is not None and target_faces < 4:
        raise ToolkitError(f"target_faces must be at least 4, got {target_faces}")
    box = _aabb(aabb)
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


@torch.no_grad()
def extract_points(model, cameras, near: float, far: float, acc_thresh: float = 0.5, max_points: Optional[int] = None,
                   chunk: int = 8192, seed: int = 0):
    """A coloured point cloud: one point per pixel of ``cameras`` whose opacity is at least ``acc_thresh``.

    The point sits at the pixel's expected depth normalised by its opacity, ``t = depth / opacity``,
    along its ray (``origin + t * direction``); its colour is the rendered colour on black divided by
    the opacity (the surface's own colour, not mixed with the background). With ``max_points``, a
    uniform random subset (seeded) of that size is kept.

    Returns:
        a ``pyvista.PolyData`` of ``P`` points with ``"rgb"`` ``(P, 3)`` uint8 point colours.

    Example:
        >>> from toolkit.models import build_model
        >>> from toolkit.cameras import Cameras, orbit_poses
        >>> model = build_model({"model": "vanilla", "width": 8, "depth": 2, "skips": [], "num_samples": 4})
        >>> cloud = extract_points(model, Cameras.from_focal(5.0, orbit_poses(2, 4.0), 4, 6), 2.0, 6.0, acc_thresh=0.0)
        >>> cloud.n_points, cloud.point_data["rgb"].shape
        (48, (48, 3))
    """
    from .rays import camera_rays

    pv = _pv()
    if max_points is not None and max_points < 1:
        raise ToolkitError(f"max_points must be at least 1, got {max_points}")
    was_training = model.training
    model.eval()
    params = list(model.parameters())
    dev = params[0].device if params else torch.device("cpu")
    black = torch.zeros(3, device=dev)
    pts, cols = [], []
    try:
        for i in range(len(cameras)):
            rays = camera_rays(cameras.to(dev), i, near, far).flatten()
            out = model.render_rays(rays, ("rgb", "depth", "opacity"), chunk, black)
            acc = out["opacity"][:, 0]
            m = acc >= acc_thresh
            a = acc[m].clamp_min(1e-6)
            t = out["depth"][m, 0] / a
            pts.append((rays.origins.cpu()[m] + t[:, None] * rays.directions.cpu()[m]).double())
            cols.append((out["rgb"][m] / a[:, None]).clamp(0, 1))
    finally:
        model.train(was_training)
    points = torch.cat(pts).numpy() if pts else np.zeros((0, 3))
    colors = torch.cat(cols).numpy() if cols else np.zeros((0, 3))
    if max_points is not None and len(points) > max_points:
        sel = np.sort(np.random.default_rng(seed).choice(len(points), max_points, replace=False))
        points, colors = points[sel], colors[sel]
    cloud = pv.PolyData(points) if len(points) else pv.PolyData()
    if len(points):
        cloud.point_data["rgb"] = np.clip(np.round(colors * 255.0), 0, 255).astype(np.uint8)
    return cloud


def render_mesh(mesh, c2w, K, height: int, width: int, near: Optional[float] = None,
                far: Optional[float] = None) -> tuple[np.ndarray, np.ndarray]:
    """``mesh`` seen by a pinhole camera, rendered by pyvista offscreen: ``(image, depth)``.

    The camera ``c2w`` ``(4, 4)`` (OpenCV axes) with intrinsics ``K`` ``(3, 3)`` (square pixels:
    ``fy`` sets the field of view; the principal point shifts the window) is rebuilt as a VTK
    camera. ``image`` is ``(H, W, 3)`` uint8 (the ``"rgb"`` vertex colours if any, else grey, lit,
    on white). ``depth`` is ``(H, W)`` float64, the distance along each pixel-centre ray (the
    z-buffer's depth along the optical axis divided by the cosine of the ray's angle to it, so it
    compares with a field's depth along unit rays), ``nan`` where no surface is seen. The clipping
    planes ``near``/``far`` default to the mesh's bounding sphere seen from the camera (a tight
    range keeps the z-buffer precise).

    Example:
        >>> import pyvista
        >>> from toolkit.cameras import look_at
        >>> c2w = look_at(torch.tensor([0.0, 0, 4]), torch.zeros(3), torch.tensor([0.0, 1, 0])).numpy()
        >>> K = np.array([[40.0, 0, 16], [0, 40, 16], [0, 0, 1]])
        >>> img, d = render_mesh(pyvista.Sphere(radius=1.0, theta_resolution=64, phi_resolution=64), c2w, K, 32, 32)
        >>> img.shape, round(float(d[16, 16]), 2), bool(np.isnan(d[0, 0]))
        ((32, 32, 3), 3.0, True)
    """
    pv = _pv()
    c2w = np.asarray(c2w, dtype=np.float64).reshape(4, 4)
    K = np.asarray(K, dtype=np.float64).reshape(3, 3)
    b = np.asarray(mesh.bounds, dtype=np.float64)
    centre, radius = 0.5 * (b[0::2] + b[1::2]), 0.5 * float(np.linalg.norm(b[1::2] - b[0::2]))
    dist = float(np.linalg.norm(centre - c2w[:3, 3]))
    far = far if far is not None else 1.01 * (dist + radius)
    near = near if near is not None else max(1e-4 * far, 0.99 * (dist - radius))
    # one sample per pixel, at its centre: with multisampling (pyvista's default) the depth read back
    # is one sub-sample's, off the centre (measured: 0.1 px across and 0.4 px down with 4 samples)
    pl = pv.Plotter(off_screen=True, window_size=[int(width), int(height)])
    try:
        pl.render_window.SetMultiSamples(0)
        pl.set_background("white")
        if "rgb" in mesh.point_data:
            pl.add_mesh(mesh, scalars="rgb", rgb=True, smooth_shading=True)
        else:
            pl.add_mesh(mesh, color="lightgrey", smooth_shading=True)
        cam = pl.camera
        eye, fwd, up = c2w[:3, 3], c2w[:3, 2], -c2w[:3, 1]
        cam.position, cam.focal_point, cam.up = tuple(eye), tuple(eye + fwd), tuple(up)
        cam.view_angle = math.degrees(2.0 * math.atan(0.5 * height / K[1, 1]))
        cam.SetWindowCenter(-2.0 * (K[0, 2] - 0.5 * width) / width, 2.0 * (K[1, 2] - 0.5 * height) / height)
        cam.clipping_range = (near, far)
        pl.camera_set = True  # keep this camera: show() would otherwise reset it to fit the mesh
        pl.show(auto_close=False)
        image = np.asarray(pl.screenshot(return_img=True))[..., :3].copy()
        z = -np.asarray(pl.get_image_depth(fill_value=np.nan, reset_camera_clipping_range=False), dtype=np.float64)
        z[~(z < near + 0.9999 * (far - near))] = np.nan  # the far plane: background
    finally:
        pl.close()
    u = (np.arange(width) + 0.5 - K[0, 2]) / K[0, 0]
    v = (np.arange(height) + 0.5 - K[1, 2]) / K[1, 1]
    return image, z * np.sqrt(1.0 + u[None, :] ** 2 + v[:, None] ** 2)

def camera_scene(c2ws, K, height: int, width: int, images=None, aabb=None, tag_size: Optional[float] = None,
                 mesh=None, frustum_depth: Optional[float] = None, window_size=(1024, 768)):
    """A ``pyvista.Plotter`` (offscreen) with the cameras, their images, the scene box and the tag.

    The frustums, images and tag come from :func:`toolkit.viz.build_scene`; this adds the box
    ``aabb`` (black outline) and an optional ``mesh`` (e.g. from :func:`extract_mesh`). The tag is
    the square of side ``tag_size`` centred at the origin in the plane z = 0 (the world frame of a
    capture). Save it with :func:`save_scene` or :func:`toolkit.viz.save_scene_png`.

    Args:
        c2ws: ``(N, 4, 4)`` camera-to-world (OpenCV axes); K: ``(3, 3)``; height, width: image size.
        images: optional ``(N, H, W, 3)`` textures for the frustums' far faces.

    Example:
        >>> from toolkit.cameras import orbit_poses
        >>> K = np.array([[20.0, 0, 8], [0, 20, 6], [0, 0, 1]])
        >>> pl = camera_scene(orbit_poses(3, 3.0).numpy(), K, 12, 16, aabb=[-1, -1, -1, 1, 1, 1], tag_size=0.2,
        ...                   window_size=(64, 48))
        >>> len(pl.renderer.actors)   # 3 frustums, the tag's square and top edge, the box
        6
        >>> pl.close()
    """
    from .viz import build_scene

    tag = None
    if tag_size is not None:
        from .calibration import tag_object_points

        tag = tag_object_points(float(tag_size))
    pl = build_scene(c2ws, K, height, width, images=images, tag_corners=tag, frustum_depth=frustum_depth,
                     off_screen=True, window_size=window_size, show_axes=False)
    if aabb is not None:
        pv = _pv()
        b = _aabb(aabb)
        pl.add_mesh(pv.Box(bounds=(b[0], b[3], b[1], b[4], b[2], b[5])).outline(), color="black", line_width=2)
    if mesh is not None:
        if "rgb" in mesh.point_data:
            pl.add_mesh(mesh, scalars="rgb", rgb=True)
        else:
            pl.add_mesh(mesh, color="lightgrey")
    pl.reset_camera()
    return pl


def scene_polydata(plotter, line_radius: Optional[float] = None):
    """Every mesh of ``plotter`` merged into one ``pyvista.PolyData`` with ``"rgb"`` uint8 point colours.

    For formats without lines or textures (PLY, OBJ, STL): each actor's colour becomes its points'
    colour (a textured face takes its texture's mean colour), and lines become thin tubes of radius
    ``line_radius`` (default 0.2 % of the scene's diagonal) so that they survive as triangles.

    Example:
        >>> from toolkit.cameras import orbit_poses
        >>> K = np.array([[20.0, 0, 8], [0, 20, 6], [0, 0, 1]])
        >>> pl = camera_scene(orbit_poses(2, 3.0).numpy(), K, 12, 16, window_size=(64, 48))
        >>> merged = scene_polydata(pl); pl.close()
        >>> merged.n_points > 0, merged.n_lines, merged.point_data["rgb"].dtype.name
        (True, 0, 'uint8')
    """
    pv = _pv()

    actors = [a for a in plotter.renderer.actors.values() if getattr(a, "mapper", None) is not None
              and getattr(a.mapper, "dataset", None) is not None]
    if line_radius is None:
        b = np.asarray(plotter.bounds, dtype=np.float64)
        line_radius = 0.002 * float(np.linalg.norm(b[1::2] - b[0::2]))
    parts = []
    for a in actors:
        ds = a.mapper.dataset
        if not isinstance(ds, pv.PolyData) or ds.n_points == 0:
            continue
        tex = a.texture
        if tex is not None:
            img = np.asarray(tex.to_array())
            col = img.reshape(-1, img.shape[-1])[:, :3].mean(0) / 255.0
        else:
            col = np.asarray(a.prop.color.float_rgb, dtype=np.float64)
        pieces = []
        if ds.n_faces:
            pieces.append(pv.PolyData(ds.points.copy(), faces=ds.faces).triangulate())
        if ds.n_lines:
            pieces.append(pv.PolyData(ds.points.copy(), lines=ds.lines).tube(radius=line_radius, n_sides=6, capping=True).triangulate())
        for piece in pieces:
            if "rgb" in ds.point_data and ds.n_points == piece.n_points:
                piece.point_data["rgb"] = np.asarray(ds.point_data["rgb"], dtype=np.uint8)
            else:
                piece.point_data["rgb"] = np.tile(np.clip(np.round(col * 255), 0, 255).astype(np.uint8), (piece.n_points, 1))
            parts.append(piece)
    if not parts:
        raise ToolkitError("the scene has nothing to export")
    merged = parts[0].merge(parts[1:], merge_points=False) if len(parts) > 1 else parts[0]
    merged = merged.extract_surface() if not isinstance(merged, pv.PolyData) else merged
    keep = {"rgb"}
    for name in list(merged.point_data.keys()):
        if name not in keep:
            del merged.point_data[name]
    merged.cell_data.clear()
    return merged


def _check_format(path, formats) -> str:
    ext = Path(path).suffix.lower()
    if ext not in formats:
        raise ToolkitError(f"cannot write {os.fspath(path)!r}: the format is chosen by the extension, one of {', '.join(formats)}")
    return ext


def _atomic_write(path, writer) -> Path:
    """Call ``writer(tmp)`` with a temporary path that keeps ``path``'s extension, then rename it to ``path``."""
    path = Path(path)
    with atomic_path(path) as tmp:
        named = tmp + path.suffix.lower()
        try:
            writer(named)
            os.replace(named, tmp)
        finally:
            if os.path.exists(named):
                os.remove(named)
    return path


def save_mesh(mesh, path) -> Path:
    """Write a mesh or point cloud atomically; the extension picks the format.

    ``.ply`` (binary, with the ``"rgb"`` colours), ``.vtk`` (every array), ``.obj`` and ``.stl``
    (geometry only: neither carries vertex colours), ``.glb`` (binary glTF with vertex colours,
    through ``pyvista.Plotter.export_gltf``, which works offscreen; glTF is y-up, so the scene is
    turned z-up -> y-up as the exporter does by default). A point cloud (no faces) goes to ``.ply``
    or ``.vtk`` only.

    Example:
        >>> import tempfile, pyvista
        >>> sphere = pyvista.Sphere(theta_resolution=8, phi_resolution=8)
        >>> p = save_mesh(sphere, os.path.join(tempfile.mkdtemp(), "s.ply"))
        >>> pyvista.read(p).n_points == sphere.n_points
        True
    """
    ext = _check_format(path, MESH_FORMATS)
    if mesh.n_points == 0:
        raise ToolkitError("nothing to write: the mesh has no points")
    is_cloud = mesh.n_cells == 0 or mesh.n_faces == 0
    if is_cloud and ext not in (".ply", ".vtk"):
        raise ToolkitError(f"a point cloud is written as .ply or .vtk, not {ext}")
    has_rgb = "rgb" in mesh.point_data
    if ext == ".glb":
        pv = _pv()

        def write(tmp):
            pl = pv.Plotter(off_screen=True)
            try:
                if has_rgb:
                    pl.add_mesh(mesh, scalars="rgb", rgb=True)
                else:
                    pl.add_mesh(mesh, color="lightgrey")
                pl.export_gltf(tmp)
            finally:
                pl.close()
    elif ext == ".ply":
        def write(tmp):
            if is_cloud:
                # vtk's PLY writer only writes points that belong to cells: give each point a vertex cell
                cloud = mesh.copy()
                cloud.verts = np.hstack([np.ones((mesh.n_points, 1), np.int64), np.arange(mesh.n_points)[:, None]]).ravel()
                target = cloud
            else:
                target = mesh
            target.save(tmp, texture="rgb" if has_rgb else None, binary=True)
    else:
        def write(tmp):
            mesh.save(tmp)
    return _atomic_write(path, write)


def save_scene(plotter, path) -> Path:
    """Write a :func:`camera_scene` atomically; the extension picks the format.

    ``.glb`` keeps everything: lines, colours and the images as textures (glTF is y-up: the scene
    is turned z-up -> y-up, as ``Plotter.export_gltf`` does by default). ``.ply``, ``.obj``,
    ``.stl`` get :func:`scene_polydata` (lines as tubes, one colour per actor, no textures; only
    PLY keeps the colours); ``.vtk`` the same merged mesh.

    Example:
        >>> import tempfile, pyvista
        >>> from toolkit.cameras import orbit_poses
        >>> K = np.array([[20.0, 0, 8], [0, 20, 6], [0, 0, 1]])
        >>> pl = camera_scene(orbit_poses(2, 3.0).numpy(), K, 12, 16, window_size=(64, 48))
        >>> p = save_scene(pl, os.path.join(tempfile.mkdtemp(), "cams.glb")); pl.close()
        >>> [b.n_points for b in pyvista.read(p).recursive_iterator(skip_empty=True)]   # two frustums (apex + 4 corners)
        [5, 5]
    """
    ext = _check_format(path, SCENE_FORMATS)
    if ext == ".glb":
        return _atomic_write(path, plotter.export_gltf)
    merged = scene_polydata(plotter)
    return _atomic_write(path, lambda tmp: merged.save(tmp, texture="rgb", binary=True) if ext == ".ply" else merged.save(tmp))
