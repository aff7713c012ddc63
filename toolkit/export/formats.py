"""Writing meshes, point clouds and camera scenes: ``.ply``, ``.obj``, ``.stl``, ``.vtk``, ``.glb``,
chosen by the file's extension and written atomically (a failed write leaves no file behind).

glTF axes
---------
``.glb`` files come from ``pyvista.Plotter.export_gltf`` (VTK's ``vtkGLTFExporter``) with its
default ``rotate_scene=True``. The toolkit's world is z-up (a capture's tag lies in the plane z = 0,
Blender scenes are z-up; the cameras in it use OpenCV axes: x right, y down, z forward), glTF's is
y-up. The vertices keep the toolkit's coordinates and each mesh's node carries a matrix that takes
a toolkit point ``(x, y, z)`` to glTF ``(X, Y, Z) = (y, z, x)``: the toolkit's up (z) becomes glTF's
up (Y), its x glTF's Z and its y glTF's X. That is a rotation (-90 degrees about x, then -90 about
z, no mirror), so a viewer that applies node matrices shows the scene upright; back to the
toolkit's axes: ``(x, y, z) = (Z, X, Y)``. VTK writes the JSON form of glTF 2.0 with its buffers
inline (base64), under the ``.glb`` name it is given.
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from .._atomic import atomic_path
from ..errors import ToolkitError
from ..viz import import_pyvista
from .scene import scene_polydata

__all__ = ["MESH_FORMATS", "SCENE_FORMATS", "save_mesh", "save_scene"]

MESH_FORMATS = (".ply", ".obj", ".stl", ".vtk", ".glb")
SCENE_FORMATS = (".glb", ".ply", ".obj", ".stl", ".vtk")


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


def _write_gltf(mesh, path: str) -> None:
    """``mesh`` alone in an offscreen plotter, exported as glTF (axes: see the module's docstring)."""
    pl = import_pyvista().Plotter(off_screen=True)
    try:
        if "rgb" in mesh.point_data:
            pl.add_mesh(mesh, scalars="rgb", rgb=True)
        else:
            pl.add_mesh(mesh, color="lightgrey")
        pl.export_gltf(path)
    finally:
        pl.close()


def _write_ply(mesh, path: str, is_cloud: bool) -> None:
    """Binary PLY with the ``"rgb"`` colours as vertex colours."""
    if is_cloud:
        # vtk's PLY writer only writes points that belong to cells: give each point a vertex cell
        mesh = mesh.copy()
        mesh.verts = np.hstack([np.ones((mesh.n_points, 1), np.int64), np.arange(mesh.n_points)[:, None]]).ravel()
    mesh.save(path, texture="rgb" if "rgb" in mesh.point_data else None, binary=True)


def save_mesh(mesh, path) -> Path:
    """Write a mesh or point cloud atomically; the extension picks the format.

    ``.ply`` (binary, with the ``"rgb"`` colours), ``.vtk`` (every array), ``.obj`` and ``.stl``
    (geometry only: neither carries vertex colours), ``.glb`` (glTF with vertex colours, through
    ``pyvista.Plotter.export_gltf``, which works offscreen: the toolkit's ``(x, y, z)`` becomes
    glTF's ``(y, z, x)``, so that its z-up is glTF's y-up; see the module's docstring). A point
    cloud (no faces) goes to ``.ply`` or ``.vtk`` only.

    Example:
        >>> import tempfile, pyvista
        >>> sphere = pyvista.Sphere(theta_resolution=8, phi_resolution=8)
        >>> p = save_mesh(sphere, os.path.join(tempfile.mkdtemp(), "s.ply"))
        >>> pyvista.read(p).n_points == sphere.n_points
        True
        >>> p = save_mesh(pyvista.Sphere(radius=0.1, center=(1, 2, 3)), os.path.join(tempfile.mkdtemp(), "s.glb"))
        >>> [round(float(c), 3) for c in next(pyvista.read(p).recursive_iterator(skip_empty=True)).center]   # (y, z, x)
        [2.0, 3.0, 1.0]
    """
    ext = _check_format(path, MESH_FORMATS)
    if mesh.n_points == 0:
        raise ToolkitError("nothing to write: the mesh has no points")
    is_cloud = mesh.n_cells == 0 or mesh.n_faces == 0
    if is_cloud and ext not in (".ply", ".vtk"):
        raise ToolkitError(f"a point cloud is written as .ply or .vtk, not {ext}")
    if ext == ".glb":
        return _atomic_write(path, lambda tmp: _write_gltf(mesh, tmp))
    if ext == ".ply":
        return _atomic_write(path, lambda tmp: _write_ply(mesh, tmp, is_cloud))
    return _atomic_write(path, mesh.save)


def save_scene(plotter, path) -> Path:
    """Write a :func:`~toolkit.export.scene.camera_scene` atomically; the extension picks the format.

    ``.glb`` keeps everything: lines, colours and the images as textures (the toolkit's
    ``(x, y, z)`` becomes glTF's ``(y, z, x)``, its z-up glTF's y-up, as ``Plotter.export_gltf``
    turns it by default; see the module's docstring). ``.ply``, ``.obj``, ``.stl`` get
    :func:`~toolkit.export.scene.scene_polydata` (lines as tubes, one colour per actor, no
    textures; only PLY keeps the colours); ``.vtk`` the same merged mesh.

    Example:
        >>> import tempfile, pyvista
        >>> from toolkit.cameras import orbit_poses
        >>> from toolkit.export import camera_scene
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
