"""What a viewer shows, as plain arrays: cameras with thumbnails, the scene box, points, a mesh, a tag.

One :class:`ViewContent` feeds both the live browser viewer (:mod:`toolkit.viewer.server`) and the
static page (:mod:`toolkit.viewer.static_html`), so the two always show the same scene. Poses are
camera-to-world in OpenCV axes (x right, y down, z forward), the toolkit's convention everywhere.

Example:
    >>> import torch
    >>> from toolkit.cameras import Cameras, orbit_poses
    >>> from toolkit.data import SceneDataset, Split
    >>> ds = SceneDataset(Split(Cameras.from_focal(10.0, orbit_poses(3, 4.0), 8, 8), torch.rand(3, 8, 8, 3)))
    >>> c = content_from_dataset(ds)
    >>> len(c.cameras), c.cameras[0].name, c.cameras[0].thumbnail.shape
    (3, 'train/0000', (8, 8, 3))
"""

from __future__ import annotations

import json
import os
from dataclasses import dataclass, field
from typing import Optional

import numpy as np

__all__ = ["ViewCamera", "ViewContent", "content_from_dataset", "thumbnail", "tag_corners_for", "world_up"]

THUMBNAIL_PX = 96  # a thumbnail's longer side


@dataclass
class ViewCamera:
    """One photo's camera: ``c2w`` ``(4, 4)`` and ``K`` ``(3, 3)`` float64, the image size, a small uint8 thumbnail."""

    name: str
    split: str
    c2w: np.ndarray
    K: np.ndarray
    height: int
    width: int
    thumbnail: Optional[np.ndarray] = None

    @property
    def fov_y(self) -> float:
        """The vertical field of view in radians."""
        return float(2.0 * np.arctan(0.5 * self.height / self.K[1, 1]))


@dataclass
class ViewContent:
    """A scene to look at. ``points`` is ``(xyz float32 (N, 3), rgb uint8 (N, 3))``; ``mesh`` is
    ``(vertices (V, 3), faces int (F, 3), vertex colours uint8 (V, 3) or None)``; ``tag`` the tag's
    four corners ``(4, 3)``; ``views`` rendered images ``[(name, uint8 (H, W, 3))]``; ``up`` the world's up."""

    cameras: list = field(default_factory=list)
    aabb: Optional[tuple] = None
    points: Optional[tuple] = None
    mesh: Optional[tuple] = None
    tag: Optional[np.ndarray] = None
    views: list = field(default_factory=list)
    up: np.ndarray = field(default_factory=lambda: np.array([0.0, 0.0, 1.0]))
    source: str = ""

    def centre(self) -> np.ndarray:
        """What the cameras look at: the box's centre, else the point nearest to all optical axes."""
        if self.aabb is not None:
            return np.asarray(self.aabb, dtype=np.float64).reshape(2, 3).mean(0)
        if not self.cameras:
            return np.zeros(3)
        c2w = np.stack([c.c2w for c in self.cameras])
        o, z = c2w[:, :3, 3], c2w[:, :3, 2]
        A = np.eye(3)[None] - z[:, :, None] * z[:, None, :]
        if np.linalg.cond(A.sum(0)) > 1e8:  # parallel axes (a sweep): their mean position
            return o.mean(0)
        return np.linalg.solve(A.sum(0), (A @ o[:, :, None]).sum(0))[:, 0]

    def camera_distance(self) -> float:
        """The cameras' mean distance from :meth:`centre` (1 without cameras)."""
        if not self.cameras:
            return 1.0
        d = float(np.mean([np.linalg.norm(c.c2w[:3, 3] - self.centre()) for c in self.cameras]))
        return d if d > 0 else 1.0

    def centre_and_radius(self) -> tuple[np.ndarray, float]:
        """A point to orbit and a distance that frames the cameras and the box."""
        centre = self.centre()
        pts = [c.c2w[:3, 3] for c in self.cameras]
        if self.aabb is not None:
            a = np.asarray(self.aabb, dtype=np.float64)
            pts += [a[:3], a[3:]]
        if not pts:
            return centre, 1.0
        radius = float(np.linalg.norm(np.stack(pts) - centre, axis=1).max())
        return centre, radius if radius > 0 else 1.0

    def overview(self) -> np.ndarray:
        """A pose (c2w, OpenCV axes) outside the cameras looking at the centre from their side, the world's up up."""
        centre, dist = self.centre(), self.camera_distance()
        side = np.mean([c.c2w[:3, 3] for c in self.cameras], axis=0) - centre if self.cameras else -np.array([0, 1.0, 0])
        if np.linalg.norm(side) < 1e-9 * dist:
            side = self.cameras[0].c2w[:3, 3] - centre
        side = side / np.linalg.norm(side)
        up = np.asarray(self.up, dtype=np.float64)
        level = side - (side @ up) * up  # seen from at most 40 degrees above: the cameras' dome from its side
        if np.linalg.norm(level) < 1e-3 and self.cameras:
            first = self.cameras[0].c2w[:3, 3] - centre
            level = first - (first @ up) * up
        if np.linalg.norm(level) < 1e-3:
            level = np.cross(up, [1.0, 0, 0] if abs(up[0]) < 0.9 else [0, 1.0, 0])
        elev = np.clip(np.arcsin(np.clip(side @ up, -1, 1)), -np.radians(40), np.radians(40))
        side = np.cos(elev) * level / np.linalg.norm(level) + np.sin(elev) * up
        pos = centre + 1.8 * dist * side
        z = (centre - pos) / np.linalg.norm(centre - pos)
        x = np.cross(z, -up)
        x = x / np.linalg.norm(x)
        c2w = np.eye(4)
        c2w[:3, :3] = np.stack([x, np.cross(z, x), z], axis=1)
        c2w[:3, 3] = pos
        return c2w


