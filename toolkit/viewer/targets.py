"""What ``toolkit view TARGET`` opens: a dataset, a checkpoint or a run folder, as content and (for a model) a renderer.

Example:
    >>> import tempfile
    >>> from toolkit.cameras import orbit_poses
    >>> from toolkit.data.npz import save_npz
    >>> path = tempfile.mkdtemp() + "/s.npz"
    >>> _ = save_npz(path, np.random.rand(3, 8, 8, 3), orbit_poses(3, 4.0).numpy(), 10.0)
    >>> target = open_target(path)
    >>> len(target.content.cameras), target.renderer is None
    (3, True)
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Optional

import numpy as np

from ..errors import ToolkitError
from .content import ViewCamera, ViewContent, content_from_dataset, tag_corners_for, world_up
from .frames import FrameRenderer

__all__ = ["Target", "open_target", "model_renderer", "load_geometry", "render_views"]


@dataclass
class Target:
    """An opened target: what to draw, the model's renderer (``None`` for a dataset) and its checkpoint's scene."""

    content: ViewContent
    renderer: Optional[FrameRenderer] = None
    scene: Optional[dict] = None
    checkpoint: Optional[Path] = None


def open_target(path, tag_size: Optional[float] = None, with_images: bool = True) -> Target:
    """Open a dataset (.npz or Blender folder), a checkpoint (.pt) or a run folder (holding checkpoint.pt)."""
    from ..data import load_dataset

    p = Path(path)
    if not p.exists():
        raise ToolkitError(f"no such file or folder: {path}")
    if p.is_dir() and (p / "checkpoint.pt").is_file():
        p = p / "checkpoint.pt"
    if p.suffix == ".pt":
        return _open_checkpoint(p, tag_size, with_images)
    ds = load_dataset(p)
    return Target(content_from_dataset(ds, with_images=with_images, tag=tag_corners_for(p, tag_size)))


def _open_checkpoint(path: Path, tag_size, with_images: bool) -> Target:
    from ..pipelines.render import model_from_checkpoint

    model, ckpt = model_from_checkpoint(path)
    scene = ckpt["scene"]
    content = _checkpoint_content(scene, with_images, tag_size)
    if scene.get("aabb") is not None:
        content.aabb = tuple(float(v) for v in scene["aabb"])
    renderer = model_renderer(model, content, scene["near"], scene["far"], scene.get("background"))
    return Target(content, renderer, scene, path)


def model_renderer(model, content: ViewContent, near: float, far: float, background=None) -> FrameRenderer:
    """A renderer of ``model`` whose ray interval follows a browser camera's distance from the scene (the training cameras' is ``near``-``far``)."""
    trained = ViewContent([c for c in content.cameras if c.split == "train"] or content.cameras, content.aabb)
    return FrameRenderer(model, near, far, background=background, centre=trained.centre(), distance=trained.camera_distance())


def _checkpoint_content(scene: dict, with_images: bool, tag_size) -> ViewContent:
    """The cameras the model was trained with (refined where refined), with the dataset's photos where it is found."""
    from ..data import load_dataset

    data = scene.get("data")
    dataset = None
    if data and Path(data).exists():
        try:
            dataset = load_dataset(data)
        except ToolkitError:
            dataset = None
    refined = scene.get("refined_c2ws")
    if dataset is not None and refined is None:
        return content_from_dataset(dataset, with_images=with_images, tag=tag_corners_for(data, tag_size))
    c2ws = np.asarray((refined if refined is not None else scene["train_c2ws"]).double())
    K = np.asarray((scene["refined_K"][0] if "refined_K" in scene else scene["K"]).double())
    K = K[0] if K.ndim == 3 else K
    images = dataset.train.images if (dataset is not None and dataset.train is not None and with_images) else None
    from .content import thumbnail

    cams = [ViewCamera(f"train/{i:04d}", "train", c2ws[i], K, int(scene["height"]), int(scene["width"]),
                       thumbnail(images[i].numpy()) if images is not None and len(images) == len(c2ws) else None)
            for i in range(len(c2ws))]
    return ViewContent(cams, scene.get("aabb"), up=world_up(c2ws), source=str(data or ""))


def load_geometry(path) -> tuple:
    """A mesh or point cloud file (.ply, .obj, .vtk, ... as pyvista reads them) as ``("mesh", (V, F, colours))``
    or ``("points", (xyz, rgb))``."""
    from ..viz import import_pyvista

    pv = import_pyvista()
    p = Path(path)
    if not p.is_file():
        raise ToolkitError(f"no such mesh or point cloud: {path}")
    try:
        data = pv.read(str(p))
    except Exception as e:  # pyvista raises many kinds for an unreadable file
        raise ToolkitError(f"cannot read {path} as a mesh or point cloud: {e}") from None
    xyz = np.asarray(data.points, dtype=np.float32)
    colours = _point_colours(data, len(xyz))
    if len(getattr(data, "faces", ())):  # a surface: its triangles (polygons split)
        tri = data.triangulate()
        faces = np.asarray(tri.faces).reshape(-1, 4)[:, 1:]
        return "mesh", (np.asarray(tri.points, dtype=np.float32), faces, _point_colours(tri, tri.n_points))
    return "points", (xyz, colours if colours is not None else np.full((len(xyz), 3), 200, np.uint8))


def _point_colours(data, n: int):
    for name in ("RGB", "RGBA", "rgb", "colors", "Colors"):
        if name in data.point_data and len(data.point_data[name]) == n:
            c = np.asarray(data.point_data[name])[:, :3]
            return (c * 255).astype(np.uint8) if c.dtype.kind == "f" and c.max() <= 1.0 else c.astype(np.uint8)
    return None


def render_views(target: Target, n: int = 4) -> list:
    """Up to ``n`` renders of a checkpoint's model from its val cameras (else train), for a static page."""
    if target.renderer is None:
        return []
    cams = [c for c in target.content.cameras if c.split == "val"] or target.content.cameras
    pick = np.linspace(0, len(cams) - 1, min(n, len(cams))).round().astype(int) if cams else []
    return [(cams[i].name, target.renderer.render(cams[i].c2w, cams[i].fov_y, cams[i].width / cams[i].height,
                                                  cams[i].height)) for i in pick]
