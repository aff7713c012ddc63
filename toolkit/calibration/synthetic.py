"""Synthetic captures with known ground truth: tag sheets and a simple object under known
intrinsics, lens distortion and poses.

Images are ray-cast, not warped: every (super-sampled) pixel centre is undistorted with
``kornia.geometry.calibration.undistort_points`` (so the rendered distortion is exactly OpenCV's
Brown-Conrady model, the one ``cv2.projectPoints`` applies), turned into a world ray, and
intersected with the ground plane ``z = 0`` (which carries a texture: a sheet with ArUco tags
rendered by ``cv2.aruco.generateImageMarker`` on a soft coloured pattern) and with Lambert-shaded
spheres. Rays that miss everything get the background colour.

World frame: the sheet lies in ``z = 0`` with ``+z`` up, the tag frame of each tag is the
world frame shifted to the tag centre (x right, y up along the printed tag, z out of the paper),
which is the frame ``SOLVEPNP_IPPE_SQUARE`` uses. Intrinsics ``K`` use the toolkit pixel
convention (pixel centres at +0.5); they are shifted by -0.5 only where kornia's
integer-centre functions are called (:func:`toolkit.cameras.K_to_opencv`).
"""

from __future__ import annotations

import math
import os
from dataclasses import dataclass, field
from typing import Sequence

import cv2
import numpy as np
import torch
import torch.nn.functional as F

from .._atomic import write_image
from ..cameras import K_to_opencv, pixels_from_opencv
from .detection import get_dictionary
from .undistort import distortion_validity, within_valid

__all__ = [
    "Sphere",
    "TagSheet",
    "SyntheticScene",
    "render_view",
    "random_poses",
    "project_points",
    "calibration_scene",
    "object_scene",
    "make_calibration_set",
    "make_object_capture",
    "write_images",
    "DEFAULT_K",
    "DEFAULT_DIST",
]

#: Ground-truth intrinsics of the synthetic 640 x 480 camera (toolkit convention: centres at +0.5).
DEFAULT_K = np.array([[560.0, 0.0, 327.3], [0.0, 556.0, 236.8], [0.0, 0.0, 1.0]])
#: Ground-truth OpenCV distortion (k1, k2, p1, p2, k3) of the synthetic camera.
DEFAULT_DIST = np.array([-0.12, 0.05, 0.0008, -0.0005, 0.0])
DEFAULT_SIZE = (640, 480)  # (width, height)


@dataclass
class Sphere:
    """A Lambert-shaded sphere. ``center`` (3,) metres, ``radius`` metres, ``color`` (3,) in [0, 1].

    Example:
        >>> Sphere((0, 0, 0.05), 0.05, (1.0, 0.2, 0.2)).radius
        0.05
    """

    center: Sequence[float]
    radius: float
    color: Sequence[float]


