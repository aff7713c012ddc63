"""Camera scenes: the frustums of some cameras (with their images), the scene box, the tag and
optionally a mesh in one ``pyvista.Plotter``, and that scene merged into one coloured mesh for the
formats that hold neither lines nor textures.
"""

from __future__ import annotations

from typing import Optional

import numpy as np

from ..errors import ToolkitError
from ..viz import build_scene, import_pyvista
from .mesh import box_array

__all__ = ["camera_scene", "scene_polydata"]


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
    tag = None
    if tag_size is not None:
        from ..calibration import tag_object_points

        tag = tag_object_points(float(tag_size))
    pl = build_scene(c2ws, K, height, width, images=images, tag_corners=tag, frustum_depth=frustum_depth,
                     off_screen=True, window_size=window_size, show_axes=False)
    if aabb is not None:
        pv = import_pyvista()
        b = box_array(aabb)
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
    pv = import_pyvista()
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
