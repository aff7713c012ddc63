"""Matplotlib figures the pipelines write: metric curves against steps and seconds, image grids.

Each figure is written atomically into a folder that must exist (:func:`toolkit._atomic.atomic_open`):
a kill or a full disk never leaves half a PNG under its name.
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Sequence

import numpy as np

from ._atomic import atomic_open

__all__ = ["plot_curves", "image_grid", "to_uint8", "colorize"]


def _pyplot():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _save(plt, fig, path, title: str = "") -> Path:
    """Title, lay out, write (atomically, the format of the extension) and close a figure."""
    if title:
        fig.suptitle(title)
    fig.tight_layout()
    path = Path(path)
    try:
        with atomic_open(path, "wb", parents=False) as fh:
            fig.savefig(fh, dpi=110, format=path.suffix[1:].lower() or "png")
    finally:
        plt.close(fig)
    return path


def plot_curves(path, rows: Sequence[dict], series: Sequence[str], title: str = "", ylabel: str = "PSNR (dB)",
                loss_series: Sequence[str] = ()) -> Path:
    """Plot ``series`` (keys of ``rows``) against ``step`` and against ``seconds``, side by side.

    Rows whose value is missing or not finite are skipped per series. ``loss_series`` (e.g. the
    training MSE) get a third panel against ``step`` with a log-scale axis (positive values only).

    Example:
        >>> import tempfile, os
        >>> rows = [{"step": 1, "seconds": 0.1, "psnr": 10.0}, {"step": 2, "seconds": 0.2, "psnr": float("nan")}]
        >>> plot_curves(os.path.join(tempfile.mkdtemp(), "psnr.png"), rows, ["psnr"]).name
        'psnr.png'
    """
    plt = _pyplot()
    fig, axes = plt.subplots(1, 3 if loss_series else 2, figsize=(15 if loss_series else 10, 3.6))
    for key in loss_series:
        pts = [(r["step"], float(r[key])) for r in rows if r.get(key) not in (None, "") and math.isfinite(float(r[key]))
               and float(r[key]) > 0]
        if pts:
            axes[2].plot(*zip(*pts), label=key, marker="." if len(pts) < 30 else None)
    if loss_series:
        axes[2].set_yscale("log")
        axes[2].set_xlabel("step")
        axes[2].set_ylabel("training loss (log)")
        axes[2].grid(alpha=0.3, which="both")
        axes[2].legend()
    for key in series:
        pts = [(r["step"], r["seconds"], r[key]) for r in rows if r.get(key) is not None and math.isfinite(float(r[key]))]
        if not pts:
            continue
        st, sec, val = zip(*pts)
        axes[0].plot(st, val, label=key, marker="." if len(pts) < 30 else None)
        axes[1].plot(sec, val, label=key, marker="." if len(pts) < 30 else None)
    axes[0].set_xlabel("step")
    axes[1].set_xlabel("seconds (wall clock, training)")
    for ax in axes[:2]:
        ax.set_ylabel(ylabel)
        ax.grid(alpha=0.3)
        ax.legend()
    return _save(plt, fig, path, title)


def to_uint8(img) -> np.ndarray:
    """``(..., 3)`` float image in ``[0, 1]`` (tensor or array) to uint8.

    Example:
        >>> import torch
        >>> to_uint8(torch.tensor([[-0.5, 0.5, 2.0]]))
        array([[  0, 128, 255]], dtype=uint8)
    """
    a = img.detach().cpu().numpy() if hasattr(img, "detach") else np.asarray(img)
    return (np.clip(a, 0.0, 1.0) * 255.0 + 0.5).astype(np.uint8)


def colorize(values, vmin: float, vmax: float, mask=None, cmap: str = "turbo") -> np.ndarray:
    """Map a ``(H, W)`` array to a ``(H, W, 3)`` uint8 colour image; ``mask == False`` pixels are black.

    Example:
        >>> img = colorize(np.array([[2.0, 6.0]]), 2.0, 6.0, mask=np.array([[True, False]]))
        >>> img.shape, img.dtype, img[0, 1].tolist()
        ((1, 2, 3), dtype('uint8'), [0, 0, 0])
    """
    import matplotlib

    a = values.detach().cpu().numpy() if hasattr(values, "detach") else np.asarray(values)
    t = np.clip((a - vmin) / max(vmax - vmin, 1e-12), 0.0, 1.0)
    rgb = matplotlib.colormaps[cmap](t)[..., :3]
    if mask is not None:
        m = mask.detach().cpu().numpy() if hasattr(mask, "detach") else np.asarray(mask)
        rgb = rgb * m[..., None]
    return to_uint8(rgb)


def image_grid(path, images: Sequence, labels: Sequence[str], ncols: int | None = None, title: str = "") -> Path:
    """Save labelled images (uint8 or float ``(H, W, 3)``) in a grid.

    Example:
        >>> import tempfile, os, torch
        >>> p = image_grid(os.path.join(tempfile.mkdtemp(), "grid.png"), [np.zeros((4, 4, 3)), torch.ones(4, 4, 3)], ["a", "b"])
        >>> p.exists()
        True
    """
    plt = _pyplot()
    n = len(images)
    ncols = ncols or n
    nrows = math.ceil(n / ncols)
    fig, axes = plt.subplots(nrows, ncols, figsize=(3 * ncols, 3 * nrows + (0.4 if title else 0)), squeeze=False)
    for ax in axes.flat:
        ax.axis("off")
    for ax, img, lab in zip(axes.flat, images, labels):
        ax.imshow(img if np.asarray(img).dtype == np.uint8 else to_uint8(img))
        ax.set_title(lab, fontsize=9)
    return _save(plt, fig, path, title)
