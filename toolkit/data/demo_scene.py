"""A scene the toolkit makes itself: analytic coloured shapes rendered from known poses.

The built-in default for ``toolkit demo`` and for tests and examples that must run on a fresh
machine: no download, no ``../shared``. :class:`AnalyticScene` is a radiance field in closed form
(soft-edged spheres with banded colours), rendered by the toolkit's own sampler and renderer with
many samples, so the images are exact up to that quadrature.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import torch
from torch import nn

from ..cameras import Cameras, look_at, orbit_poses
from ..fields import FieldOutputs
from ..models import RadianceFieldModel
from .npz import save_npz

__all__ = ["AnalyticScene", "render_analytic", "make_demo_dataset"]


class AnalyticScene(nn.Module):
    """Soft spheres with densities up to ``sigma_max`` and colours banded along z.

    Shapes: ``positions (..., 3) -> FieldOutputs(density (...), rgb (..., 3))``.

    Example:
        >>> scene = AnalyticScene()
        >>> out = scene(torch.zeros(2, 3), None)
        >>> out.density.shape, out.rgb.shape, bool(out.density[0] > 10)
        (torch.Size([2]), torch.Size([2, 3]), True)
    """

    def __init__(self, sigma_max: float = 50.0, edge: float = 0.02):
        super().__init__()
        self.register_buffer("centres", torch.tensor([[0.0, 0.0, 0.0], [0.75, 0.2, -0.35], [-0.45, 0.6, -0.5], [0.1, -0.7, -0.55]]))
        self.register_buffer("radii", torch.tensor([0.55, 0.35, 0.3, 0.25]))
        self.register_buffer("colours", torch.tensor([[0.9, 0.6, 0.2], [0.2, 0.5, 0.9], [0.3, 0.85, 0.35], [0.85, 0.25, 0.6]]))
        self.sigma_max, self.edge = sigma_max, edge

    def _occupancy(self, x: torch.Tensor) -> torch.Tensor:
        d = (x[..., None, :] - self.centres.to(x.dtype)).norm(dim=-1)  # (..., K)
        return torch.sigmoid((self.radii.to(x.dtype) - d) / self.edge)

    def density(self, positions: torch.Tensor) -> torch.Tensor:
        return self.sigma_max * self._occupancy(positions).sum(dim=-1).clamp(max=1.0)

    def forward(self, positions: torch.Tensor, directions=None) -> FieldOutputs:
        occ = self._occupancy(positions)
        w = occ / occ.sum(dim=-1, keepdim=True).clamp_min(1e-6)
        base = w @ self.colours.to(positions.dtype)
        bands = 0.8 + 0.2 * torch.sin(12.0 * positions[..., 2:3] + 3.0 * positions[..., :1])
        return FieldOutputs(self.sigma_max * occ.sum(dim=-1).clamp(max=1.0), (base * bands).clamp(0, 1))


@torch.no_grad()
def render_analytic(scene: nn.Module, cameras: Cameras, near: float, far: float, num_samples: int = 256) -> torch.Tensor:
    """Render every camera of ``cameras`` with ``num_samples`` stratified samples: ``(B, H, W, 3)``.

    Example:
        >>> cams = Cameras.from_focal(6.0, orbit_poses(2, 4.0), 4, 4)
        >>> img = render_analytic(AnalyticScene(), cams, 2.0, 6.0, num_samples=16)
        >>> img.shape, bool(img.min() >= 0 and img.max() <= 1)
        (torch.Size([2, 4, 4, 3]), True)
    """
    model = RadianceFieldModel(scene, num_samples=num_samples)
    return torch.stack([model.render_image(cameras, i, near, far)["rgb"] for i in range(len(cameras))]).clamp(0, 1)


def _random_poses(n: int, radius: float, rng: np.random.Generator) -> torch.Tensor:
    az = rng.uniform(0, 2 * math.pi, n)
    el = np.radians(rng.uniform(10, 70, n))
    eye = radius * np.stack([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)], axis=-1)
    return look_at(torch.tensor(eye, dtype=torch.float32), torch.zeros(n, 3), torch.tensor([0.0, 0.0, 1.0]).expand(n, 3))


def make_demo_dataset(path, size: int = 64, n_train: int = 40, n_val: int = 4, n_test: int = 36, seed: int = 0) -> Path:
    """Render the analytic scene to a CS180-layout ``.npz`` (cameras at radius 4, near 2, far 6).

    Example:
        >>> import tempfile, os
        >>> from toolkit.data import load_npz
        >>> p = make_demo_dataset(os.path.join(tempfile.mkdtemp(), "demo.npz"), size=8, n_train=2, n_val=1, n_test=3)
        >>> ds = load_npz(p); ds.train.images.shape, len(ds.test)
        (torch.Size([2, 8, 8, 3]), 3)
    """
    rng = np.random.default_rng(seed)
    radius, near, far = 4.0, 2.0, 6.0
    focal = 1.5 * size  # a field of view of about 37 degrees
    scene = AnalyticScene()
    c2w_train = _random_poses(n_train, radius, rng)
    c2w_val = _random_poses(n_val, radius, rng)
    c2w_test = orbit_poses(n_test, radius, elevation_deg=30.0)
    cams = lambda c2w: Cameras.from_focal(focal, c2w, size, size)
    images_train = render_analytic(scene, cams(c2w_train), near, far)
    images_val = render_analytic(scene, cams(c2w_val), near, far)
    return save_npz(path, images_train.numpy(), c2w_train.numpy(), focal, images_val.numpy(), c2w_val.numpy(),
                    c2w_test.numpy(), near=near, far=far)
