"""Rays from cameras: the seed functions (transform, pixel_to_camera, pixel_to_ray) and the :class:`RayBundle` type.

Box clipping lives beside the occupancy grid (:func:`toolkit.occupancy.intersect_aabb`); random
training batches beside the datasets (:class:`toolkit.data.PixelRaySampler`).

Pixel coordinates ``uv`` are continuous with the origin at the image corner, so the centre of pixel
``(row i, column j)`` is ``(u, v) = (j + 0.5, i + 0.5)`` (see :func:`pixel_centers`); a 2D field
takes the same centres normalised to ``[0, 1]`` (:func:`image_coordinates`). Poses are
camera-to-world in OpenCV axes (see :mod:`toolkit.cameras`).
"""

from __future__ import annotations

from dataclasses import dataclass, fields, replace
from typing import Iterator, Optional

import torch
from kornia.geometry.linalg import transform_points

from ._checks import check_finite, check_last_dims, check_positive_int, check_tensor, value_checks_enabled
from .cameras import Cameras

__all__ = [
    "transform",
    "pixel_to_camera",
    "pixel_to_ray",
    "pixel_centers",
    "image_coordinates",
    "RayBundle",
    "camera_rays",
    "rays_from_pixels",
]


def broadcast_shapes(*shapes) -> torch.Size:
    """NumPy broadcasting of shapes, in plain Python.

    ``torch.broadcast_shapes`` imports sympy (via ``torch.fx``) on its first call: about 0.6 s that
    the first rendered frame of a session would pay.

    Example:
        >>> broadcast_shapes((5, 1), (3,)), broadcast_shapes((), (2, 2))
        (torch.Size([5, 3]), torch.Size([2, 2]))
    """
    ndim = max((len(s) for s in shapes), default=0)
    out = [1] * ndim
    for shape in shapes:
        for i, n in enumerate(shape, ndim - len(shape)):
            if n != 1:
                if out[i] not in (1, n):
                    raise ValueError(f"shapes {[tuple(s) for s in shapes]} do not broadcast")
                out[i] = n
    return torch.Size(out)


def transform(c2w: torch.Tensor, x_c: torch.Tensor) -> torch.Tensor:
    """Transform camera-space points to world space: ``x_w = R x_c + t`` (kornia ``transform_points``).

    Args:
        c2w: ``(..., 4, 4)`` camera-to-world matrices, broadcast against the points' leading shape.
        x_c: ``(..., 3)`` points in camera coordinates.

    Returns:
        ``(..., 3)`` points in world coordinates.

    Example:
        >>> c2w = torch.eye(4); c2w[:3, 3] = torch.tensor([1.0, 2.0, 3.0])
        >>> transform(c2w, torch.zeros(5, 3)).shape, transform(c2w, torch.zeros(3))
        (torch.Size([5, 3]), tensor([1., 2., 3.]))
    """
    check_last_dims("c2w", c2w, (4, 4))
    check_last_dims("x_c", x_c, (3,))
    lead = broadcast_shapes(c2w.shape[:-2], x_c.shape[:-1])
    T = c2w.expand(*lead, 4, 4).reshape(-1, 4, 4)
    p = x_c.expand(*lead, 3).reshape(-1, 1, 3)
    return transform_points(T, p).reshape(*lead, 3)


