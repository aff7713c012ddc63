"""Fit a 2D neural field to one image: PSNR against steps and seconds, snapshots, sweeps.

Coordinates are pixel centres normalised to ``[0, 1]`` (``((col + 0.5) / W, (row + 0.5) / H)``,
:func:`toolkit.rays.image_coordinates`); each step trains on ``batch`` pixels drawn at random with
Adam on the MSE; PSNR is measured on the whole image (in eval, outside the training clock).

A loop of one's own takes the same pieces: :func:`image_field` (the field :func:`fit_image`
builds), :func:`toolkit.rays.image_coordinates` and :func:`predict_image` (the whole image, in chunks).

Example:
    >>> from toolkit.metrics import psnr
    >>> image = torch.rand(8, 8, 3)
    >>> field, coords = image_field(8, 8, hidden_width=16, num_frequencies=4), image_coordinates(8, 8)
    >>> opt = torch.optim.Adam(field.parameters(), lr=1e-2)
    >>> for step in range(5):
    ...     loss = F.mse_loss(field(coords), image.reshape(-1, 3))
    ...     opt.zero_grad(); loss.backward(); opt.step()
    >>> isinstance(psnr(predict_image(field, coords, 8, 8), image), float)
    True
"""

from __future__ import annotations

import csv
import math
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Optional, Sequence

import numpy as np
import torch
from torch.nn import functional as F

from .. import kernels
from .._atomic import atomic_open, write_image
from ..data.images import read_image, to_rgb
from ..errors import ToolkitError
from ..fields import NeuralField2D
from ..metrics import psnr
from ..plots import image_grid, plot_curves, to_uint8
from ..rays import image_coordinates

# image_coordinates lives in toolkit.rays beside the other pixel functions; re-exported for old imports
__all__ = ["FitResult", "fit_image", "image_field", "predict_image", "load_image", "default_image", "image_coordinates"]


@dataclass
class FitResult:
    """What :func:`fit_image` returns: the model, ``history`` rows (``step``, ``seconds``, ``psnr``, ``loss``: the batch MSE), the final
    ``(H, W, 3)`` prediction, its PSNR and the training seconds.

    Example:
        >>> r = fit_image(np.random.default_rng(0).random((4, 4, 3)), steps=2, width=8, batch=8, progress=False, device="cpu")
        >>> isinstance(r, FitResult), r.final.shape, [row["step"] for row in r.history]
        (True, torch.Size([4, 4, 3]), [1, 2])
    """

    model: torch.nn.Module
    history: list = field(default_factory=list)  # rows of step, seconds, psnr, loss
    final: Optional[torch.Tensor] = None  # (H, W, 3)
    psnr: float = float("nan")
    seconds: float = 0.0


def default_image() -> np.ndarray:
    """The built-in photograph: scikit-image's ``astronaut`` (512x512 RGB, no download).

    Example:
        >>> img = default_image(); img.shape, img.dtype
        ((512, 512, 3), dtype('uint8'))
    """
    from skimage import data

    return data.astronaut()


def load_image(path) -> np.ndarray:
    """Read an image as ``(H, W, 3)`` float32 in ``[0, 1]`` (EXIF orientation applied).

    8- and 16-bit images are scaled by their range; gray is repeated to RGB; alpha is dropped.

    Example:
        >>> import tempfile, os
        >>> import imageio.v3 as iio
        >>> d = tempfile.mkdtemp()
        >>> p = os.path.join(d, "rgba.png"); iio.imwrite(p, np.full((3, 5, 4), 200, np.uint8))
        >>> load_image(p).shape
        (3, 5, 3)
        >>> p = os.path.join(d, "gray16.png"); iio.imwrite(p, np.full((2, 2), 32768, np.uint16))
        >>> round(float(load_image(p).max()), 3)   # 16 bits: half of white, not clipped to 1
        0.5
    """
    p = Path(path)
    if not p.is_file():
        raise ToolkitError(f"no such image: {p}")
    try:
        img = read_image(p, rotate=True)
    except Exception as e:
        raise ToolkitError(f"cannot read image {p}: {e}") from None
    if img.ndim == 4 and img.shape[0] == 1:  # a one-frame animation
        img = img[0]
    if img.ndim == 3 and img.shape[-1] == 4:
        img = img[..., :3]
    if img.ndim not in (2, 3):
        raise ToolkitError(f"{p} is not a single still image (shape {img.shape})")
    return to_rgb(img, f"image {p}")