def thumbnail(image, longest: int = THUMBNAIL_PX) -> np.ndarray:
    """An image (float in [0, 1] or uint8, ``(H, W, 3|4)``) as a uint8 RGB thumbnail whose longer side is ``longest``.

    Example:
        >>> thumbnail(np.ones((200, 100, 3)), 50).shape
        (50, 25, 3)
    """
    import cv2

    img = np.asarray(image)
    if img.dtype != np.uint8:
        img = (np.clip(img.astype(np.float32), 0.0, 1.0) * 255.0 + 0.5).astype(np.uint8)
    img = img[..., :3]
    h, w = img.shape[:2]
    s = longest / max(h, w)
    if s < 1.0:
        img = cv2.resize(img, (max(1, round(w * s)), max(1, round(h * s))), interpolation=cv2.INTER_AREA)
    return np.ascontiguousarray(img)


def world_up(c2ws: np.ndarray) -> np.ndarray:
    """The world's up for these cameras: +z when the cameras' mean up (-y) leans that way (the
    toolkit's captures and Lego), else the cameras' mean up itself."""
    up = -np.asarray(c2ws)[:, :3, 1].mean(0) if len(c2ws) else np.array([0.0, 0.0, 1.0])
    n = np.linalg.norm(up)
    if n < 1e-9:
        return np.array([0.0, 0.0, 1.0])
    up = up / n
    return np.array([0.0, 0.0, 1.0]) if up[2] > 0.5 else up


def content_from_dataset(dataset, splits=("train", "val"), with_images: bool = True, tag=None) -> ViewContent:
    """The cameras of ``splits`` of a loaded dataset (named ``split/0000``), their thumbnails, its box, sparse points and ``tag``."""
    cams = []
    for split in splits:
        sp = getattr(dataset, split, None)
        if sp is None:
            continue
        c = sp.cameras
        c2w = c.c2w.detach().cpu().double().numpy()
        K = c.K.detach().cpu().double().numpy()
        for i in range(len(c)):
            thumb = thumbnail(sp.images[i].detach().cpu().numpy()) if (with_images and sp.images is not None) else None
            cams.append(ViewCamera(f"{split}/{i:04d}", split, c2w[i], K[i], int(c.height), int(c.width), thumb))
    points = None
    if getattr(dataset, "sparse_points", None) is not None:
        xyz, rgb = dataset.sparse_points
        points = (np.asarray(xyz, dtype=np.float32), np.asarray(rgb, dtype=np.uint8))
    c2ws = np.stack([c.c2w for c in cams]) if cams else np.zeros((0, 4, 4))
    return ViewContent(cams, getattr(dataset, "aabb", None), points, tag=tag, up=world_up(c2ws), source=str(dataset.source))


def tag_corners_for(data_path, tag_size: Optional[float] = None) -> Optional[np.ndarray]:
    """The tag's corners for a capture: from ``tag_size`` (metres) or the capture report beside
    ``data_path`` (``dataset.report.json``); ``None`` when neither says."""
    from ..calibration.commands import report_path_for

    if tag_size is None and os.path.isfile(data_path):
        try:
            with open(report_path_for(os.fspath(data_path))) as f:
                tag_size = float(json.load(f)["tag"]["size_m"])
        except (OSError, KeyError, ValueError, TypeError):
            return None
    if not tag_size:
        return None
    from ..calibration.board import tag_object_points

    return np.asarray(tag_object_points(float(tag_size)), dtype=np.float64)
