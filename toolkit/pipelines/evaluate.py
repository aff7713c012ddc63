"""Evaluate a trained checkpoint on a split with images: PSNR, SSIM (kornia) and seconds per frame."""

from __future__ import annotations

import sys
import time

from .. import distributed as dist
from ..data import SceneDataset, load_dataset
from ..errors import ToolkitError
from ..metrics import psnr, ssim
from .render import model_from_checkpoint

__all__ = ["evaluate_checkpoint", "capped_psnr", "PSNR_CAP_DB"]

SSIM_WINDOW = 11
# the highest PSNR a report states: an exact match (MSE 0) has an infinite PSNR, which JSON cannot
# hold; 100 dB (MSE 1e-10) lies beyond what 8-bit images resolve, so no measured score is cut
PSNR_CAP_DB = 100.0


def capped_psnr(pred, target) -> float:
    """PSNR in dB of ``pred`` against ``target``, at most :data:`PSNR_CAP_DB` (an exact match reads the cap).

    Raises:
        ToolkitError: ``pred`` holds NaN or inf (a model that renders them has no score).

    Example:
        >>> img = torch.full((4, 4, 3), 0.5)
        >>> capped_psnr(img, img), round(capped_psnr(img, img + 0.1), 3)
        (100.0, 20.0)
    """
    import torch

    if not bool(torch.isfinite(pred).all()):
        raise ToolkitError("the model renders NaN or inf")
    return min(psnr(pred, target), PSNR_CAP_DB)


def evaluate_checkpoint(checkpoint, data, split: str = "val", device: str = "cpu", chunk: int = 8192, notes=None,
                        align_poses: bool = False, align_steps: int = 0, align_lr: float = 2e-3) -> dict:
    """Render every view of ``split`` (``images_<split>`` with ``c2ws_<split>``) and score it.

    ``align_poses``: move the evaluated cameras into the model's frame first: the similarity
    (Umeyama, on the camera centres) that takes the given training cameras to the refined ones of
    a pose-refined run (the identity for a run without refinement), and its learned focal scale;
    then, with ``align_steps > 0``, each view's pose is optimised against its image for that many
    Adam steps (lr ``align_lr``) with the model frozen (BARF's protocol). The report's
    ``pose_alignment`` says which was used.

    ``notes``: a text stream for remarks (e.g. a resolution other than the trained one); default
    ``sys.stderr``, so standard output carries the JSON report only.

    Returns a JSON-able dict (finite numbers only): ``split``, ``num_images``, ``psnr`` (mean of
    per-image PSNR, as training's validation reports it; each at most ``psnr_cap_db``, which an
    exact match reads: :func:`capped_psnr`), ``ssim`` (valid windows, comparable with published NeRF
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
    cameras, near, far = sp.cameras, dataset.near, dataset.far
    alignment = {"method": "none", "refined_model": ckpt.get("camera") is not None}
    if align_steps and not align_poses:
        raise ValueError("align_steps needs align_poses")
    if align_poses:  # every rank aligns every view (the photometric steps are not sharded)
        cameras, near, far, alignment = _align(model, ckpt, sp, near, far, align_steps, align_lr, chunk, background, alignment,
                                              getattr(dataset, "aabb", None))
    scores, t0 = [], time.perf_counter()
    for i in dist.shard(len(sp)):
        out = model.render_image(cameras, i, near, far, ("rgb",), chunk, background)
        try:
            score = capped_psnr(out["rgb"], sp.images[i])
        except ToolkitError as e:
            raise ToolkitError(f"{checkpoint}: view {i} of the {split!r} split: {e}") from None
        scores.append((score,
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
        "psnr_cap_db": PSNR_CAP_DB,
        "seconds_per_frame": elapsed / len(sp),
        "checkpoint_step": int(ckpt["step"]),
        "pose_alignment": alignment,
    }


def _align(model, ckpt, sp, near, far, steps, lr, chunk, background, alignment, aabb=None):
    import torch

    from ..cameras import Cameras
    from .camera_refine import (aligned_cameras, camera_distance, correction_from_checkpoint, optimise_view_pose,
                                pivot_depths, scene_centre)

    scene = ckpt["scene"]
    given = scene["train_c2ws"]
    refined = scene.get("refined_c2ws", given)
    corr = correction_from_checkpoint(ckpt)
    focal = 1.0 if corr is None else float(corr.focal_scale().detach())
    cams, s = aligned_cameras(sp.cameras, given, refined, focal)
    alignment.update(method="umeyama", scale=s, focal_scale=focal, steps=0)
    near, far = near * s, far * s
    if steps:
        centre = scene_centre(aabb)  # as the trainer's pivots and translation unit
        scale = camera_distance(given, centre) if corr is None else corr.translation_scale
        depths = pivot_depths(cams.c2w, centre).tolist()
        views = [optimise_view_pose(model, cams[i], sp.images[i], near, far, steps, lr, background=background,
                                    seed=i, translation_scale=scale, pivot_depth=depths[i]) for i in range(len(sp))]
        cams = Cameras(torch.cat([v.K for v in views]), torch.cat([v.c2w for v in views]), cams.height, cams.width)
        alignment.update(method="umeyama+photometric", steps=int(steps), lr=float(lr))
    return cams, near, far, alignment