def image_field(height: int, width: int, encoding: str = "sinusoidal", hidden_width: int = 256, num_layers: int = 4,
                num_frequencies: int = 10) -> NeuralField2D:
    """The 2D field :func:`fit_image` trains on an ``height x width`` image (what ``toolkit fit-image`` builds).

    ``encoding="sinusoidal"``: the positional encoding with ``num_frequencies`` (``L``) frequencies;
    ``encoding="grid"``: :func:`toolkit.encodings.image_grid_encoding` sized to the image
    (``num_frequencies`` unused). ``hidden_width`` and ``num_layers`` shape the MLP.

    Shapes: the field maps ``(..., 2)`` coordinates in ``[0, 1]`` (:func:`toolkit.rays.image_coordinates`) to ``(..., 3)`` RGB.

    Example:
        >>> field = image_field(16, 16, "grid", hidden_width=8, num_layers=2)
        >>> field(image_coordinates(16, 16)).shape, type(field.encoding).__name__
        (torch.Size([256, 3]), 'MultiResGridEncoding')
        >>> image_field(16, 16, num_frequencies=4, hidden_width=8).encoding.out_dim
        18
    """
    if encoding == "grid":
        try:
            from ..encodings import image_grid_encoding
        except ImportError as e:
            raise ToolkitError(f"the grid encoding is not available: {e}") from None
        return NeuralField2D(width=hidden_width, num_layers=num_layers, encoding=image_grid_encoding(height, width))
    if encoding == "sinusoidal":
        return NeuralField2D(num_frequencies=num_frequencies, width=hidden_width, num_layers=num_layers)
    raise ToolkitError(f"encoding must be 'sinusoidal' or 'grid', got {encoding!r}")


@torch.no_grad()
def predict_image(model: torch.nn.Module, coords: torch.Tensor, height: int, width: int, chunk: int = 65536) -> torch.Tensor:
    """The whole ``(height, width, 3)`` image a 2D field predicts at ``coords`` ``(height * width, 2)``.

    Runs in eval mode without gradients, ``chunk`` coordinates at a time (memory stays bounded on
    large images), and puts the model back in training mode.

    Example:
        >>> field = image_field(4, 6, num_frequencies=2, hidden_width=8)
        >>> predict_image(field, image_coordinates(4, 6), 4, 6, chunk=5).shape, field.training
        (torch.Size([4, 6, 3]), True)
    """
    model.eval()
    out = torch.cat([model(c) for c in coords.split(chunk)]).reshape(height, width, 3)
    model.train()
    return out


