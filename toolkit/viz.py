"""3D scenes of cameras, rays and points with pyvista (offscreen PNGs or an interactive window).

Generic inputs, so the docs gallery can reuse it: camera-to-world poses (OpenCV axes: x right,
y down, z forward), intrinsics K (pixel centres at +0.5), image size, and optionally the images
(drawn on the frustums' far faces), ray origins/directions, sample points and a tag's corners.
When no display is available (no ``$DISPLAY`` on Linux), ``pyvista.OFF_SCREEN`` is set.
"""

from __future__ import annotations

import os
import sys

import numpy as np

from ._atomic import write_image
from ._checks import check_aabb

__all__ = ["frustum_corners", "build_scene", "save_scene_png", "has_display", "import_pyvista", "dataset_scene"]


def has_display() -> bool:
    """Whether an interactive window can be opened (a ``$DISPLAY`` / Wayland session, or not Linux).

    Example:
        >>> isinstance(has_display(), bool)
        True
    """
    if sys.platform.startswith("linux"):
        return bool(os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY"))
    return True


def import_pyvista():
    """``pyvista``, imported on first use (it is optional and slow to import), drawing offscreen
    when :func:`has_display` finds no display, so that a headless machine can still render.

    Example:
        >>> pv = import_pyvista()
        >>> pv.__name__, pv.OFF_SCREEN or has_display()
        ('pyvista', True)
    """
    import pyvista as pv

    if not has_display():
        pv.OFF_SCREEN = True
    return pv


def _np(x, name, shape_tail):
    if x is None:
        return None
    a = x.detach().cpu().numpy() if hasattr(x, "detach") else np.asarray(x)
    a = np.asarray(a, dtype=np.float64)
    if a.shape[a.ndim - len(shape_tail):] != tuple(shape_tail):
        raise ValueError(f"{name} must have shape (..., {', '.join(map(str, shape_tail))}), got {a.shape}")
    return a


def frustum_corners(c2w, K, height: int, width: int, depth: float = 1.0) -> np.ndarray:
    """World positions of the image corners at ``depth`` along the optical axis.

    Args:
        c2w: ``(N, 4, 4)`` or ``(4, 4)`` OpenCV camera-to-world.
        K: ``(3, 3)`` or ``(N, 3, 3)`` intrinsics (pixel centres at +0.5, so the image spans
            ``[0, W] x [0, H]``).

    Returns:
        ``(N, 4, 3)`` corners in the order top-left, top-right, bottom-right, bottom-left of the image.

    Example:
        >>> K = np.array([[1.0, 0, 1], [0, 1, 1], [0, 0, 1]])
        >>> frustum_corners(np.eye(4), K, 2, 2)[0].tolist()
        [[-1.0, -1.0, 1.0], [1.0, -1.0, 1.0], [1.0, 1.0, 1.0], [-1.0, 1.0, 1.0]]
    """
    c2w = _np(c2w, "c2w", (4, 4)).reshape(-1, 4, 4)
    K = _np(K, "K", (3, 3))
    K = np.broadcast_to(K.reshape(-1, 3, 3), (c2w.shape[0], 3, 3))
    import torch

    from .rays import pixel_to_camera, transform

    uv = torch.tensor([[0.0, 0.0], [width, 0.0], [width, height], [0.0, height]], dtype=torch.float64)
    x_c = pixel_to_camera(torch.tensor(K)[:, None], uv[None], float(depth))  # (N, 4, 3)
    return transform(torch.from_numpy(c2w)[:, None], x_c).numpy()


def build_scene(
    c2ws,
    K,
    height: int,
    width: int,
    images=None,
    ray_origins=None,
    ray_dirs=None,
    ray_length: float | None = None,
    points=None,
    point_colors=None,
    tag_corners=None,
    frustum_depth: float | None = None,
    colors=None,
    window_size=(1024, 768),
    off_screen: bool | None = None,
    show_axes: bool = True,
    ground_plane: bool = False,
    aabb=None,
):
    """A ``pyvista.Plotter`` with camera frustums, optional images, rays, points and a tag.

    Args:
        c2ws: ``(N, 4, 4)`` camera-to-world poses (OpenCV axes).
        K: ``(3, 3)`` or ``(N, 3, 3)`` intrinsics; height, width: the image size.
        images: optional ``(N, H, W, 3)`` uint8 or float [0, 1] textures for the frustums' far faces.
        ray_origins, ray_dirs: optional ``(R, 3)`` rays, drawn as segments of ``ray_length``.
        points: optional ``(P, 3)`` points (e.g. samples along the rays), ``point_colors`` ``(P, 3)``.
        tag_corners: optional ``(4, 3)`` (or ``(T, 4, 3)``) corners of tags, drawn as filled squares.
        frustum_depth: frustum length (default: 15 % of the cameras' spread, or 1 for one camera).
        colors: frustum colour name or ``(N, 3)`` floats (default: by index along a colormap).
        ground_plane: draw the plane ``z = 0`` (a capture's table) under the cameras, translucent.
        aabb: optional scene box ``[xmin, ymin, zmin, xmax, ymax, zmax]``, drawn as a wireframe.

    Returns:
        the plotter (``off_screen`` when no display); call ``.show()`` or :func:`save_scene_png`.

    Example:
        >>> from toolkit.cameras import orbit_poses
        >>> K = np.array([[20.0, 0, 8], [0, 20, 6], [0, 0, 1]])
        >>> p = build_scene(orbit_poses(4, 3.0).numpy(), K, 12, 16, off_screen=True, window_size=(64, 48))
        >>> p.window_size
        [64, 48]
        >>> p.close()
    """
    pv = import_pyvista()
    c2ws = _np(c2ws, "c2ws", (4, 4)).reshape(-1, 4, 4)
    n = c2ws.shape[0]
    if not (isinstance(height, int) and isinstance(width, int) and height > 0 and width > 0):
        raise ValueError(f"height and width must be positive integers, got {height!r}, {width!r}")
    K = _np(K, "K", (3, 3))
    images = _texture_images(images, n)
    ray_origins = _np(ray_origins, "ray_origins", (3,))
    ray_dirs = _np(ray_dirs, "ray_dirs", (3,))
    if (ray_origins is None) != (ray_dirs is None):
        raise ValueError("ray_origins and ray_dirs must be given together")
    points = _np(points, "points", (3,))
    tag_corners = _np(tag_corners, "tag_corners", (4, 3))
    centres = c2ws[:, :3, 3]
    spread = float(np.linalg.norm(centres - centres.mean(0), axis=1).max()) if n > 1 else 0.0
    depth = frustum_depth if frustum_depth is not None else (0.15 * spread if spread > 0 else 1.0)
    if off_screen is None:
        off_screen = not has_display()
    pl = pv.Plotter(off_screen=off_screen, window_size=list(window_size))
    pl.set_background("white")
    corners = frustum_corners(c2ws, K, height, width, depth)
    _draw_frustums(pl, centres, corners, _frustum_colors(colors, n), images=images)
    if ray_origins is not None:
        _draw_rays(pl, ray_origins, ray_dirs, ray_length if ray_length is not None else 3.0 * depth)
    if points is not None:
        _draw_points(pl, points, point_colors)
    if tag_corners is not None:
        for tc in tag_corners.reshape(-1, 4, 3):
            pl.add_mesh(pv.PolyData(tc, faces=np.array([4, 0, 1, 2, 3])), color="black", opacity=0.9)
            pl.add_mesh(pv.PolyData(tc[:2], lines=np.array([2, 0, 1])), color="gold", line_width=4)  # top edge
    if ground_plane:
        half = max(1.2 * float(np.abs(centres[:, :2]).max()), depth)
        pl.add_mesh(pv.Plane(center=(0, 0, 0), direction=(0, 0, 1), i_size=2 * half, j_size=2 * half),
                    color="lightgrey", opacity=0.35)
    if aabb is not None:
        box = check_aabb(aabb).double().numpy()
        pl.add_mesh(pv.Box(bounds=(box[0], box[3], box[1], box[4], box[2], box[5])), style="wireframe",
                    color="darkorange", line_width=3)
    if show_axes:
        pl.add_axes()
    pl.view_isometric()  # an oblique view from above (z up), the usual way to look at a capture
    pl.reset_camera(bounds=framing_bounds(np.concatenate([corners.reshape(-1, 3), centres]), tag_corners, aabb))
    pl.camera_position = pl.camera_position  # set explicitly: the first render would frame every actor again
    return pl


def framing_bounds(camera_points, tag_corners=None, aabb=None) -> tuple:
    """``(xmin, xmax, ymin, ymax, zmin, zmax)`` of the cameras (their centres and frustum corners), the tags and the box: what the view
    frames. Points and rays are left out, so a few far structure-from-motion points do not shrink
    the cameras to a speck.

    Example:
        >>> framing_bounds(np.zeros((1, 5, 3)), aabb=[-1, -2, -3, 1, 2, 3])
        (-1.0, 1.0, -2.0, 2.0, -3.0, 3.0)
    """
    pts = [np.asarray(camera_points, dtype=np.float64).reshape(-1, 3)]
    if tag_corners is not None:
        pts.append(np.asarray(tag_corners, dtype=np.float64).reshape(-1, 3))
    if aabb is not None:
        box = np.asarray(aabb, dtype=np.float64).reshape(2, 3)
        pts.append(box)
    p = np.concatenate(pts)
    lo, hi = p.min(0), p.max(0)
    return tuple(float(v) for pair in zip(lo, hi) for v in pair)


def _texture_images(images, n: int):
    """``images`` as ``(n, H, W, 3|4)`` uint8 (None stays None)."""
    if images is None:
        return None
    images = images.detach().cpu().numpy() if hasattr(images, "detach") else np.asarray(images)
    if images.ndim != 4 or images.shape[0] != n or images.shape[-1] not in (3, 4):
        raise ValueError(f"images must have shape ({n}, H, W, 3), got {images.shape}")
    if images.dtype != np.uint8:
        images = np.clip(np.round(images * 255.0), 0, 255).astype(np.uint8)
    return images


def _frustum_colors(colors, n: int) -> list:
    """One colour per camera: by index along viridis (None), one name for all, or ``(n, 3)`` floats."""
    if colors is None:
        import matplotlib

        cmap = matplotlib.colormaps["viridis"]
        return [cmap(i / max(1, n - 1))[:3] for i in range(n)]
    if isinstance(colors, str):
        return [colors] * n
    return [tuple(c) for c in np.asarray(colors, dtype=np.float64).reshape(n, 3)]


_FRUSTUM_LINES = np.array([2, 0, 1, 2, 0, 2, 2, 0, 3, 2, 0, 4, 2, 1, 2, 2, 2, 3, 2, 3, 4, 2, 4, 1])


def _draw_frustums(pl, centres, corners, cols, images=None, line_width: int = 2) -> None:
    """Wireframe frustums (centre to the four far corners, and the far rectangle), the far face
    textured with the camera's image when ``images`` is given."""
    pv = import_pyvista()
    for i in range(len(centres)):
        pts = np.vstack([centres[i][None], corners[i]])
        pl.add_mesh(pv.PolyData(pts, lines=_FRUSTUM_LINES), color=cols[i], line_width=line_width)
        if images is not None:
            quad = pv.PolyData(corners[i], faces=np.array([4, 0, 1, 2, 3]))
            quad.active_texture_coordinates = np.array([[0.0, 1.0], [1.0, 1.0], [1.0, 0.0], [0.0, 0.0]])
            pl.add_mesh(quad, texture=pv.Texture(np.ascontiguousarray(images[i][..., :3])))


def _draw_rays(pl, origins, dirs, length: float) -> None:
    """The rays as segments of ``length`` from their origins, in one mesh."""
    pv = import_pyvista()
    o, d = origins.reshape(-1, 3), dirs.reshape(-1, 3)
    seg = np.empty((2 * len(o), 3))
    seg[0::2] = o
    seg[1::2] = o + length * d / np.linalg.norm(d, axis=1, keepdims=True)
    lines = np.hstack([np.full((len(o), 1), 2), np.arange(2 * len(o)).reshape(-1, 2)]).ravel()
    pl.add_mesh(pv.PolyData(seg, lines=lines), color="tomato", line_width=1, opacity=0.6)


def _draw_points(pl, points, point_colors) -> None:
    """Points as small spheres, in their colours (floats in [0, 1] or 0-255) or black."""
    pv = import_pyvista()
    cloud = pv.PolyData(points.reshape(-1, 3))
    if point_colors is not None:
        pc = np.asarray(point_colors, dtype=np.float64).reshape(-1, 3)
        cloud["rgb"] = np.clip(pc if pc.max() > 1.0 else pc * 255.0, 0, 255).astype(np.uint8)
        pl.add_mesh(cloud, scalars="rgb", rgb=True, point_size=4, render_points_as_spheres=True)
    else:
        pl.add_mesh(cloud, color="black", point_size=3, render_points_as_spheres=True)


def add_frustums(plotter, c2ws, K, height: int, width: int, depth: float, color="crimson", line_width: int = 2):
    """Draw wireframe camera frustums ``(N, 4, 4)`` (OpenCV axes) of length ``depth`` on an existing plotter.

    For a second set of cameras beside :func:`build_scene`'s (e.g. the refined poses of a run).

    Example:
        >>> from toolkit.cameras import orbit_poses
        >>> K = np.array([[20.0, 0, 8], [0, 20, 6], [0, 0, 1]])
        >>> p = build_scene(orbit_poses(2, 3.0).numpy(), K, 12, 16, off_screen=True, window_size=(64, 48))
        >>> add_frustums(p, orbit_poses(2, 3.0).numpy(), K, 12, 16, 0.5); p.close()
    """
    c2ws = _np(c2ws, "c2ws", (4, 4)).reshape(-1, 4, 4)
    corners = frustum_corners(c2ws, _np(K, "K", (3, 3)), height, width, depth)
    _draw_frustums(plotter, c2ws[:, :3, 3], corners, [color] * len(c2ws), line_width=line_width)


def save_scene_png(path: str | os.PathLike, plotter=None, view_from=None, **scene_kwargs) -> str:
    """Render a scene offscreen to a PNG and close it; returns the path.

    Either pass a ``plotter`` (from :func:`build_scene`) or the :func:`build_scene` arguments.
    ``view_from`` ``(3,)`` places the viewpoint (looking at the scene's centre, z up).

    Example:
        >>> import tempfile
        >>> from toolkit.cameras import orbit_poses
        >>> K = np.array([[20.0, 0, 8], [0, 20, 6], [0, 0, 1]])
        >>> p = save_scene_png(os.path.join(tempfile.mkdtemp(), "s.png"), c2ws=orbit_poses(3, 3.0).numpy(), K=K,
        ...                    height=12, width=16, window_size=(64, 48))
        >>> os.path.getsize(p) > 0
        True
    """
    if plotter is None:
        scene_kwargs.setdefault("off_screen", True)
        plotter = build_scene(**scene_kwargs)
    elif scene_kwargs:
        raise ValueError("pass either plotter or the build_scene arguments, not both")
    if view_from is not None:
        c = np.asarray(plotter.center, dtype=np.float64)
        plotter.camera_position = [tuple(np.asarray(view_from, dtype=np.float64)), tuple(c), (0.0, 0.0, 1.0)]
        plotter.reset_camera_clipping_range()
    try:  # VTK's PNG writer would not report a full disk: the pixels are written atomically by imageio
        image = np.asarray(plotter.screenshot(return_img=True))
    finally:
        plotter.close()
    write_image(path, image)
    return os.fspath(path)


def dataset_scene(dataset, split: str = "train", n_rays: int = 64, n_points: int = 16, max_cameras: int = 100,
                  with_images: bool = True, tag_corners=None, seed: int = 0, **kwargs):
    """A :func:`build_scene` of a loaded dataset (``toolkit.data.load_dataset``): its cameras, their
    images, ``n_rays`` random rays through the split's pixels with ``n_points`` samples each
    between near and far (coloured by the pixel they come from), the dataset's sparse points
    (``dataset.sparse_points``, structure-from-motion's) and scene box (``dataset.aabb``) when it
    has them, and optionally a tag.

    Example:
        >>> import torch
        >>> from toolkit.cameras import Cameras, orbit_poses
        >>> from toolkit.data import SceneDataset, Split
        >>> ds = SceneDataset(Split(Cameras.from_focal(10.0, orbit_poses(2, 4.0), 8, 8), torch.rand(2, 8, 8, 3)))
        >>> pl = dataset_scene(ds, n_rays=4, off_screen=True, window_size=(64, 48)); pl.close()
    """
    import torch

    from .cameras import pixels_from_opencv
    from .rays import pixel_to_ray

    sp = dataset.split(split)
    cams = sp.cameras
    n = len(cams)
    idx = np.linspace(0, n - 1, min(n, max_cameras)).round().astype(int)
    c2w = cams.c2w[idx].detach().cpu().double()
    K = cams.K[idx].detach().cpu().double()
    H, W = int(cams.height), int(cams.width)
    images = sp.images[idx] if (with_images and sp.images is not None) else None
    g = torch.Generator().manual_seed(seed)
    ci = torch.randint(0, len(idx), (n_rays,), generator=g)
    ij = torch.stack([torch.randint(0, W, (n_rays,), generator=g), torch.randint(0, H, (n_rays,), generator=g)], -1)
    uv = pixels_from_opencv(ij)  # the centres of the drawn pixels
    o, d = pixel_to_ray(K[ci], c2w[ci], uv)
    t = torch.linspace(float(dataset.near), float(dataset.far), n_points, dtype=torch.float64)
    pts = o[:, None] + t[None, :, None] * d[:, None]
    pcol = None
    if images is not None:
        col = sp.images[idx][ci, uv[:, 1].long(), uv[:, 0].long()].detach().cpu().double()
        pcol = col[:, None].expand(-1, n_points, 3).reshape(-1, 3).numpy()
    pts = pts.reshape(-1, 3).numpy()
    sparse = getattr(dataset, "sparse_points", None)
    if sparse is not None:  # structure-from-motion points, in their colours
        pcol = np.full(pts.shape, 0.5) if pcol is None else pcol
        pts = np.concatenate([pts, np.asarray(sparse[0], dtype=np.float64)])
        pcol = np.concatenate([pcol, np.asarray(sparse[1], dtype=np.float64) / 255.0])
    return build_scene(c2w.numpy(), K.numpy(), H, W, images=images, ray_origins=o.numpy(), ray_dirs=d.numpy(),
                       ray_length=float(dataset.far), points=pts, point_colors=pcol,
                       tag_corners=tag_corners, ground_plane=tag_corners is not None,
                       aabb=getattr(dataset, "aabb", None), **kwargs)
