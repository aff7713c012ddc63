"""A mesh seen by a pinhole camera (pyvista offscreen): its image and its depth along unit rays,
to compare an exported mesh with the field it came from.
"""

from __future__ import annotations

import math
from typing import Optional

import numpy as np

from ..viz import import_pyvista

__all__ = ["render_mesh"]


def render_mesh(mesh, c2w, K, height: int, width: int, near: Optional[float] = None,
                far: Optional[float] = None) -> tuple[np.ndarray, np.ndarray]:
    """``mesh`` seen by a pinhole camera, rendered by pyvista offscreen: ``(image, depth)``.

    The camera ``c2w`` ``(4, 4)`` (OpenCV axes) with intrinsics ``K`` ``(3, 3)`` (square pixels, no
    skew: ``fy`` sets the field of view; the principal point shifts the window) is rebuilt as a VTK
    camera. ``image`` is ``(H, W, 3)`` uint8 (the ``"rgb"`` vertex colours if any, else grey, lit,
    on white). ``depth`` is ``(H, W)`` float64, the distance along each pixel-centre ray (the
    z-buffer's depth along the optical axis divided by the cosine of the ray's angle to it, so it
    compares with a field's depth along unit rays), ``nan`` where no surface is seen. The clipping
    planes ``near``/``far`` default to the mesh's bounding sphere seen from the camera (a tight
    range keeps the z-buffer precise).

    Example:
        >>> import pyvista, torch
        >>> from toolkit.cameras import look_at
        >>> c2w = look_at(torch.tensor([0.0, 0, 4]), torch.zeros(3), torch.tensor([0.0, 1, 0])).numpy()
        >>> K = np.array([[40.0, 0, 16], [0, 40, 16], [0, 0, 1]])
        >>> img, d = render_mesh(pyvista.Sphere(radius=1.0, theta_resolution=64, phi_resolution=64), c2w, K, 32, 32)
        >>> img.shape, round(float(d[16, 16]), 2), bool(np.isnan(d[0, 0]))
        ((32, 32, 3), 3.0, True)
    """
    pv = import_pyvista()
    c2w = np.asarray(c2w, dtype=np.float64).reshape(4, 4)
    K = np.asarray(K, dtype=np.float64).reshape(3, 3)
    if K[0, 1] != 0:
        raise ValueError(f"render_mesh: K has skew K[0, 1] = {K[0, 1]:g}, which a VTK camera cannot show")
    b = np.asarray(mesh.bounds, dtype=np.float64)
    centre, radius = 0.5 * (b[0::2] + b[1::2]), 0.5 * float(np.linalg.norm(b[1::2] - b[0::2]))
    dist = float(np.linalg.norm(centre - c2w[:3, 3]))
    far = far if far is not None else 1.01 * (dist + radius)
    near = near if near is not None else max(1e-4 * far, 0.99 * (dist - radius))
    # one sample per pixel, at its centre: with multisampling (pyvista's default) the depth read back
    # is one sub-sample's, off the pixel centre the rays go through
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