def fit_image(
    image: np.ndarray,
    out_dir=None,
    steps: int = 2000,
    width: int = 256,
    num_layers: int = 4,
    num_frequencies: int = 10,
    lr: float = 1e-2,
    batch: int = 10000,
    log_every: int = 25,
    snapshots: Sequence[int] = (1, 100, 500),
    encoding: str = "sinusoidal",
    seed: int = 0,
    progress: bool = True,
    device: Optional[str] = None,
) -> FitResult:
    """Fit :class:`~toolkit.fields.NeuralField2D` to ``image`` ``(H, W, 3)`` (uint8, uint16 or float in ``[0, 1]``).

    ``encoding="grid"`` uses the multiresolution grid encoding of :mod:`toolkit.encodings`.
    With ``out_dir``, writes ``metrics.csv`` (``step,seconds,psnr``; seconds of training wall clock),
    ``psnr.png``, ``step_XXXXX.png`` snapshots and ``final.png``.

    Example:
        >>> import tempfile, os
        >>> out = tempfile.mkdtemp()
        >>> r = fit_image(np.zeros((8, 8, 3), np.uint8), out, steps=3, width=8, batch=16, snapshots=(1,), progress=False, device="cpu")
        >>> r.final.shape, sorted(os.listdir(out))
        (torch.Size([8, 8, 3]), ['final.png', 'metrics.csv', 'progress.png', 'psnr.png', 'step_00001.png', 'step_00003.png'])
    """
    img = np.asarray(image)
    if img.ndim != 3 or img.shape[-1] < 3:
        raise ToolkitError(f"image must be (H, W, 3), got {img.shape}")
    target = torch.from_numpy(to_rgb(img[..., :3], "image"))
    H, W, _ = target.shape
    for name, v, low in (("steps", steps, 1), ("width", width, 1), ("num_layers", num_layers, 2), ("batch", batch, 1),
                         ("log_every", log_every, 1)):
        if isinstance(v, bool) or not isinstance(v, int) or v < low:
            raise ToolkitError(f"{name} must be an integer >= {low}, got {v}")
    if isinstance(num_frequencies, bool) or not isinstance(num_frequencies, int) or num_frequencies < 0:
        raise ToolkitError(f"L must be an integer >= 0, got {num_frequencies}")
    if not (isinstance(lr, (int, float)) and math.isfinite(lr) and lr > 0):
        raise ToolkitError(f"lr must be a positive number, got {lr}")
    device = torch.device(device or ("cuda" if torch.cuda.is_available() else "cpu"))
    torch.manual_seed(seed)
    model = image_field(H, W, encoding, width, num_layers, num_frequencies).to(device)
    kernels.prepare(model)  # a first build of the fused kernels (a grid encoding's) off the fit's clock
    coords = image_coordinates(H, W).to(device)
    colours = target.reshape(-1, 3).to(device)
    opt = torch.optim.Adam(model.parameters(), lr=lr)
    g = torch.Generator().manual_seed(seed)
    out = Path(out_dir) if out_dir is not None else None
    if out is not None:
        out.mkdir(parents=True, exist_ok=True)
    history, seconds, snaps = [], 0.0, {}
    from tqdm import tqdm

    bar = tqdm(range(1, steps + 1), disable=not progress, unit="step", desc="fit-image", dynamic_ncols=True)
    for step in bar:
        t0 = time.perf_counter()
        idx = torch.randint(H * W, (min(batch, H * W),), generator=g).to(device)
        loss = F.mse_loss(model(coords[idx]), colours[idx])
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        seconds += time.perf_counter() - t0
        if step % log_every == 0 or step == steps or step == 1 or step in snapshots:
            pred = predict_image(model, coords, H, W)
            history.append({"step": step, "seconds": round(seconds, 4), "psnr": round(psnr(pred, target.to(device)), 4),
                            "loss": float(f"{loss.item():.6g}")})
            bar.set_postfix(psnr=history[-1]["psnr"])
            if step in snapshots or step == steps:
                snaps[step] = pred.cpu()
    final = predict_image(model, coords, H, W).cpu()
    result = FitResult(model, history, final, history[-1]["psnr"], seconds)
    if out is not None:  # every file atomically, into the folder made above (one removed meanwhile is an error)
        with atomic_open(out / "metrics.csv", "w", parents=False, newline="") as fh:
            w = csv.DictWriter(fh, fieldnames=["step", "seconds", "psnr", "loss"])
            w.writeheader()
            w.writerows(history)
        plot_curves(out / "psnr.png", history, ["psnr"], title=f"2D field ({encoding}), {H}x{W}", loss_series=["loss"])
        for s, im in snaps.items():
            write_image(out / f"step_{s:05d}.png", to_uint8(im), parents=False)
        write_image(out / "final.png", to_uint8(final), parents=False)
        image_grid(out / "progress.png", [snaps[s] for s in sorted(snaps)] + [target],
                   [f"step {s}" for s in sorted(snaps)] + ["target"])
    return result