@dataclass
class TagSheet:
    """A textured rectangle in the plane ``z = 0``, with tags printed on it.

    Attributes:
        texture: ``(Ht, Wt, 3)`` float32 in [0, 1]; row 0 is the sheet's ``+y`` edge.
        extent: ``(x0, x1, y0, y1)`` metres covered by the texture.
        tags: ``{tag_id: (4, 3) corners}`` world corners (TL, TR, BR, BL, ArUco order).

    Example:
        >>> sheet = TagSheet.single_tag(0, 0.06)
        >>> sheet.tags[0][0].tolist()   # top-left corner of tag 0
        [-0.03, 0.03, 0.0]
    """

    texture: np.ndarray = field(repr=False)
    extent: tuple
    tags: dict

    @staticmethod
    def _base(extent, px_per_m, seed, pattern, cell_px=120):
        x0, x1, y0, y1 = extent
        w, h = int(round((x1 - x0) * px_per_m)), int(round((y1 - y0) * px_per_m))
        if pattern:
            rng = np.random.default_rng(seed)
            coarse = rng.uniform(0.35, 0.85, size=(max(2, h // cell_px), max(2, w // cell_px), 3)).astype(np.float32)
            tex = cv2.resize(coarse, (w, h), interpolation=cv2.INTER_CUBIC)
            tex = cv2.GaussianBlur(tex, (0, 0), max(6, cell_px / 20))
        else:
            tex = np.full((h, w, 3), 0.92, np.float32)
        return tex

    def _paste_tag(self, dictionary, tag_id, center, size, px_per_m, margin=0.25):
        x0, x1, y0, y1 = self.extent
        dic = get_dictionary(dictionary)
        side = int(round(size * px_per_m))
        marker = cv2.aruco.generateImageMarker(dic, int(tag_id), side).astype(np.float32) / 255.0
        cxp = (center[0] - x0) * px_per_m
        cyp = (y1 - center[1]) * px_per_m
        c0, r0 = int(round(cxp - side / 2)), int(round(cyp - side / 2))
        m = int(round(margin * side))
        self.texture[r0 - m:r0 + side + m, c0 - m:c0 + side + m] = 1.0  # white quiet zone
        self.texture[r0:r0 + side, c0:c0 + side] = marker[..., None]
        # actual (pixel-snapped) corners in metres
        xl, xr = x0 + c0 / px_per_m, x0 + (c0 + side) / px_per_m
        yt, yb = y1 - r0 / px_per_m, y1 - (r0 + side) / px_per_m
        self.tags[int(tag_id)] = np.array([[xl, yt, 0.0], [xr, yt, 0.0], [xr, yb, 0.0], [xl, yb, 0.0]])

    @classmethod
    def single_tag(cls, tag_id=0, tag_size=0.06, dictionary="DICT_4X4_50", half_extent=0.3, px_per_m=4000, seed=0,
                   pattern_m=0.03):
        """A sheet ``2 half_extent`` wide with a soft colour pattern (blobs of about ``pattern_m``
        metres) and one tag of side ``tag_size`` centred at the origin."""
        ext = (-half_extent, half_extent, -half_extent, half_extent)
        sheet = cls(cls._base(ext, px_per_m, seed, True, max(2, int(round(pattern_m * px_per_m)))), ext, {})
        sheet._paste_tag(dictionary, tag_id, (0.0, 0.0), tag_size, px_per_m)
        sheet.tags[int(tag_id)] = np.round(sheet.tags[int(tag_id)], 9)
        return sheet

    @classmethod
    def grid(cls, markers_x=5, markers_y=4, tag_size=0.04, separation=0.012, dictionary="DICT_4X4_50",
             first_id=0, px_per_m=5000):
        """A white sheet with a ``markers_x`` x ``markers_y`` grid of tags (ids row-major from the top-left),
        the layout of :func:`toolkit.calibration.board.grid_board`, centred at the origin."""
        pitch = tag_size + separation
        wx, wy = markers_x * pitch + separation, markers_y * pitch + separation
        ext = (-wx / 2 - 0.02, wx / 2 + 0.02, -wy / 2 - 0.02, wy / 2 + 0.02)
        sheet = cls(cls._base(ext, px_per_m, 0, False), ext, {})
        tid = first_id
        for r in range(markers_y):
            for c in range(markers_x):
                cx = -wx / 2 + separation + c * pitch + tag_size / 2
                cy = wy / 2 - separation - r * pitch - tag_size / 2
                sheet._paste_tag(dictionary, tid, (cx, cy), tag_size, px_per_m, margin=0.0)
                tid += 1
        return sheet


@dataclass
class SyntheticScene:
    """A tag sheet on the ground, optional spheres, and a background colour.

    Example:
        >>> scene = SyntheticScene(TagSheet.single_tag(0, 0.06, half_extent=0.1, px_per_m=1000))
        >>> len(scene.spheres)
        0
    """

    sheet: TagSheet
    spheres: list = field(default_factory=list)
    background: Sequence[float] = (0.55, 0.6, 0.68)
    light: Sequence[float] = (0.4, -0.3, 0.85)


_RAY_CACHE: dict = {}


def _pixel_rays(K, dist, c2w, height, width, num_iters=30):
    """World rays through every pixel centre of a distorted camera: (H*W, 3) origins and dirs (float64)."""
    key = (np.asarray(K, dtype=np.float64).tobytes(), np.asarray(dist, dtype=np.float64).tobytes(), height, width)
    if key not in _RAY_CACHE:
        if len(_RAY_CACHE) > 4:
            _RAY_CACHE.clear()
        _RAY_CACHE[key] = _camera_dirs(K, dist, height, width, num_iters)
    dirs_c = _RAY_CACHE[key]
    c2w_t = torch.as_tensor(c2w, dtype=torch.float64)
    dirs = dirs_c @ c2w_t[:3, :3].T
    dirs = dirs / dirs.norm(dim=-1, keepdim=True)
    origins = c2w_t[:3, 3].expand_as(dirs)
    return origins, dirs


def _camera_dirs(K, dist, height, width, num_iters):
    K_t = torch.as_tensor(K, dtype=torch.float64)
    d_t = torch.as_tensor(dist, dtype=torch.float64)
    v, u = torch.meshgrid(torch.arange(height, dtype=torch.float64), torch.arange(width, dtype=torch.float64),
                          indexing="ij")
    # toolkit centre (u + 0.5) with toolkit K == integer centre u with K_cv
    pts = torch.stack([u, v], -1).reshape(-1, 2)
    from kornia.geometry.calibration import undistort_points

    if bool((d_t != 0).any()):
        from kornia.geometry.calibration import distort_points

        eye = torch.eye(3, dtype=torch.float64)[None]
        xy = undistort_points(pts[None], K_to_opencv(K_t)[None], d_t[None], new_K=eye, num_iters=num_iters)[0]
        # a model that folds (see undistort.distortion_validity) has no ray for the pixels past the
        # fold: those see nothing (NaN directions render as background)
        back = distort_points(xy[None], K_to_opencv(K_t)[None], d_t[None], new_K=eye)[0]
        val = distortion_validity(K_t.numpy(), d_t.numpy(), width, height)
        bad = ~torch.isfinite(back).all(-1) | ((back - pts).norm(dim=-1) > 0.05)
        bad |= torch.from_numpy(~within_valid(xy.numpy(), val["radius_per_dir"]))
        xy = torch.where(bad[:, None], torch.full_like(xy, float("nan")), xy)
    else:
        Kc = K_to_opencv(K_t)
        xy = torch.stack([(pts[:, 0] - Kc[0, 2]) / Kc[0, 0], (pts[:, 1] - Kc[1, 2]) / Kc[1, 1]], -1)
    return torch.cat([xy, torch.ones_like(xy[:, :1])], -1)


def render_view(scene: SyntheticScene, K, dist, c2w, width: int, height: int, supersample: int = 2,
                blur_sigma: float = 0.0, noise_std: float = 0.0, seed: int = 0) -> np.ndarray:
    """Render one photo of ``scene``: ``(height, width, 3)`` uint8 RGB.

    Args:
        K: ``(3, 3)`` intrinsics at ``width`` x ``height`` (toolkit convention, centres at +0.5).
        dist: OpenCV distortion coefficients ``(n,)``, n in 4, 5, 8, 12, 14 (zeros for a pinhole).
        c2w: ``(4, 4)`` camera-to-world pose, OpenCV axes.
        supersample: rays per pixel along each axis (anti-aliasing; K is scaled exactly).
        blur_sigma: Gaussian blur in pixels (motion/focus blur stand-in), 0 for none.
        noise_std: Gaussian noise standard deviation in 0..255 units.

    Example:
        >>> scene = SyntheticScene(TagSheet.single_tag(0, 0.06, half_extent=0.1, px_per_m=1000))
        >>> from toolkit.cameras import look_at
        >>> c2w = look_at(torch.tensor([0.0, -0.2, 0.3]), torch.zeros(3), torch.tensor([0.0, 0, 1]))
        >>> K = np.array([[40.0, 0, 16], [0, 40, 12], [0, 0, 1]])
        >>> render_view(scene, K, np.zeros(5), c2w, 32, 24).shape
        (24, 32, 3)
    """
    if not (isinstance(width, int) and isinstance(height, int) and width > 0 and height > 0):
        raise ValueError(f"width and height must be positive integers, got {width!r}, {height!r}")
    K = np.asarray(K, dtype=np.float64)
    if K.shape != (3, 3):
        raise ValueError(f"K must have shape (3, 3), got {K.shape}")
    c2w = np.asarray(c2w, dtype=np.float64)
    if c2w.shape != (4, 4):
        raise ValueError(f"c2w must have shape (4, 4), got {c2w.shape}")
    if not isinstance(supersample, int) or supersample < 1:
        raise ValueError(f"supersample must be a positive integer, got {supersample!r}")
    s = supersample
    Ks = K.copy()
    Ks[:2] *= s  # exact in the +0.5 convention
    o, d = _pixel_rays(Ks, dist, c2w, height * s, width * s)
    eye = o[0]  # every ray starts at the camera centre
    d = d.float()
    n = d.shape[0]
    t_best = torch.full((n,), float("inf"))
    color = torch.tensor(scene.background, dtype=torch.float32).expand(n, 3).clone()
    # ground plane with texture
    sheet = scene.sheet
    t_plane = -float(eye[2]) / d[:, 2]
    hit = (t_plane > 0) & torch.isfinite(t_plane)
    px = float(eye[0]) + t_plane * d[:, 0]
    py = float(eye[1]) + t_plane * d[:, 1]
    x0, x1, y0, y1 = sheet.extent
    inside = hit & (px >= x0) & (px <= x1) & (py >= y0) & (py <= y1)
    if bool(inside.any()):
        gx = (px[inside] - x0) / (x1 - x0) * 2 - 1
        gy = (y1 - py[inside]) / (y1 - y0) * 2 - 1
        tex = torch.from_numpy(np.ascontiguousarray(sheet.texture)).permute(2, 0, 1)[None].float()
        grid = torch.stack([gx, gy], -1)[None, None]
        samp = F.grid_sample(tex, grid, mode="bilinear", align_corners=False, padding_mode="border")[0, :, 0].T
        color[inside] = samp
        t_best[inside] = t_plane[inside]
    light = torch.tensor(scene.light, dtype=torch.float32)
    light = light / light.norm()
    for sp in scene.spheres:
        oc = (eye - torch.tensor(sp.center, dtype=torch.float64))
        b = d @ oc.float()
        disc = b * b - float(oc @ oc - sp.radius ** 2)
        ok = disc > 0
        t = -b - torch.sqrt(disc.clamp_min(0))
        ok &= (t > 0) & (t < t_best)
        if bool(ok.any()):
            normal = (oc.float()[None] + t[ok, None] * d[ok]) / sp.radius
            shade = 0.35 + 0.65 * (normal @ light).clamp_min(0)
            # a few longitude bands give the sphere texture (useful for NeRF)
            band = 0.85 + 0.15 * torch.sign(torch.sin(8 * torch.atan2(normal[:, 1], normal[:, 0])))
            color[ok] = shade[:, None] * band[:, None] * torch.tensor(sp.color, dtype=torch.float32)
            t_best[ok] = t[ok]
    img = color.reshape(height * s, width * s, 3).float()
    if s > 1:
        img = F.avg_pool2d(img.permute(2, 0, 1)[None], s)[0].permute(1, 2, 0)
    img = img.numpy()
    if blur_sigma > 0:
        img = cv2.GaussianBlur(img, (0, 0), blur_sigma)
    img = img * 255.0
    if noise_std > 0:
        img = img + np.random.default_rng(seed).normal(0.0, noise_std, img.shape)
    return np.clip(np.round(img), 0, 255).astype(np.uint8)


def random_poses(n: int, distance=(0.35, 0.6), elevation_deg=(30.0, 75.0), azimuth_deg=(0.0, 360.0),
                 target=(0.0, 0.0, 0.0), target_jitter=0.02, roll_deg=15.0, seed=0, ordered=True) -> np.ndarray:
    """``(n, 4, 4)`` OpenCV camera-to-world poses looking (roughly) at ``target`` from above ``z = 0``.

    Azimuths are evenly spread (with jitter) when ``ordered``, as a person walking around the
    object would take them; distance and elevation are uniform in their ranges; the camera is
    rolled by up to ``roll_deg`` about its axis.

    Example:
        >>> c2w = random_poses(4, seed=1)
        >>> c2w.shape, bool((c2w[:, 2, 3] > 0).all())
        ((4, 4, 4), True)
    """
    from toolkit.cameras import look_at

    if not isinstance(n, int) or n < 1:
        raise ValueError(f"n must be a positive integer, got {n!r}")
    rng = np.random.default_rng(seed)
    if ordered:
        az = np.linspace(azimuth_deg[0], azimuth_deg[1], n, endpoint=(azimuth_deg[1] - azimuth_deg[0]) < 360)
        az = az + rng.uniform(-0.3, 0.3, n) * (azimuth_deg[1] - azimuth_deg[0]) / max(n, 1)
    else:
        az = rng.uniform(*azimuth_deg, n)
    el = rng.uniform(*elevation_deg, n)
    dist = rng.uniform(*distance, n)
    tgt = np.asarray(target, dtype=np.float64) + rng.uniform(-target_jitter, target_jitter, (n, 3)) * [1, 1, 0.5]
    a, e = np.radians(az), np.radians(el)
    eye = tgt + dist[:, None] * np.stack([np.cos(e) * np.cos(a), np.cos(e) * np.sin(a), np.sin(e)], -1)
    c2w = look_at(torch.from_numpy(eye), torch.from_numpy(tgt), torch.tensor([0.0, 0.0, 1.0], dtype=torch.float64))
    c2w = c2w.numpy()
    roll = np.radians(rng.uniform(-roll_deg, roll_deg, n))
    for i in range(n):
        cr, sr = math.cos(roll[i]), math.sin(roll[i])
        Rz = np.array([[cr, -sr, 0], [sr, cr, 0], [0, 0, 1.0]])
        c2w[i, :3, :3] = c2w[i, :3, :3] @ Rz
    return c2w


def project_points(points, K, dist, c2w) -> np.ndarray:
    """Project world ``points`` ``(N, 3)`` into a distorted camera: ``(N, 2)`` toolkit pixel coordinates.

    Uses ``cv2.projectPoints`` and converts its integer-centre result by +0.5.

    Example:
        >>> K = np.array([[100.0, 0, 50], [0, 100, 40], [0, 0, 1]])
        >>> project_points(np.array([[0.0, 0, 1]]), K, np.zeros(5), np.eye(4))   # the principal point
        array([[50., 40.]])
    """
    points = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    c2w = np.asarray(c2w, dtype=np.float64)
    w2c = np.linalg.inv(c2w)
    rvec, _ = cv2.Rodrigues(w2c[:3, :3])
    uv, _ = cv2.projectPoints(points, rvec, w2c[:3, 3], K_to_opencv(K), np.asarray(dist, dtype=np.float64))
    return pixels_from_opencv(uv.reshape(-1, 2))


def calibration_scene(dictionary="DICT_4X4_50") -> SyntheticScene:
    """The calibration target: a 5 x 4 grid of 4 cm tags (1.2 cm apart) on white paper.

    Example:
        >>> sorted(calibration_scene().sheet.tags)[:3]
        [0, 1, 2]
    """
    return SyntheticScene(TagSheet.grid(5, 4, 0.04, 0.012, dictionary=dictionary), [], (0.3, 0.3, 0.32))


def object_scene(tag_id=0, tag_size=0.06, dictionary="DICT_4X4_50", with_tag: bool = True,
                 pattern_m: float = 0.04, table_color=None, background=(0.55, 0.6, 0.68)) -> SyntheticScene:
    """An object capture: one tag at the origin on a patterned sheet (colour blobs of about
    ``pattern_m`` metres, or a plain ``table_color``), a red sphere beside it and a small blue one
    on top of it (``with_tag=False``: the same without the tag), ``background`` beyond the sheet.

    Example:
        >>> [round(s.radius, 3) for s in object_scene().spheres]
        [0.035, 0.018]
    """
    sheet = TagSheet.single_tag(tag_id, tag_size, dictionary=dictionary, half_extent=0.3, px_per_m=3000,
                                pattern_m=pattern_m)
    if table_color is not None:
        tex = np.empty_like(sheet.texture)
        tex[:] = np.asarray(table_color, dtype=np.float32)
        white = (sheet.texture.min(axis=2) > 0.99) | (sheet.texture.max(axis=2) < 0.01)  # the tag and its margin
        if with_tag:
            tex[white] = sheet.texture[white]
        sheet = TagSheet(tex, sheet.extent, sheet.tags if with_tag else {})
    elif not with_tag:
        sheet = TagSheet(TagSheet._base(sheet.extent, 3000, 0, True, int(round(pattern_m * 3000))), sheet.extent, {})
    spheres = [Sphere((0.12, 0.0, 0.035), 0.035, (0.9, 0.25, 0.2)), Sphere((0.12, 0.0, 0.088), 0.018, (0.2, 0.35, 0.9))]
    return SyntheticScene(sheet, spheres, background)


def make_calibration_set(n: int = 14, width: int = DEFAULT_SIZE[0], height: int = DEFAULT_SIZE[1], K=None,
                         dist=None, seed: int = 0, noise_std: float = 1.0, dictionary="DICT_4X4_50",
                         blur_sigma: float = 0.0) -> dict:
    """Render ``n`` photos of :func:`calibration_scene` from tilted views (noise ``noise_std`` in
    0..255 units, Gaussian blur ``blur_sigma`` pixels).

    Returns:
        dict with ``images`` (list of ``(H, W, 3)`` uint8), ``K`` (3, 3), ``dist`` (5,), ``c2w``
        (n, 4, 4), ``scene``, ``width``, ``height``.

    Example:
        >>> s = make_calibration_set(1, width=64, height=48, K=np.diag([60.0, 60, 1]) + [[0, 0, 32], [0, 0, 24], [0, 0, 0]])
        >>> s["images"][0].shape
        (48, 64, 3)
    """
    K = DEFAULT_K.copy() if K is None else np.asarray(K, dtype=np.float64)
    dist = DEFAULT_DIST.copy() if dist is None else np.asarray(dist, dtype=np.float64)
    scene = calibration_scene(dictionary)
    c2w = random_poses(n, distance=(0.38, 0.55), elevation_deg=(40.0, 72.0), target_jitter=0.03, roll_deg=25,
                       seed=seed)
    images = [render_view(scene, K, dist, c, width, height, noise_std=noise_std, blur_sigma=blur_sigma,
                          seed=seed * 1000 + i)
              for i, c in enumerate(c2w)]
    return {"images": images, "K": K, "dist": dist, "c2w": c2w, "scene": scene, "width": width, "height": height}


def make_object_capture(n: int = 24, width: int = DEFAULT_SIZE[0], height: int = DEFAULT_SIZE[1], K=None,
                        dist=None, seed: int = 0, noise_std: float = 1.0, tag_id: int = 0, tag_size: float = 0.06,
                        dictionary="DICT_4X4_50", pattern_m: float = 0.04, table_color=None,
                        background=(0.55, 0.6, 0.68), blur_sigma: float = 0.0) -> dict:
    """Render ``n`` photos of :func:`object_scene` walking around it (ordered azimuths), with noise
    ``noise_std`` (0..255 units) and Gaussian blur ``blur_sigma`` (pixels).

    Returns:
        dict like :func:`make_calibration_set`, plus ``tag_size`` and ``tag_id``.

    Example:
        >>> s = make_object_capture(1, width=64, height=48, K=np.diag([60.0, 60, 1]) + [[0, 0, 32], [0, 0, 24], [0, 0, 0]])
        >>> s["c2w"].shape
        (1, 4, 4)
    """
    K = DEFAULT_K.copy() if K is None else np.asarray(K, dtype=np.float64)
    dist = DEFAULT_DIST.copy() if dist is None else np.asarray(dist, dtype=np.float64)
    scene = object_scene(tag_id, tag_size, dictionary, pattern_m=pattern_m, table_color=table_color,
                         background=background)
    c2w = random_poses(n, distance=(0.36, 0.46), elevation_deg=(35.0, 65.0), target=(0.06, 0.0, 0.03),
                       target_jitter=0.015, roll_deg=8, seed=seed + 100)
    images = [render_view(scene, K, dist, c, width, height, noise_std=noise_std, blur_sigma=blur_sigma,
                          seed=seed * 1000 + i)
              for i, c in enumerate(c2w)]
    return {"images": images, "K": K, "dist": dist, "c2w": c2w, "scene": scene, "width": width, "height": height,
            "tag_size": tag_size, "tag_id": tag_id}


def write_images(folder: str | os.PathLike, images, prefix: str = "img", ext: str = ".png") -> list[str]:
    """Write ``images`` (list of ``(H, W, 3)`` uint8 RGB) as ``prefix_000.png``...; return the paths.

    Example:
        >>> import tempfile
        >>> [os.path.basename(p) for p in write_images(tempfile.mkdtemp(), [np.zeros((2, 2, 3), np.uint8)])]
        ['img_000.png']
    """
    os.makedirs(folder, exist_ok=True)
    paths = []
    for i, im in enumerate(images):
        p = os.path.join(os.fspath(folder), f"{prefix}_{i:03d}{ext}")
        write_image(p, np.asarray(im), parents=False)  # atomically
        paths.append(p)
    return paths
