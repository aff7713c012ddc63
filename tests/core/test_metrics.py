"""PSNR and SSIM against independent implementations (scikit-image)."""

from __future__ import annotations

import pytest
import torch
from skimage.metrics import peak_signal_noise_ratio, structural_similarity

from toolkit.metrics import psnr, ssim


def _pair(seed=0, shape=(40, 50, 3)):
    g = torch.Generator().manual_seed(seed)
    a = torch.rand(*shape, generator=g)
    return a, (a + 0.1 * torch.randn(*shape, generator=g)).clamp(0, 1)


@pytest.mark.parametrize("seed", [0, 1])
def test_ssim_matches_scikit_image_valid_windows(seed):
    """Gaussian 11x11 window, sigma 1.5, population covariance, mean over the valid windows (torchmetrics' figure)."""
    a, b = _pair(seed)
    ref = structural_similarity(a.numpy(), b.numpy(), channel_axis=-1, data_range=1.0, gaussian_weights=True,
                                sigma=1.5, use_sample_covariance=False)
    assert ssim(a, b) == pytest.approx(float(ref), abs=1e-5)
    assert ssim(a, b, padding="same") < ssim(a, b)  # zero-padded borders pull kornia's default down


def test_psnr_matches_scikit_image_and_ssim_checks_sizes():
    a, b = _pair(2)
    assert psnr(a, b) == pytest.approx(peak_signal_noise_ratio(a.numpy(), b.numpy(), data_range=1.0), abs=1e-4)
    with pytest.raises(ValueError, match="smaller than"):
        ssim(torch.rand(8, 8, 3), torch.rand(8, 8, 3))
