"""``toolkit demo``: the whole NeRF job on a scene the toolkit makes itself (no download, no data folder).

Renders the analytic scene of :mod:`toolkit.data.demo_scene` from known poses, trains a model on it
for a few minutes, and renders an orbit: curves, validation renders and GIFs in one folder.
"""

from __future__ import annotations

from pathlib import Path

from ..data import load_dataset
from ..data.demo_scene import make_demo_dataset
from ..models import MODEL_PRESETS, model_config
from .render import render_path, scene_orbit
from .train_nerf import train_nerf

__all__ = ["run_demo", "demo_config"]


def demo_config(model: str | None = None, size: int = 64) -> dict:
    """The model the demo trains: the fast grid model where available, else a small MLP NeRF.

    The grid's voxels are no smaller than a pixel: the box fills about the frame's width, and the
    model shrinks it onto the scene (about 3/4 of its side), so the grid ends with 3/4 as many
    vertices a side as the ``size`` x ``size`` images have pixels. A finer grid has voxels the 40
    training views cannot pin down, and fits them while new views get worse. It reaches that grid in one
    upsample (no late one: ``upsample_fractions=[]``), the schedule ``demo_resolution.py`` measured.

    Example:
        >>> small = demo_config("small")
        >>> small["model"], small["width"], small["num_samples"]
        ('vanilla', 128, 48)
        >>> fast = demo_config("fast", size=64)
        >>> fast["resolution"], fast["coarse_resolution"]
        (48, 24)
    """
    if (model or "fast") == "fast" and "fast" in MODEL_PRESETS:
        vertices = max(3 * size // 4, 8)
        return model_config("fast", resolution=vertices, coarse_resolution=max(vertices // 2, 4), upsample_fractions=[])
    if model not in (None, "fast", "small"):
        return model_config(model)
    return model_config("vanilla", width=128, depth=4, skips=[2], num_samples=48, batch_rays=1024, lr=2e-3, lr_final=2e-4,
                        position_frequencies=8)


def run_demo(out_dir, minutes: float = 3.0, steps: int | None = None, size: int = 64, model: str | None = None,
             orbit_frames: int = 36, progress: bool = True, seed: int = 0, overwrite: bool = False) -> dict:
    """Generate the scene, train, render; returns a dict of what went where and the final val PSNR.

    ``overwrite``: replace the demo run ``out_dir`` already holds (else that is an error).


    Example:
        >>> import tempfile
        >>> r = run_demo(tempfile.mkdtemp(), steps=1, size=8, model="small", orbit_frames=2, progress=False)
        >>> r["model"], r["steps"], r["orbit_gif"].endswith("rgb.gif")
        ('vanilla', 1, True)
    """
    out = Path(out_dir)
    data_path = out / "data" / f"demo_{size}.npz"
    if not data_path.exists():
        make_demo_dataset(data_path, size=size, seed=seed)
    dataset = load_dataset(data_path)
    cfg = demo_config(model, size)
    result = train_nerf(dataset, cfg, out / "train", steps=steps, minutes=minutes, val_every=max(10, steps // 10) if steps else 100,
                        progress=progress, data_path=str(data_path), seed=seed, lr_decay_steps=steps or 3000,
                        overwrite=overwrite)
    model_ = result.model.eval()
    poses = scene_orbit(dataset.train.cameras.c2w, orbit_frames)
    from ..cameras import Cameras

    cams = Cameras.from_K(dataset.train.cameras.K[0], poses, dataset.train.cameras.height, dataset.train.cameras.width)
    render_path(model_, cams, dataset.near, dataset.far, out / "orbit", ("rgb", "depth"), acc_thresh=0.3,
                progress=progress)
    return {
        "model": cfg["model"],
        "data": str(data_path),
        "metrics": str(out / "train" / "metrics.csv"),
        "curves": str(out / "train" / "psnr.png"),
        "checkpoint": str(out / "train" / "checkpoint.pt"),
        "validation_renders": str(out / "train" / "val"),
        "orbit_gif": str(out / "orbit" / "rgb.gif"),
        "depth_gif": str(out / "orbit" / "depth.gif"),
        "steps": result.step,
        "seconds": round(result.seconds, 1),
        "val_psnr": None if result.val_psnr is None else round(result.val_psnr, 2),
    }
