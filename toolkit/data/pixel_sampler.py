"""Random batches of training rays, with their colours, from a dataset's posed images."""

from __future__ import annotations

import torch

from .._checks import check_positive_int, check_tensor
from ..cameras import Cameras
from ..rays import RayBundle, rays_from_pixels

__all__ = ["PixelRaySampler"]


class PixelRaySampler:
    """Random batches of training rays (with their colours) from a set of posed images.

    ``sample(n)`` draws ``n`` pixels uniformly over all pixels of all images (the seeds' global
    loader); ``sample(n, per_image=True)`` draws the same number from every image.

    Args:
        images: ``(N, H, W, C)`` float images in ``[0, 1]``.
        cameras: ``N`` cameras of size ``H x W``.
        near, far: the ray interval.
        generator: optional ``torch.Generator`` for reproducible batches.

    Example:
        >>> from toolkit.cameras import orbit_poses
        >>> cams = Cameras.from_focal(20.0, orbit_poses(5, 4.0), 16, 16)
        >>> sampler = PixelRaySampler(torch.rand(5, 16, 16, 3), cams, 2.0, 6.0, torch.Generator().manual_seed(0))
        >>> rays, rgb = sampler.sample(128)
        >>> rays.shape, rgb.shape
        (torch.Size([128]), torch.Size([128, 3]))
        >>> sampler.sample(10, per_image=True)[0].camera_indices.flatten().tolist()
        [0, 0, 1, 1, 2, 2, 3, 3, 4, 4]
    """

    def __init__(self, images: torch.Tensor, cameras: Cameras, near, far, generator: torch.Generator | None = None):
        check_tensor("images", images)
        if images.ndim != 4:
            raise ValueError(f"images must have shape (N, H, W, C), got {tuple(images.shape)}")
        N, H, W, _ = images.shape
        if N != len(cameras):
            raise ValueError(f"got {N} images but {len(cameras)} cameras")
        if (H, W) != (cameras.height, cameras.width):
            raise ValueError(f"images are {H}x{W} but cameras are {cameras.height}x{cameras.width}")
        self.images = images
        self.cameras = cameras
        self.near, self.far = near, far
        self.generator = generator

    def _randint(self, high: int, n: int) -> torch.Tensor:
        # drawn on the generator's device (the CPU by default), then moved to the images' device
        return torch.randint(high, (n,), generator=self.generator).to(self.images.device)

    def _gather(self, cam: torch.Tensor, flat_pix: torch.Tensor):
        W = self.cameras.width
        row, col = flat_pix // W, flat_pix % W
        uv = torch.stack([col, row], dim=-1).to(self.cameras.c2w.dtype) + 0.5
        rays = rays_from_pixels(self.cameras, cam, uv, self.near, self.far)
        return rays, self.images[cam, row, col]

    def sample(self, n: int, per_image: bool = False) -> tuple[RayBundle, torch.Tensor]:
        """Draw ``n`` rays and their ``(n, C)`` colours."""
        check_positive_int("n", n)
        N, H, W, _ = self.images.shape
        dev = self.images.device
        if per_image:
            cam = torch.arange(N, device=dev).repeat_interleave(-(-n // N))[:n]
            pix = self._randint(H * W, n)
        else:
            flat = self._randint(N * H * W, n)
            cam, pix = flat // (H * W), flat % (H * W)
        return self._gather(cam, pix)

    def sample_image(self, index: int, n: int) -> tuple[RayBundle, torch.Tensor]:
        """Draw ``n`` rays from image ``index`` only."""
        check_positive_int("n", n)
        _, H, W, _ = self.images.shape
        pix = self._randint(H * W, n)
        cam = torch.full((n,), index, dtype=torch.long, device=self.images.device)
        return self._gather(cam, pix)

    def image_pixels(self, index: int) -> tuple[RayBundle, torch.Tensor]:
        """Every pixel of image ``index`` once, row by row: ``H * W`` rays and their colours.

        Example:
            >>> from toolkit.cameras import orbit_poses
            >>> sampler = PixelRaySampler(torch.rand(2, 3, 4, 3), Cameras.from_focal(5.0, orbit_poses(2, 4.0), 3, 4), 2.0, 6.0)
            >>> rays, rgb = sampler.image_pixels(1)
            >>> rays.shape, bool((rgb == sampler.images[1].reshape(-1, 3)).all())
            (torch.Size([12]), True)
        """
        _, H, W, _ = self.images.shape
        dev = self.images.device
        return self._gather(torch.full((H * W,), index, dtype=torch.long, device=dev), torch.arange(H * W, device=dev))
