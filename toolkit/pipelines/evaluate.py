"""Evaluate a trained checkpoint on a split with images: PSNR, SSIM (kornia) and seconds per frame."""

from __future__ import annotations

import sys
import time

from .. import distributed as dist
from ..data import SceneDataset, load_dataset
from ..errors import ToolkitError
from ..metrics import psnr, ssim
from .render import model_from_checkpoint

__all__ = ["evaluate_checkpoint"]

SSIM_WINDOW = 11


def evaluate_checkpoint(checkpoint, data, split: str = "val", device: str = "cpu", chunk: int = 8192, notes=None) -> dict:
    """Render every view of ``split`` (``images_<split>`` with ``c2ws_<split>``) and score it.

    ``notes``: a text stream for remarks (e.g. a resolution other than the trained one); default
    ``sys.stderr``, so standard output carries the JSON report only.

    Returns a JSON-able dict: ``split``, ``num_images``, ``psnr`` (mean of per-image PSNR, as
    training's validation reports it), ``ssim`` (valid windows, comparable with published NeRF
    tables; ``ssim_window`` says so; ``None`` for images smaller than the window),
    ``psnr_per_image``, ``seconds_per_frame``.

    Under torchrun (:mod:`toolkit.distributed`) the ranks score every ``world``-th view each and
    rank 0 returns the report of all views (``seconds_per_frame``: the group's wall clock over the
    views); the other ranks return ``None``.

    Example:
        >>> import tempfile, os
        >>> from toolkit.cameras import Cameras, orbit_poses
        >>> from toolkit.data import Split
        >>> from toolkit.pipelines.train_nerf import train_nerf
        >>> cams = Cameras.from_focal(5.0, orbit_poses(2, 4.0), 4, 4)
        >>> ds = SceneDataset(train=Split(cams, torch.rand(2, 4, 4, 3)), val=Split(cams, torch.rand(2, 4, 4, 3)))
        >>> cfg = {"model": "vanilla", "width": 8, "depth": 2, "skips": [], "num_samples": 4, "batch_rays": 16}
        >>> out = tempfile.mkdtemp()
        >>> _ = train_nerf(ds, cfg, out, steps=1, progress=False)
        >>> report = evaluate_checkpoint(os.path.join(out, "checkpoint.pt"), ds, split="val")
        >>> report["num_images"], len(report["psnr_per_image"]), report["checkpoint_step"]
        (2, 2, 1)
    """
    model, ckpt = model_from_checkpoint(checkpoint, device)
    dataset = data if isinstance(data, SceneDataset) else load_dataset(data)
    sp = dataset.split(split)
    if sp.images is None or len(sp) == 0:
        raise ToolkitError(f"the {split!r} split of {dataset.source} has no images to compare against")
    scene = ckpt["scene"]
    if (sp.cameras.height, sp.cameras.width) != (scene["height"], scene["width"]) and dist.is_main():
        print(f"note: evaluating at {sp.cameras.height}x{sp.cameras.width}; the model was trained at {scene['height']}x{scene['width']}",
              file=notes or sys.stderr)
    bg = scene.get("background")
    import torch

    background = None if bg is None else torch.tensor(bg, dtype=torch.float32)
    scores, t0 = [], time.perf_counter()
    for i in dist.shard(len(sp)):
        out = model.render_image(sp.cameras, i, dataset.near, dataset.far, ("rgb",), chunk, background)
        scores.append((psnr(out["rgb"], sp.images[i]),
                       ssim(out["rgb"], sp.images[i], SSIM_WINDOW) if min(sp.cameras.height, sp.cameras.width) >= SSIM_WINDOW else None))
    scores = dist.gather_to_main(len(sp), scores)  # every view, in order, on rank 0
    elapsed = time.perf_counter() - t0
    if scores is None:
        return None
    psnrs = [p for p, _ in scores]
    ssims = [s for _, s in scores if s is not None]
    return {
        "split": split,
        "num_images": len(sp),
        "psnr": sum(psnrs) / len(psnrs),
        "ssim": sum(ssims) / len(ssims) if ssims else None,
        "ssim_window": "gaussian 11x11, sigma 1.5, valid windows only (as torchmetrics/nerfstudio and scikit-image)",
        "psnr_per_image": psnrs,
        "seconds_per_frame": elapsed / len(sp),
        "checkpoint_step": int(ckpt["step"]),
    }