def pixel_to_camera(K: torch.Tensor, uv: torch.Tensor, s) -> torch.Tensor:
    """Back-project pixels to camera space at depth ``s``: ``x_c = s K^-1 [u, v, 1]^T``.

    ``K`` is the toolkit's intrinsics form ``[[fx, skew, cx], [0, fy, cy], [0, 0, 1]]`` and its inverse
    is applied whole: ``y = (v - cy) / fy``, ``x = (u - cx - skew y) / fx`` (kornia's
    ``unproject_points`` reads fx, fy, cx, cy only, so a skewed K would give rays that miss the
    points it projects). This is the one place the ray code inverts K.

    Args:
        K: ``(..., 3, 3)`` intrinsics, broadcast against ``uv``'s leading shape.
        uv: ``(..., 2)`` pixel coordinates (pixel centres at +0.5).
        s: depth along the optical axis (the camera-space z): a float or a tensor of shape ``(...)``.

    Returns:
        ``(..., 3)`` camera-space points with ``z == s``.

    Example:
        >>> K = torch.tensor([[100.0, 0, 50], [0, 100.0, 50], [0, 0, 1]])
        >>> pixel_to_camera(K, torch.tensor([[50.0, 50.0], [150.0, 50.0]]), 2.0)
        tensor([[0., 0., 2.],
                [2., 0., 2.]])
        >>> K[0, 1] = 100.0                                        # skew: x_c = (u - cx - skew y) / fx
        >>> pixel_to_camera(K, torch.tensor([[150.0, 150.0]]), 1.0)
        tensor([[0., 1., 1.]])
    """
    check_last_dims("K", K, (3, 3))
    check_last_dims("uv", uv, (2,))
    lead = broadcast_shapes(K.shape[:-2], uv.shape[:-1])
    s = torch.as_tensor(s, dtype=uv.dtype, device=uv.device).expand(lead)
    Kf = K.to(uv.dtype)
    y = (uv[..., 1] - Kf[..., 1, 2]) / Kf[..., 1, 1]
    x = (uv[..., 0] - Kf[..., 0, 2] - Kf[..., 0, 1] * y) / Kf[..., 0, 0]
    return torch.stack([x.expand(lead), y.expand(lead), torch.ones(lead, dtype=uv.dtype, device=uv.device)], -1) * s[..., None]


