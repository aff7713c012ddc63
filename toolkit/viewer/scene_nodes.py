"""A :class:`~toolkit.viewer.content.ViewContent` drawn into a viser scene: frustums with their
photos, the box, the world axes, points, a mesh and the tag. Needs viser (the viewer extra)."""

from __future__ import annotations

from typing import Callable, Optional

import numpy as np

from ..camera_path import rotation_to_quaternion
from .content import ViewCamera, ViewContent

__all__ = ["add_content", "box_segments", "frustum_size", "SPLIT_COLOURS", "MAX_POINTS"]

SPLIT_COLOURS = {"train": (220, 40, 60), "val": (40, 120, 220), "test": (40, 170, 90)}
MAX_POINTS = 200_000  # points sent to a browser; more are thinned evenly


def box_segments(aabb) -> np.ndarray:
    """The 12 edges of the box ``[xmin, ymin, zmin, xmax, ymax, zmax]`` as ``(12, 2, 3)`` segments.

    Example:
        >>> box_segments([0, 0, 0, 1, 1, 1]).shape
        (12, 2, 3)
    """
    a = np.asarray(aabb, dtype=np.float64).reshape(2, 3)
    corners = np.array([[a[i, 0], a[j, 1], a[k, 2]] for i in (0, 1) for j in (0, 1) for k in (0, 1)])
    edges = [(p, q) for p in range(8) for q in range(p + 1, 8) if bin(p ^ q).count("1") == 1]
    return np.stack([[corners[p], corners[q]] for p, q in edges])


def frustum_size(content: ViewContent, radius: float) -> float:
    """How deep to draw a frustum: 0.6 x the median distance between neighbouring cameras (a dense
    capture gets small frustums), at most 6 % of the scene's radius.

    Example:
        >>> from toolkit.viewer.content import ViewCamera
        >>> poses = [np.eye(4) for _ in range(3)]
        >>> for i, p in enumerate(poses):
        ...     p[0, 3] = i          # cameras 1 apart on a line
        >>> cams = [ViewCamera(str(i), "train", p, np.eye(3), 4, 4) for i, p in enumerate(poses)]
        >>> round(frustum_size(ViewContent(cams), 100.0), 3)
        0.6
    """
    if len(content.cameras) < 2:
        return 0.06 * radius
    centres = np.stack([c.c2w[:3, 3] for c in content.cameras])
    d = np.linalg.norm(centres[:, None] - centres[None], axis=-1)
    np.fill_diagonal(d, np.inf)
    return float(min(0.6 * np.median(d.min(1)), 0.06 * radius))


def add_content(scene, content: ViewContent, on_camera_click: Optional[Callable] = None) -> dict:
    """Draw ``content`` into a viser ``scene`` (a server's or a client's); returns the handles by kind.

    ``on_camera_click(event, camera)`` is called when a frustum is clicked.
    """
    centre, radius = content.centre_and_radius()
    # no shadows, no environment map: a browser without a GPU renders every frame in software
    scene.configure_default_lights(enabled=True, cast_shadow=False)
    scene.configure_environment_map(None)
    scene.set_up_direction(tuple(float(v) for v in content.up))
    handles = {"cameras": [], "frustum_scale": frustum_size(content, radius)}
    handles["axes"] = scene.add_frame("/world_axes", axes_length=0.25 * radius, axes_radius=0.006 * radius)
    for cam in content.cameras:
        h = _add_camera(scene, cam, handles["frustum_scale"])
        if on_camera_click is not None:
            h.on_click(lambda event, cam=cam: on_camera_click(event, cam))
        handles["cameras"].append(h)
    if content.aabb is not None:
        handles["box"] = scene.add_line_segments("/scene_box", box_segments(content.aabb), (250, 180, 0),
                                                 thickness=2.0, thickness_units="screen")
    if content.points is not None and len(content.points[0]):
        handles["points"] = _add_points(scene, content.points, 0.004 * radius)
    if content.mesh is not None:
        handles["mesh"] = _add_mesh(scene, content.mesh)
    if content.tag is not None:
        tag = np.asarray(content.tag, dtype=np.float64)
        seg = np.stack([tag, np.roll(tag, -1, axis=0)], axis=1)
        handles["tag"] = scene.add_line_segments("/tag", seg, (0, 0, 0), thickness=3.0, thickness_units="screen")
    return handles


def _add_camera(scene, cam: ViewCamera, scale: float):
    colour = SPLIT_COLOURS.get(cam.split, (120, 120, 120))
    return scene.add_camera_frustum(f"/cameras/{cam.name}", fov=cam.fov_y, aspect=cam.width / cam.height, scale=scale,
                                    color=colour, image=cam.thumbnail, format="jpeg", jpeg_quality=80,
                                    wxyz=rotation_to_quaternion(cam.c2w[:3, :3]), position=cam.c2w[:3, 3],
                                    thickness=1.5, thickness_units="screen", cast_shadow=False, receive_shadow=False)


def _add_points(scene, points, size: float):
    xyz, rgb = np.asarray(points[0], dtype=np.float32), np.asarray(points[1], dtype=np.uint8)
    if len(xyz) > MAX_POINTS:
        keep = np.linspace(0, len(xyz) - 1, MAX_POINTS).astype(int)
        xyz, rgb = xyz[keep], rgb[keep]
    return scene.add_point_cloud("/points", xyz, rgb, point_size=size, point_shape="circle")


def _add_mesh(scene, mesh):
    vertices, faces = np.asarray(mesh[0], dtype=np.float32), np.asarray(mesh[1], dtype=np.int32)
    colours = mesh[2] if len(mesh) > 2 else None
    if colours is None:
        return scene.add_mesh_simple("/mesh", vertices, faces, color=(200, 200, 200), side="double")
    import trimesh  # viser's own dependency

    tm = trimesh.Trimesh(vertices, faces, vertex_colors=np.asarray(colours, dtype=np.uint8), process=False)
    return scene.add_mesh_trimesh("/mesh", tm)
