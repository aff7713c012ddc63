"""Writing meshes, point clouds and camera scenes: ``.ply``, ``.obj``, ``.stl``, ``.vtk``, ``.glb``,
chosen by the file's extension and written atomically (a failed write leaves no file behind; VTK's
writers write to a staging folder first, as they do not report a full disk: :func:`save_mesh`).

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
inline (base64); :func:`pack_glb` turns that into the binary container a ``.glb`` is (a JSON chunk
and one BIN chunk holding every buffer), which is what viewers expect of the extension.
"""

from __future__ import annotations

import base64
import errno
import json
import os
import shutil
import struct
import tempfile
from pathlib import Path

import numpy as np

from .._atomic import WriteError, atomic_open, disk_full
from ..errors import ToolkitError
from ..viz import import_pyvista
from .scene import scene_polydata

__all__ = ["MESH_FORMATS", "SCENE_FORMATS", "save_mesh", "save_scene", "pack_glb"]

MESH_FORMATS = (".ply", ".obj", ".stl", ".vtk", ".glb")
SCENE_FORMATS = (".glb", ".ply", ".obj", ".stl", ".vtk")


def _check_format(path, formats) -> str:
    ext = Path(path).suffix.lower()
    if ext not in formats:
        raise ToolkitError(f"cannot write {os.fspath(path)!r}: the format is chosen by the extension, one of {', '.join(formats)}")
    return ext


def _atomic_write(path, writer) -> Path:
    """Call ``writer(staged)`` with a path of ``path``'s extension in a private temporary folder, then copy
    the file to ``path`` atomically (:func:`toolkit._atomic.atomic_open`).

    VTK's writers do not report a full disk (PLY and OBJ stop short without an error, STL and VTK
    delete the file and say only that they failed), so they write to the staging folder and Python's
    copy is what meets the target's disk: a fault there is one :class:`toolkit._atomic.WriteError`
    naming ``path``, and no cut file is ever left under its name. A staging folder left full counts
    as a failed write too.
    """
    path = Path(path)
    with tempfile.TemporaryDirectory(prefix="toolkit-export-") as stage:
        staged = os.path.join(stage, "staged" + path.suffix.lower())
        writer(staged)
        if disk_full(stage):
            raise WriteError(errno.ENOSPC, os.strerror(errno.ENOSPC), staged)
        with open(staged, "rb") as src, atomic_open(path, "wb") as fh:
            shutil.copyfileobj(src, fh)
    return path


def pack_glb(gltf: dict) -> bytes:
    """The binary glTF 2.0 container (``.glb``) of a JSON glTF whose buffers are base64 data URIs.

    Every buffer moves into the one BIN chunk (each at a 4-byte boundary; the buffer views are
    re-pointed at it); images and everything else stay as they are.

    Example:
        >>> data = "data:application/octet-stream;base64," + base64.b64encode(b"abc").decode()
        >>> glb = pack_glb({"asset": {"version": "2.0"}, "buffers": [{"byteLength": 3, "uri": data}],
        ...                 "bufferViews": [{"buffer": 0, "byteLength": 3}]})
        >>> glb[:4], struct.unpack("<I", glb[4:8])[0], len(glb) % 4, b"abc" in glb
        (b'glTF', 2, 0, True)
    """
    gltf = json.loads(json.dumps(gltf))  # a copy
    blob, offsets = bytearray(), []
    for buffer in gltf.get("buffers", []):
        uri = buffer.pop("uri", "")
        if not uri.startswith("data:"):
            raise ToolkitError("pack_glb needs the buffers inline (data URIs)")
        offsets.append(len(blob))
        blob += base64.b64decode(uri.split(",", 1)[1])
        blob += b"\0" * (-len(blob) % 4)
    for view in gltf.get("bufferViews", []):
        view["byteOffset"] = view.get("byteOffset", 0) + offsets[view.get("buffer", 0)]
        view["buffer"] = 0
    if offsets:
        gltf["buffers"] = [{"byteLength": len(blob)}]
    text = json.dumps(gltf, separators=(",", ":")).encode()
    text += b" " * (-len(text) % 4)
    chunks = struct.pack("<I4s", len(text), b"JSON") + text
    if blob:
        chunks += struct.pack("<I4s", len(blob), b"BIN\0") + bytes(blob)
    return struct.pack("<4sII", b"glTF", 2, 12 + len(chunks)) + chunks


def _export_glb(plotter, path: str) -> None:
    """``plotter``'s scene as a binary ``.glb`` at ``path`` (VTK's JSON glTF, packed)."""
    plotter.export_gltf(path)
    with open(path, "rb") as fh:
        gltf = json.load(fh)
    with open(path, "wb") as fh:
        fh.write(pack_glb(gltf))


def _write_gltf(mesh, path: str) -> None:
    """``mesh`` alone in an offscreen plotter, exported as glTF (axes: see the module's docstring)."""
    pl = import_pyvista().Plotter(off_screen=True)
    try:
        if "rgb" in mesh.point_data:
            pl.add_mesh(mesh, scalars="rgb", rgb=True)
        else:
            pl.add_mesh(mesh, color="lightgrey")
        _export_glb(pl, path)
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
        return _atomic_write(path, lambda tmp: _export_glb(plotter, tmp))
    merged = scene_polydata(plotter)
    return _atomic_write(path, lambda tmp: merged.save(tmp, texture="rgb", binary=True) if ext == ".ply" else merged.save(tmp))
