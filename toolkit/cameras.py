"""Batched pinhole cameras, pose conventions and camera paths.

Conventions (the only place in the toolkit that converts between them):

* **OpenCV / vision** camera axes, used everywhere inside the toolkit: x right, y down, z forward
  (the camera looks down +z). kornia's :class:`~kornia.geometry.camera.PinholeCamera` uses them.
* **OpenGL / Blender** camera axes, used by NeRF's ``transforms_*.json``: x right, y up, z backwards
  (the camera looks down -z). Convert with :func:`opengl_to_opencv` on the way in.
* Poses are **camera-to-world** 4x4 matrices (``c2w``) unless named ``w2c``.
* Pixel centres are at +0.5: pixel ``(i, j)`` covers ``[i, i+1] x [j, j+1]`` and continuous pixel
  coordinates start at the image corner. Under this convention resizing an image by ``s`` scales
  the first two rows of ``K`` by exactly ``s`` (:func:`scale_intrinsics`). kornia's
  ``PinholeCamera.scale`` multiplies the same way but kornia's own pixel grids put centres at
  integers, which is where its half-pixel error comes from (kornia issue #4263); the toolkit never
  mixes the two conventions.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Sequence

import torch
from kornia.geometry.camera import PinholeCamera
from kornia.geometry.conversions import camtoworld_graphics_to_vision_4x4, camtoworld_vision_to_graphics_4x4
from kornia.geometry.linalg import inverse_transformation
from kornia.geometry.liegroup import Se3

from ._checks import check_finite, check_last_dims, check_positive_int, check_rigid, check_tensor

__all__ = [
    "Cameras",
    "opengl_to_opencv",
    "opencv_to_opengl",
    "intrinsics_from_focal",
    "scale_intrinsics",
    "look_at",
    "orbit_poses",
    "interpolate_poses",
]


def _batched_4x4(fn, c2w: torch.Tensor) -> torch.Tensor:
    """Apply a kornia ``(B, 4, 4)`` function to a tensor of any leading shape."""
    check_last_dims("c2w", c2w, (4, 4))
    lead = c2w.shape[:-2]
    return fn(c2w.reshape(-1, 4, 4)).reshape(*lead, 4, 4)


def opengl_to_opencv(c2w: torch.Tensor) -> torch.Tensor:
    """Convert camera-to-world poses from OpenGL/Blender camera axes to OpenCV axes.

    Negates the camera's y and z axes (``c2w @ diag(1, -1, -1, 1)``, via kornia's
    ``camtoworld_graphics_to_vision_4x4``); the camera centre is unchanged.

    Args:
        c2w: ``(..., 4, 4)`` camera-to-world poses, camera looking down -z.

    Returns:
        ``(..., 4, 4)`` camera-to-world poses, camera looking down +z.

    Example:
        >>> opengl_to_opencv(torch.eye(4))[:3, 2]   # the camera's forward axis in the world
        tensor([ 0.,  0., -1.])
    """
    return _batched_4x4(camtoworld_graphics_to_vision_4x4, c2w)


def opencv_to_opengl(c2w: torch.Tensor) -> torch.Tensor:
    """Convert camera-to-world poses from OpenCV camera axes to OpenGL/Blender axes.

    The inverse of :func:`opengl_to_opencv` (the same flip: it is an involution).

    Args:
        c2w: ``(..., 4, 4)`` camera-to-world poses, camera looking down +z.

    Returns:
        ``(..., 4, 4)`` camera-to-world poses, camera looking down -z.

    Example:
        >>> c2w = look_at(torch.tensor([4.0, 0, 0]), torch.zeros(3), torch.tensor([0.0, 0, 1]))
        >>> torch.allclose(opengl_to_opencv(opencv_to_opengl(c2w)), c2w)
        True
    """
    return _batched_4x4(camtoworld_vision_to_graphics_4x4, c2w)


def intrinsics_from_focal(focal, height: int, width: int, dtype=torch.float32, device=None) -> torch.Tensor:
    """Pinhole intrinsics ``K = [[f, 0, W/2], [0, f, H/2], [0, 0, 1]]`` (principal point at the centre).

    Args:
        focal: a float or a tensor of shape ``(...)`` (one focal length per camera).
        height, width: image size in pixels.

    Returns:
        ``(..., 3, 3)`` intrinsics.

    Example:
        >>> intrinsics_from_focal(100.0, height=200, width=300)
        tensor([[100.,   0., 150.],
                [  0., 100., 100.],
                [  0.,   0.,   1.]])
    """
    check_positive_int("height", height)
    check_positive_int("width", width)
    f = torch.as_tensor(focal, dtype=dtype, device=device)
    check_finite("focal", f)
    if bool((f <= 0).any()):
        raise ValueError(f"focal must be positive, got {f}")
    K = torch.zeros(*f.shape, 3, 3, dtype=dtype, device=f.device)
    K[..., 0, 0] = f
    K[..., 1, 1] = f
    K[..., 0, 2] = width / 2.0
    K[..., 1, 2] = height / 2.0
    K[..., 2, 2] = 1.0
    return K


def scale_intrinsics(K: torch.Tensor, sx: float, sy: float | None = None) -> torch.Tensor:
    """Intrinsics of the same camera after resizing its image by ``sx`` (width) and ``sy`` (height).

    With pixel centres at +0.5 (continuous coordinates from the image corner), a point at pixel
    ``u`` moves to ``sx * u``, so ``fx, cx`` scale by ``sx`` and ``fy, cy`` by ``sy``: no half-pixel
    shift is needed. (Under the integer-centre convention the shift would be
    ``cx' = (cx + 0.5) * sx - 0.5``.)

    Args:
        K: ``(..., 3, 3)`` intrinsics.
        sx: new width / old width.
        sy: new height / old height (defaults to ``sx``).

    Returns:
        ``(..., 3, 3)`` scaled intrinsics.

    Example:
        >>> scale_intrinsics(intrinsics_from_focal(100.0, 200, 200), 0.5)
        tensor([[50.,  0., 50.],
                [ 0., 50., 50.],
                [ 0.,  0.,  1.]])
    """
    check_last_dims("K", K, (3, 3))
    sy = sx if sy is None else sy
    if not (sx > 0 and sy > 0):
        raise ValueError(f"scale factors must be positive, got sx={sx}, sy={sy}")
    S = torch.tensor([[sx, 0.0, 0.0], [0.0, sy, 0.0], [0.0, 0.0, 1.0]], dtype=K.dtype, device=K.device)
    return S @ K


def _normalize(v: torch.Tensor, eps: float = 1e-12) -> torch.Tensor:
    return v / v.norm(dim=-1, keepdim=True).clamp_min(eps)


def look_at(eye: torch.Tensor, target: torch.Tensor, up: torch.Tensor) -> torch.Tensor:
    """Camera-to-world poses (OpenCV axes) of cameras at ``eye`` looking at ``target``.

    The camera's +z points from ``eye`` to ``target``; its +y (down in the image) points away from
    ``up`` so that ``up`` appears at the top of the image. kornia has no look-at; this is the one.

    Args:
        eye: ``(..., 3)`` camera centres.
        target: ``(..., 3)`` points looked at (broadcast against ``eye``).
        up: ``(..., 3)`` world up direction (broadcast); must not be parallel to the view direction.

    Returns:
        ``(..., 4, 4)`` camera-to-world matrices.

    Example:
        >>> c2w = look_at(torch.tensor([0.0, -4, 0]), torch.zeros(3), torch.tensor([0.0, 0, 1]))
        >>> c2w[:3, 2], c2w[:3, 3]   # looks along +y, from (0, -4, 0)
        (tensor([0., 1., 0.]), tensor([ 0., -4.,  0.]))
    """
    for name, v in (("eye", eye), ("target", target), ("up", up)):
        check_last_dims(name, v, (3,))
        check_finite(name, v)
    eye, target, up = torch.broadcast_tensors(eye, target, up.to(eye.dtype))
    forward = target - eye
    if bool((forward.norm(dim=-1) < 1e-9).any()):
        raise ValueError("eye and target must differ")
    z = _normalize(forward)
    x = torch.linalg.cross(z, up)
    if bool((x.norm(dim=-1) < 1e-6 * up.norm(dim=-1).clamp_min(1e-12)).any()):
        raise ValueError("up must not be parallel to the viewing direction (target - eye)")
    x = _normalize(x)
    y = torch.linalg.cross(z, x)
    c2w = torch.zeros(*eye.shape[:-1], 4, 4, dtype=eye.dtype, device=eye.device)
    c2w[..., :3, 0] = x
    c2w[..., :3, 1] = y
    c2w[..., :3, 2] = z
    c2w[..., :3, 3] = eye
    c2w[..., 3, 3] = 1.0
    return c2w


def orbit_poses(
    n: int,
    radius: float,
    elevation_deg: float = 30.0,
    target: Sequence[float] = (0.0, 0.0, 0.0),
    up: Sequence[float] = (0.0, 0.0, 1.0),
    start_azimuth_deg: float = 0.0,
    dtype=torch.float32,
) -> torch.Tensor:
    """``n`` cameras evenly spaced on a circle around ``target``, all looking at it (OpenCV axes).

    Args:
        n: number of poses.
        radius: distance from ``target``.
        elevation_deg: angle of the circle above the plane perpendicular to ``up``.
        target: the point looked at.
        up: world up direction.
        start_azimuth_deg: azimuth of the first camera.

    Returns:
        ``(n, 4, 4)`` camera-to-world matrices.

    Example:
        >>> c2w = orbit_poses(8, radius=4.0, elevation_deg=30.0)
        >>> c2w.shape, torch.allclose(c2w[:, :3, 3].norm(dim=-1), torch.tensor(4.0))
        (torch.Size([8, 4, 4]), True)
    """
    check_positive_int("n", n)
    if not radius > 0:
        raise ValueError(f"radius must be positive, got {radius}")
    if not -90.0 < elevation_deg < 90.0:
        raise ValueError(f"elevation_deg must lie in (-90, 90), got {elevation_deg}")
    up_t = _normalize(torch.tensor(up, dtype=torch.float64))
    tgt = torch.tensor(target, dtype=torch.float64)
    helper = torch.tensor([1.0, 0.0, 0.0], dtype=torch.float64)
    if abs(float(up_t @ helper)) > 0.9:
        helper = torch.tensor([0.0, 1.0, 0.0], dtype=torch.float64)
    e1 = _normalize(helper - (helper @ up_t) * up_t)
    e2 = torch.linalg.cross(up_t, e1)
    az = torch.deg2rad(torch.tensor(start_azimuth_deg, dtype=torch.float64)) + torch.arange(n, dtype=torch.float64) * (
        2 * math.pi / n
    )
    el = math.radians(elevation_deg)
    offsets = radius * (
        math.cos(el) * (torch.cos(az)[:, None] * e1 + torch.sin(az)[:, None] * e2) + math.sin(el) * up_t
    )
    c2w = look_at(tgt + offsets, tgt.expand(n, 3), up_t.expand(n, 3))
    return c2w.to(dtype)


def interpolate_poses(c2w_a: torch.Tensor, c2w_b: torch.Tensor, ts: torch.Tensor) -> torch.Tensor:
    """Poses along the geodesic (screw motion) from ``c2w_a`` to ``c2w_b``, with kornia's ``Se3``.

    ``T(t) = T_a exp(t log(T_a^-1 T_b))``: rotation and translation move together at a constant
    rate; ``t = 0`` gives ``c2w_a`` and ``t = 1`` gives ``c2w_b``. Differentiable in the poses and in
    ``ts`` (e.g. to optimise a camera path).

    Args:
        c2w_a, c2w_b: ``(4, 4)`` rigid camera-to-world poses.
        ts: ``(T,)`` interpolation parameters.

    Returns:
        ``(T, 4, 4)`` poses.

    Example:
        >>> a = look_at(torch.tensor([4.0, 0, 1]), torch.zeros(3), torch.tensor([0.0, 0, 1]))
        >>> b = look_at(torch.tensor([0.0, 4, 1]), torch.zeros(3), torch.tensor([0.0, 0, 1]))
        >>> path = interpolate_poses(a, b, torch.linspace(0, 1, 5))
        >>> path.shape, torch.allclose(path[0], a, atol=1e-5), torch.allclose(path[-1], b, atol=1e-5)
        (torch.Size([5, 4, 4]), True, True)
    """
    check_rigid("c2w_a", c2w_a)
    check_rigid("c2w_b", c2w_b)
    check_tensor("ts", ts)
    if c2w_a.shape != (4, 4) or c2w_b.shape != (4, 4):
        raise ValueError("c2w_a and c2w_b must each have shape (4, 4)")
    dtype = c2w_a.dtype
    A = Se3.from_matrix(c2w_a.double()[None])
    B = Se3.from_matrix(c2w_b.double()[None])
    delta = (A.inverse() * B).log()  # (1, 6)
    t = ts.double().flatten()
    if not t.numel():
        return torch.zeros(0, 4, 4, dtype=dtype, device=c2w_a.device)
    # differentiable in both poses and in ts (kornia's Se3 exp/log are)
    return (A * Se3.exp(delta * t[:, None])).matrix().to(dtype)


@dataclass
class Cameras:
    """A batch of pinhole cameras of one image size, on kornia's :class:`PinholeCamera`.

    Attributes:
        K: ``(B, 3, 3)`` intrinsics (pixel centres at +0.5).
        c2w: ``(B, 4, 4)`` camera-to-world poses in OpenCV axes.
        height, width: image size in pixels.

    Build one with :meth:`from_focal` or :meth:`from_K`; they accept OpenGL poses too
    (``convention="opengl"``) and check that every pose is a finite rigid transform.

    Example:
        >>> c2w = orbit_poses(4, radius=4.0)
        >>> cams = Cameras.from_focal(100.0, c2w, height=64, width=80)
        >>> len(cams), cams.K.shape, cams.w2c.shape
        (4, torch.Size([4, 3, 3]), torch.Size([4, 4, 4]))
        >>> cams.to_pinhole().fx.shape
        torch.Size([4])
        >>> half = cams.resize(32, 40)
        >>> half.K[0, 0, 0].item(), half.K[0, 0, 2].item()
        (50.0, 20.0)
    """

    K: torch.Tensor
    c2w: torch.Tensor
    height: int
    width: int

    def __post_init__(self):
        check_positive_int("height", self.height)
        check_positive_int("width", self.width)
        check_tensor("K", self.K)
        check_tensor("c2w", self.c2w)
        if self.K.ndim != 3 or self.K.shape[1:] != (3, 3):
            raise ValueError(f"K must have shape (B, 3, 3), got {tuple(self.K.shape)}")
        if self.c2w.ndim != 3 or self.c2w.shape[1:] != (4, 4):
            raise ValueError(f"c2w must have shape (B, 4, 4), got {tuple(self.c2w.shape)}")
        if self.K.shape[0] != self.c2w.shape[0]:
            raise ValueError(f"K and c2w must hold the same number of cameras, got {self.K.shape[0]} and {self.c2w.shape[0]}")
        check_finite("K", self.K)
        check_rigid("c2w", self.c2w)

    @classmethod
    def from_K(cls, K: torch.Tensor, c2w: torch.Tensor, height: int, width: int, convention: str = "opencv") -> "Cameras":
        """Cameras from intrinsics ``(3, 3)`` or ``(B, 3, 3)`` and poses ``(B, 4, 4)``.

        ``convention`` names the camera axes of ``c2w``: ``"opencv"`` (looks down +z) or
        ``"opengl"`` (looks down -z, as in Blender/NeRF ``transforms.json``).
        """
        c2w = check_tensor("c2w", c2w)
        if c2w.ndim == 2:
            c2w = c2w[None]
        check_rigid("c2w", c2w)
        if convention == "opengl":
            c2w = opengl_to_opencv(c2w)
        elif convention != "opencv":
            raise ValueError(f"convention must be 'opencv' or 'opengl', got {convention!r}")
        K = check_tensor("K", K).to(c2w.dtype)
        if K.ndim == 2:
            K = K.expand(c2w.shape[0], 3, 3).clone()
        return cls(K=K, c2w=c2w, height=int(height), width=int(width))

    @classmethod
    def from_focal(cls, focal, c2w: torch.Tensor, height: int, width: int, convention: str = "opencv") -> "Cameras":
        """Cameras with ``K = [[f, 0, W/2], [0, f, H/2], [0, 0, 1]]`` (see :meth:`from_K`)."""
        c2w = check_tensor("c2w", c2w)
        K = intrinsics_from_focal(focal, height, width, dtype=c2w.dtype, device=c2w.device)
        return cls.from_K(K, c2w, height, width, convention)

    def __len__(self) -> int:
        return self.c2w.shape[0]

    def __repr__(self) -> str:
        """A one-line summary (the matrices are ``.K`` and ``.c2w``): count, size, focal, device.

        Example:
            >>> Cameras.from_focal(100.0, orbit_poses(4, 4.0), 64, 80)
            Cameras(n=4, 64x80, fx=100, device=cpu)
            >>> Cameras.from_focal(torch.tensor([90.0, 110.0]), orbit_poses(2, 4.0, dtype=torch.float64), 8, 8)
            Cameras(n=2, 8x8, fx=90..110, device=cpu, dtype=torch.float64)
        """
        parts = [f"n={len(self)}", f"{self.height}x{self.width}"]
        if len(self):
            fx = self.K[:, 0, 0]
            lo, hi = float(fx.min()), float(fx.max())
            parts.append(f"fx={lo:.6g}" if lo == hi else f"fx={lo:.6g}..{hi:.6g}")
        parts.append(f"device={self.device}")
        if self.c2w.dtype != torch.float32:
            parts.append(f"dtype={self.c2w.dtype}")
        return f"Cameras({', '.join(parts)})"

    def __getitem__(self, index) -> "Cameras":
        if isinstance(index, int):
            index = slice(index, index + 1 if index != -1 else None)
        return Cameras(self.K[index], self.c2w[index], self.height, self.width)

    @property
    def w2c(self) -> torch.Tensor:
        """``(B, 4, 4)`` world-to-camera matrices (kornia ``inverse_transformation``)."""
        return inverse_transformation(self.c2w)

    @property
    def centers(self) -> torch.Tensor:
        """``(B, 3)`` camera centres in the world."""
        return self.c2w[:, :3, 3]

    @property
    def device(self) -> torch.device:
        return self.c2w.device

    def to(self, device=None, dtype=None) -> "Cameras":
        """The same cameras on another device and/or dtype."""
        return Cameras(self.K.to(device=device, dtype=dtype), self.c2w.to(device=device, dtype=dtype), self.height, self.width)

    def to_pinhole(self) -> PinholeCamera:
        """The same cameras as a kornia :class:`PinholeCamera` (4x4 intrinsics, w2c extrinsics)."""
        B = len(self)
        K4 = torch.eye(4, dtype=self.K.dtype, device=self.device).repeat(B, 1, 1)
        K4[:, :3, :3] = self.K
        h = torch.full((B,), float(self.height), dtype=self.K.dtype, device=self.device)
        w = torch.full((B,), float(self.width), dtype=self.K.dtype, device=self.device)
        return PinholeCamera(K4, self.w2c, h, w)

    def resize(self, height: int, width: int) -> "Cameras":
        """The same cameras for images resized to ``height x width`` (intrinsics scaled exactly)."""
        check_positive_int("height", height)
        check_positive_int("width", width)
        K = scale_intrinsics(self.K, width / self.width, height / self.height)
        return Cameras(K, self.c2w, height, width)

    def project(self, points: torch.Tensor) -> torch.Tensor:
        """Project world points ``(B, N, 3)`` to pixel coordinates ``(B, N, 2)`` (+0.5 convention)."""
        check_last_dims("points", points, (3,))
        return self.to_pinhole().project(points)


# --- OpenCV's pixel convention -------------------------------------------------------------------
# OpenCV (and kornia's calibration functions) put pixel centres at integer coordinates; the toolkit
# puts them at +0.5. These four helpers are the one place the half pixel is written.

#: toolkit pixel coordinate minus this is OpenCV's: ``u_cv = u - OPENCV_PIXEL_OFFSET``.
OPENCV_PIXEL_OFFSET = 0.5

__all__ += ["K_to_opencv", "K_from_opencv", "pixels_to_opencv", "pixels_from_opencv"]


def _shift_K(K, delta):
    if isinstance(K, torch.Tensor):
        out = K.clone() if K.is_floating_point() else K.double()
    else:
        import numpy as np

        out = np.array(K, dtype=np.float64)
    if tuple(out.shape[-2:]) != (3, 3):
        raise ValueError(f"K must have shape (..., 3, 3), got {tuple(out.shape)}")
    out[..., 0, 2] += delta
    out[..., 1, 2] += delta
    return out


def _shift_uv(uv, delta):
    if isinstance(uv, torch.Tensor):
        out = uv if uv.is_floating_point() else uv.double()
    else:
        import numpy as np

        out = np.asarray(uv, dtype=np.float64)
    if out.ndim < 1 or out.shape[-1] != 2:
        raise ValueError(f"uv must have shape (..., 2), got {tuple(out.shape)}")
    return out + delta


def K_to_opencv(K):
    """Toolkit intrinsics (pixel centres at +0.5) -> OpenCV's (centres at integers): ``cx, cy - 0.5``.

    Args:
        K: ``(..., 3, 3)`` numpy array or tensor (a copy is returned, same kind; numpy as float64).

    Example:
        >>> import numpy as np
        >>> K_to_opencv(np.array([[100.0, 0, 50], [0, 100, 40], [0, 0, 1]]))[:2, 2].tolist()
        [49.5, 39.5]
        >>> K_to_opencv(torch.eye(3).expand(2, 3, 3))[:, 0, 2]
        tensor([-0.5000, -0.5000])
    """
    return _shift_K(K, -OPENCV_PIXEL_OFFSET)


def K_from_opencv(K):
    """OpenCV intrinsics (centres at integers) -> the toolkit's (centres at +0.5): ``cx, cy + 0.5``.

    Args:
        K: ``(..., 3, 3)`` numpy array or tensor (a copy is returned).

    Example:
        >>> import numpy as np
        >>> K = np.array([[100.0, 0, 50], [0, 100, 40], [0, 0, 1]])
        >>> np.array_equal(K_from_opencv(K_to_opencv(K)), K)
        True
    """
    return _shift_K(K, OPENCV_PIXEL_OFFSET)


def pixels_to_opencv(uv):
    """Toolkit pixel coordinates ``(..., 2)`` -> OpenCV's (``uv - 0.5``); numpy (float64) or tensor.

    Example:
        >>> pixels_to_opencv(torch.tensor([[0.5, 1.5]]))
        tensor([[0., 1.]])
    """
    return _shift_uv(uv, -OPENCV_PIXEL_OFFSET)


def pixels_from_opencv(uv):
    """OpenCV pixel coordinates ``(..., 2)`` -> the toolkit's (``uv + 0.5``); numpy (float64) or tensor.

    Example:
        >>> import numpy as np
        >>> pixels_from_opencv(np.zeros((1, 4, 2)))[0, 0].tolist()
        [0.5, 0.5]
    """
    return _shift_uv(uv, OPENCV_PIXEL_OFFSET)