def pixel_to_ray(K: torch.Tensor, c2w: torch.Tensor, uv: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Rays through pixels: origin at the camera centre, unit direction through the pixel.

    ``ray_o = c2w[:3, 3]`` and ``ray_d = normalize(transform(c2w, pixel_to_camera(K, uv, 1)) - ray_o)``,
    computed as the rotated camera-space direction (the same vector, without the cancellation).

    Args:
        K: ``(..., 3, 3)`` intrinsics.
        c2w: ``(..., 4, 4)`` camera-to-world poses (OpenCV axes).
        uv: ``(..., 2)`` pixel coordinates; all three broadcast together.

    Returns:
        ``(ray_o, ray_d)``, each ``(..., 3)``; ``ray_d`` has unit length.

    Example:
        >>> from toolkit.cameras import intrinsics_from_focal, look_at
        >>> K = intrinsics_from_focal(100.0, 100, 100)
        >>> c2w = look_at(torch.tensor([0.0, -4, 0]), torch.zeros(3), torch.tensor([0.0, 0, 1]))
        >>> o, d = pixel_to_ray(K, c2w, torch.tensor([[50.0, 50.0]]))   # the image centre
        >>> o, d
        (tensor([[ 0., -4.,  0.]]), tensor([[0., 1., 0.]]))
    """
    check_last_dims("K", K, (3, 3))
    check_last_dims("c2w", c2w, (4, 4))
    check_last_dims("uv", uv, (2,))
    x_c = pixel_to_camera(K, uv, 1.0)
    lead = broadcast_shapes(c2w.shape[:-2], x_c.shape[:-1])
    R = c2w[..., :3, :3].to(x_c.dtype)
    d = (R @ x_c[..., None])[..., 0].expand(*lead, 3)
    d = d / d.norm(dim=-1, keepdim=True)
    o = c2w[..., :3, 3].to(x_c.dtype).expand(*lead, 3)
    return o, d


def pixel_centers(height: int, width: int, dtype=torch.float32, device=None) -> torch.Tensor:
    """Pixel-centre coordinates ``(u, v) = (column + 0.5, row + 0.5)`` of an image.

    Returns:
        ``(height, width, 2)`` tensor.

    Example:
        >>> pixel_centers(2, 3)[1, 2]
        tensor([2.5000, 1.5000])
    """
    check_positive_int("height", height)
    check_positive_int("width", width)
    v, u = torch.meshgrid(
        torch.arange(height, dtype=dtype, device=device) + 0.5,
        torch.arange(width, dtype=dtype, device=device) + 0.5,
        indexing="ij",
    )
    return torch.stack([u, v], dim=-1)


def image_coordinates(height: int, width: int, dtype=torch.float32, device=None) -> torch.Tensor:
    """Pixel centres normalised to ``[0, 1]``: ``((column + 0.5) / W, (row + 0.5) / H)``, the input of a 2D field.

    Returns:
        ``(height * width, 2)`` tensor (x then y), rows in the order of ``image.reshape(-1, C)``.

    Example:
        >>> image_coordinates(2, 2)
        tensor([[0.2500, 0.2500],
                [0.7500, 0.2500],
                [0.2500, 0.7500],
                [0.7500, 0.7500]])
        >>> image = torch.rand(3, 4, 3)   # (H, W, 3): pair each pixel's colour with its coordinate
        >>> coords, colours = image_coordinates(3, 4), image.reshape(-1, 3)
        >>> coords[5].tolist(), torch.equal(colours[5], image[1, 1])
        ([0.375, 0.5], True)
    """
    uv = pixel_centers(height, width, dtype=dtype, device=device)
    return (uv / torch.tensor([width, height], dtype=uv.dtype, device=uv.device)).reshape(-1, 2)


@dataclass
class RayBundle:
    """A batch of rays, with the interval ``[near, far]`` to render and where each ray came from.

    Attributes:
        origins: ``(..., 3)`` ray origins.
        directions: ``(..., 3)`` unit directions.
        near, far: ``(..., 1)`` the segment of each ray to render (``0 <= near <= far``).
        camera_indices: ``(..., 1)`` long, the camera each ray came from (or ``None``).
        pixels: ``(..., 2)`` the pixel coordinates it passes through (or ``None``).

    A bundle can have any leading shape (e.g. ``(H, W)`` for a whole image); indexing, ``reshape``
    and :meth:`split` (fixed-size chunks of the flattened bundle, for constant-memory rendering)
    keep the fields together.

    Example:
        >>> rays = RayBundle.from_tensors(torch.zeros(6, 3), torch.tensor([[0.0, 0, 1]]).expand(6, 3), 2.0, 6.0)
        >>> rays.shape, rays.near.shape, [len(c) for c in rays.split(4)]
        (torch.Size([6]), torch.Size([6, 1]), [4, 2])
        >>> rays[1:3].origins.shape
        torch.Size([2, 3])
    """

    origins: torch.Tensor
    directions: torch.Tensor
    near: torch.Tensor
    far: torch.Tensor
    camera_indices: Optional[torch.Tensor] = None
    pixels: Optional[torch.Tensor] = None

    def __post_init__(self):
        check_last_dims("origins", self.origins, (3,))
        check_last_dims("directions", self.directions, (3,))
        shape = self.origins.shape[:-1]
        if self.directions.shape[:-1] != shape:
            raise ValueError(f"origins {tuple(self.origins.shape)} and directions {tuple(self.directions.shape)} differ in shape")
        for name in ("near", "far"):
            v = getattr(self, name)
            if v.shape != (*shape, 1):
                raise ValueError(f"{name} must have shape {(*shape, 1)}, got {tuple(v.shape)}")
        if not value_checks_enabled() or not self.near.numel():
            return
        if bool((self.near > self.far).any()):
            raise ValueError("near must not exceed far on any ray")
        if bool((self.near < 0).any()):
            raise ValueError("near must be non-negative")

    @classmethod
    def from_tensors(cls, origins, directions, near, far, camera_indices=None, pixels=None) -> "RayBundle":
        """Build a bundle, broadcasting scalar or ``(...)`` ``near``/``far`` to ``(..., 1)``."""
        check_last_dims("origins", origins, (3,))
        shape = origins.shape[:-1]

        def expand(name, v):
            v = torch.as_tensor(v, dtype=origins.dtype, device=origins.device)
            check_finite(name, v)
            if v.ndim == len(shape) and v.shape == shape and v.ndim > 0:
                v = v[..., None]
            return v.expand(*shape, 1)

        return cls(origins, directions, expand("near", near), expand("far", far), camera_indices, pixels)

    @property
    def shape(self) -> torch.Size:
        return self.origins.shape[:-1]

    def __len__(self) -> int:
        return self.shape[0] if len(self.shape) else 1

    def numel(self) -> int:
        return self.shape.numel()

    def _map(self, fn) -> "RayBundle":
        # a slice, reshape or copy of a checked bundle is valid: it is built without re-checking
        # (no host sync per chunk when a renderer splits an image into chunks)
        out = object.__new__(RayBundle)
        for f in fields(self):
            v = getattr(self, f.name)
            object.__setattr__(out, f.name, None if v is None else fn(v))
        return out

    def __getitem__(self, index) -> "RayBundle":
        return self._map(lambda t: t[index])

    def reshape(self, *shape) -> "RayBundle":
        return self._map(lambda t: t.reshape(*shape, t.shape[-1]))

    def flatten(self) -> "RayBundle":
        return self.reshape(-1)

    def to(self, device) -> "RayBundle":
        return self._map(lambda t: t.to(device))

    def split(self, chunk_size: int) -> Iterator["RayBundle"]:
        """Iterate over the flattened bundle in chunks of at most ``chunk_size`` rays."""
        check_positive_int("chunk_size", chunk_size)
        flat = self.flatten()
        for start in range(0, flat.numel(), chunk_size):
            yield flat[start:start + chunk_size]

    def with_bounds(self, near: torch.Tensor, far: torch.Tensor) -> "RayBundle":
        """The same rays with new ``near``/``far`` (each ``(..., 1)``)."""
        return replace(self, near=near, far=far)

    @staticmethod
    def cat(bundles: list["RayBundle"]) -> "RayBundle":
        """Concatenate flat bundles along the first dimension."""
        first = bundles[0]
        kw = {}
        for f in fields(first):
            vals = [getattr(b, f.name) for b in bundles]
            kw[f.name] = None if any(v is None for v in vals) else torch.cat(vals, dim=0)
        return RayBundle(**kw)


def rays_from_pixels(cameras: Cameras, camera_indices: torch.Tensor, uv: torch.Tensor, near, far) -> RayBundle:
    """Rays through given pixels of given cameras.

    Args:
        cameras: the cameras.
        camera_indices: ``(N,)`` long, which camera each ray uses.
        uv: ``(N, 2)`` pixel coordinates.
        near, far: floats or ``(N,)`` tensors.

    Returns:
        a flat :class:`RayBundle` of ``N`` rays.

    Example:
        >>> from toolkit.cameras import orbit_poses
        >>> cams = Cameras.from_focal(50.0, orbit_poses(3, 4.0), 40, 40)
        >>> rays = rays_from_pixels(cams, torch.tensor([0, 2]), torch.tensor([[20.0, 20.0], [0.5, 0.5]]), 2.0, 6.0)
        >>> rays.shape, rays.camera_indices.flatten().tolist()
        (torch.Size([2]), [0, 2])
    """
    check_tensor("camera_indices", camera_indices)
    check_last_dims("uv", uv, (2,))
    idx = camera_indices.long()
    o, d = pixel_to_ray(cameras.K[idx], cameras.c2w[idx], uv.to(cameras.c2w.dtype))
    return RayBundle.from_tensors(o, d, near, far, camera_indices=idx[..., None], pixels=uv)


def camera_rays(cameras: Cameras, index: int, near, far) -> RayBundle:
    """The rays through every pixel centre of camera ``index``, shaped ``(H, W)``.

    Example:
        >>> from toolkit.cameras import orbit_poses
        >>> cams = Cameras.from_focal(50.0, orbit_poses(3, 4.0), 30, 40)
        >>> camera_rays(cams, 1, 2.0, 6.0).shape
        torch.Size([30, 40])
    """
    if not -len(cameras) <= index < len(cameras):
        raise IndexError(f"camera index {index} out of range for {len(cameras)} cameras")
    uv = pixel_centers(cameras.height, cameras.width, dtype=cameras.c2w.dtype, device=cameras.device)
    idx = torch.full(uv.shape[:-1], index % len(cameras), dtype=torch.long, device=cameras.device)
    o, d = pixel_to_ray(cameras.K[index], cameras.c2w[index], uv)
    return RayBundle.from_tensors(o, d, near, far, camera_indices=idx[..., None], pixels=uv)
