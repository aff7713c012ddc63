"""Coloured point clouds of a trained field: one point per pixel of some cameras, at the pixel's
expected depth, with the surface's rendered colour.
"""

from __future__ import annotations

from typing import Optional

import numpy as np
import torch

from ..errors import ToolkitError
from ..viz import import_pyvista

__all__ = ["extract_points"]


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
    from ..rays import camera_rays

    pv = import_pyvista()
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
