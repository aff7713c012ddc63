"""Taking a trained field out: meshes, coloured point clouds and camera scenes other 3D tools open.

* :mod:`toolkit.export.mesh`: :func:`extract_mesh`, the density sampled on a grid over a box,
  marching cubes at a density ``level`` (default :func:`default_level`: one voxel absorbs a tenth
  of the light), optional vertex colours, the largest pieces kept, decimation;
* :mod:`toolkit.export.points`: :func:`extract_points`, one point per training pixel at its
  expected depth, with its colour;
* :mod:`toolkit.export.scene`: :func:`camera_scene`, camera frustums (with their images), the scene
  box and the tag, built by :func:`toolkit.viz.build_scene`;
* :mod:`toolkit.export.render`: :func:`render_mesh`, a mesh's image and depth from a pinhole camera;
* :mod:`toolkit.export.formats`: :func:`save_mesh` / :func:`save_scene`, ``.ply``, ``.obj``,
  ``.stl``, ``.vtk``, ``.glb`` (its axes: the module's docstring), written atomically;
* :mod:`toolkit.export.commands`: ``toolkit export mesh|points|cameras``.

Units are world units throughout (the same as the cameras' positions and the checkpoint's box).

Example:
    >>> from toolkit.export import extract_mesh
    >>> mesh = extract_mesh(lambda x: 100.0 * (x.norm(dim=-1) < 0.5).float(), [-1, -1, -1, 1, 1, 1], resolution=16)
    >>> mesh.n_points > 0
    True
"""

from .formats import MESH_FORMATS, SCENE_FORMATS, save_mesh, save_scene
from .mesh import (DEFAULT_VOXEL_OPACITY, box_array, default_level, extract_mesh, grid_shape, mesh_from_volume,
                   ray_colors, sample_density)
from .points import extract_points
from .render import render_mesh
from .scene import camera_scene, scene_polydata

__all__ = ["MESH_FORMATS", "SCENE_FORMATS", "DEFAULT_VOXEL_OPACITY", "box_array", "grid_shape", "default_level",
           "sample_density", "mesh_from_volume", "extract_mesh", "ray_colors", "extract_points", "render_mesh",
           "camera_scene", "scene_polydata", "save_mesh", "save_scene"]
