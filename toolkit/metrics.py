"""Image-quality metrics: PSNR (from MSE) and SSIM (kornia)."""

from __future__ import annotations

import math

import torch
from kornia.metrics import ssim as _kornia_ssim

__all__ = ["mse_to_psnr", "psnr", "ssim"]


def mse_to_psnr(mse) -> float:
    """``PSNR = 10 log10(1 / MSE)`` for signals in ``[0, 1]`` (``inf`` for ``MSE == 0``).

    Example:
        >>> mse_to_psnr(0.01)
        20.0
    """
    mse = float(mse)
    if mse < 0 or math.isnan(mse):
        raise ValueError(f"mse must be a non-negative number, got {mse}")
    return math.inf if mse == 0 else -10.0 * math.log10(mse)


def psnr(pred: torch.Tensor, target: torch.Tensor) -> float:
    """PSNR in dB between two images (any equal shapes, values in ``[0, 1]``).

    Example:
        >>> round(psnr(torch.full((4, 4, 3), 0.5), torch.full((4, 4, 3), 0.6)), 3)
        20.0
    """
    if pred.shape != target.shape:
        raise ValueError(f"pred and target shapes differ: {tuple(pred.shape)} vs {tuple(target.shape)}")
    return mse_to_psnr(torch.mean((pred.detach().double() - target.detach().double()) ** 2))


def ssim(pred: torch.Tensor, target: torch.Tensor, window_size: int = 11, padding: str = "valid") -> float:
    """Mean SSIM (kornia.metrics.ssim, Gaussian window sigma 1.5) of ``(H, W, 3)`` or ``(B, H, W, 3)`` images in ``[0, 1]``.

    ``padding="valid"`` (the default) averages only windows that lie inside the image, as
    torchmetrics (what nerfstudio reports) and scikit-image do, so figures compare with published
    NeRF tables; ``"same"`` also averages the zero-padded border windows (kornia's default, lower).

    Example:
        >>> img = torch.rand(32, 32, 3)
        >>> round(ssim(img, img), 4)
        1.0
    """
    if pred.shape != target.shape:
        raise ValueError(f"pred and target shapes differ: {tuple(pred.shape)} vs {tuple(target.shape)}")
    if padding not in ("valid", "same"):
        raise ValueError(f"padding must be 'valid' or 'same', got {padding!r}")
    p, t = pred.detach().float(), target.detach().float()
    if p.ndim == 3:
        p, t = p[None], t[None]
    if min(p.shape[1], p.shape[2]) < window_size:
        raise ValueError(f"images of {p.shape[1]}x{p.shape[2]} are smaller than the {window_size}-pixel SSIM window")
    p, t = p.permute(0, 3, 1, 2), t.permute(0, 3, 1, 2)
    return float(_kornia_ssim(p, t, window_size, padding=padding).mean())
