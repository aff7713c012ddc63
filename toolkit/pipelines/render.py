"""Rendering trained models along pose paths: frames and videos (images in chunks: :meth:`toolkit.models.Model.render_image`)."""

from __future__ import annotations

from pathlib import Path
from typing import Optional, Sequence

import numpy as np
import torch

from .. import distributed as dist
from .. import kernels
from .._atomic import WriteError, atomic_path, write_image
from ..cameras import Cameras, orbit_poses
from ..arguments import one_line
from ..checkpoints import SCENE_KEYS, check_config, check_scene, check_weights, load_checkpoint, load_weights
from ..errors import ToolkitError
from ..memory import check_fits, render_bytes
from ..models import build_model
from ..plots import colorize, to_uint8

__all__ = ["model_from_checkpoint", "model_from_payload", "scene_orbit", "render_path", "write_video", "SCENE_KEYS"]


def model_from_checkpoint(path, device="cpu"):
    """Rebuild the model of a training checkpoint: ``(model, checkpoint_dict)``.

    Raises:
        ToolkitError: not a checkpoint, or its weights do not fit its model config.

    Example:
        >>> import tempfile, os
        >>> from toolkit.checkpoints import save_checkpoint
        >>> cfg = {"model": "vanilla", "width": 8, "depth": 2, "skips": [], "num_samples": 4}
        >>> K = torch.tensor([[5.0, 0, 2], [0, 5, 2], [0, 0, 1]])
        >>> scene = {"near": 2.0, "far": 6.0, "height": 4, "width": 4, "K": K, "train_c2ws": torch.eye(4)[None]}
        >>> p = save_checkpoint(os.path.join(tempfile.mkdtemp(), "c.pt"),
        ...                     {"config": cfg, "model": build_model(cfg).state_dict(), "scene": scene})
        >>> model, ckpt = model_from_checkpoint(p)
        >>> type(model).__name__, model.training, ckpt["scene"]["far"]
        ('RadianceFieldModel', False, 6.0)
    """
    ckpt = load_checkpoint(path, map_location=device)
    return model_from_payload(ckpt, f"checkpoint {path}", device), ckpt


def model_from_payload(ckpt: dict, source: str = "the checkpoint", device="cpu"):
    """The model of a loaded training checkpoint ``ckpt`` (in eval mode on ``device``); ``source``
    names it in errors. :func:`model_from_checkpoint` reads the file; a resumed run passes the
    checkpoint its rank 0 read.

    Before a model is built, the checkpoint is checked as strictly as the command line: its config
    against the setting table (:func:`toolkit.checkpoints.check_config`), every weight (and a
    pose-refined run's camera weights) for NaN and inf, and its scene (:func:`toolkit.checkpoints.check_scene`).

    Raises:
        ToolkitError: not a training checkpoint, a config or scene value out of range, a weight
            that is not finite, or weights that do not fit the model (each tensor named).

    Example:
        >>> cfg = {"model": "vanilla", "width": 8, "depth": 2, "skips": [], "num_samples": 4}
        >>> state = build_model(cfg).state_dict()
        >>> scene = {"near": 2.0, "far": 6.0, "height": 4, "width": 4, "K": torch.tensor([[5.0, 0, 2], [0, 5, 2], [0, 0, 1]]),
        ...          "train_c2ws": torch.eye(4)[None]}
        >>> model_from_payload({"config": cfg, "model": state, "scene": scene}).training
        False
        >>> state["field.density_head.weight"][0, 0] = float("inf")
        >>> model_from_payload({"config": cfg, "model": state, "scene": scene}, "c.pt")
        Traceback (most recent call last):
        ...
        toolkit.errors.ToolkitError: c.pt: model weight 'field.density_head.weight' holds inf
    """
    if not isinstance(ckpt, dict):
        raise ToolkitError(f"{source} is not a NeRF training checkpoint")
    for key in ("config", "model", "scene"):
        if key not in ckpt:
            raise ToolkitError(f"{source} is not a NeRF training checkpoint (no {key!r})")
    cfg = check_config(ckpt["config"], ckpt["model"], source)
    check_weights(ckpt["model"], source)
    camera = ckpt.get("camera")
    if isinstance(camera, dict) and isinstance(camera.get("state"), dict):
        check_weights(camera["state"], source, "camera weight")
    check_scene(ckpt["scene"], source)
    try:
        model = build_model(cfg)
    except (ValueError, TypeError, KeyError) as e:
        raise ToolkitError(f"{source}: its config does not build a {cfg['model']} model: {one_line(e)}") from None
    model = load_weights(model, ckpt["model"], source).to(device).eval()
    kernels.prepare(model)  # a first build of the fused kernels here, not inside the first frame
    return model


def scene_orbit(c2ws: torch.Tensor, n: int = 60) -> torch.Tensor:
    """An orbit around the scene seen by cameras ``c2ws`` ``(N, 4, 4)`` (OpenCV axes).

    The target is the point nearest to all optical axes (least squares), the up direction is the
    cameras' mean up (-y), the radius and elevation are the cameras' mean distance and elevation.

    Example:
        >>> c2w = scene_orbit(orbit_poses(8, 4.0, elevation_deg=30.0), n=5)
        >>> c2w.shape, [round(v, 3) for v in c2w[:, :3, 3].norm(dim=-1).tolist()]
        (torch.Size([5, 4, 4]), [4.0, 4.0, 4.0, 4.0, 4.0])
    """
    c2w = c2ws.double()
    o, z = c2w[:, :3, 3], c2w[:, :3, 2]
    A = torch.eye(3, dtype=torch.float64)[None] - z[:, :, None] * z[:, None, :]
    target = torch.linalg.lstsq(A.sum(0), (A @ o[:, :, None]).sum(0)).solution[:, 0]
    up = -c2w[:, :3, 1].mean(0)
    up = up / up.norm().clamp_min(1e-9)
    rel = o - target
    radius = float(rel.norm(dim=-1).mean())
    elev = float(torch.rad2deg(torch.asin((rel @ up / rel.norm(dim=-1)).clamp(-0.99, 0.99))).mean())
    elev = max(min(elev, 80.0), -80.0)
    return orbit_poses(n, radius, elev, target=tuple(target.tolist()), up=tuple(up.tolist()), dtype=c2ws.dtype)


def _depth_range(depth_and_masks, near: float, far: float) -> tuple[float, float]:
    """The 1st-99th percentile of the unmasked depths of all frames (``[near, far]`` if none)."""
    vals = torch.cat([d[m].flatten() for d, m in depth_and_masks])
    if vals.numel() < 2:
        return near, far
    lo, hi = torch.quantile(vals[torch.randperm(vals.numel())[:100000]].double(), torch.tensor([0.01, 0.99], dtype=torch.float64)).tolist()
    return (lo, hi) if hi > lo else (near, far)


def render_path(model, cameras: Cameras, near: float, far: float, out_dir, outputs: Sequence[str] = ("rgb",),
                background=None, acc_thresh: Optional[float] = None, chunk: int = 8192, progress: bool = True,
                fps: int = 15) -> dict:
    """Render every camera to ``out_dir`` as PNG frames and one GIF (and MP4 where imageio can) per output.

    Depth (normalised by opacity) is shown with a colour map over the 1st-99th percentile of the
    video's depths, the same range for every frame; rays whose opacity is below ``acc_thresh``
    (default 1e-3) are masked (black). Returns ``{output: [paths]}``. A render whose frames and chunk
    need more memory than the machine has is refused before the first frame
    (:func:`~toolkit.memory.render_bytes`). Every file is written atomically (a full disk stops the
    render with a :class:`toolkit._atomic.WriteError`, no half-written file left).

    Under torchrun (:mod:`toolkit.distributed`) the ranks render every ``world``-th frame each, and
    rank 0 gathers them and writes the same files one process writes; the other ranks return ``{}``.

    Example:
        >>> import tempfile
        >>> model = build_model({"model": "vanilla", "width": 8, "depth": 2, "skips": [], "num_samples": 4})
        >>> cams = Cameras.from_focal(5.0, orbit_poses(2, 4.0), 4, 4)
        >>> written = render_path(model, cams, 2.0, 6.0, tempfile.mkdtemp(), ("rgb", "depth"), acc_thresh=0.3, progress=False)
        >>> sorted(written), [p.name for p in written["rgb"][:3]]
        (['depth', 'rgb'], ['0000.png', '0001.png', 'rgb.gif'])
    """
    from tqdm import tqdm

    check_fits(f"rendering {len(cameras)} frames of {cameras.height}x{cameras.width} ({', '.join(outputs)}, chunk {chunk})",
               render_bytes(model, len(cameras), cameras.height, cameras.width, outputs, chunk))
    out_dir = Path(out_dir)
    need = set(outputs) | ({"opacity"} if "depth" in outputs else set())
    frames: dict[str, list] = {k: [] for k in outputs}
    for i in tqdm(dist.shard(len(cameras)), desc="render", disable=not progress or not dist.is_main(), unit="frame"):
        out = model.render_image(cameras, i, near, far, tuple(sorted(need)), chunk, background)
        for k in outputs:
            if k == "rgb":
                img = to_uint8(out["rgb"])
            elif k == "depth":  # kept raw: coloured below, over one range for the whole video
                acc = out["opacity"][..., 0]
                img = (out["depth"][..., 0] / acc.clamp_min(1e-6), acc >= (acc_thresh if acc_thresh is not None else 1e-3))
            else:
                img = to_uint8(out[k][..., 0:1].expand(*out[k].shape[:-1], 3))
            frames[k].append(img)
    if dist.is_distributed():  # every frame, in order, on rank 0
        gathered = dist.gather_to_main(len(cameras), [{k: frames[k][j] for k in outputs} for j in range(len(frames[outputs[0]]))])
        if gathered is None:
            return {}
        frames = {k: [g[k] for g in gathered] for k in outputs}
    if "depth" in frames:
        lo, hi = _depth_range(frames["depth"], near, far)
        frames["depth"] = [colorize(d, lo, hi, m) for d, m in frames["depth"]]
    written: dict[str, list] = {}
    for k in frames:  # made once: a folder removed while the frames are written is an error, not made again
        (out_dir / k).mkdir(parents=True, exist_ok=True)
    for k, fr in frames.items():
        d = out_dir / k
        paths = []
        for i, img in enumerate(fr):
            paths.append(write_image(d / f"{i:04d}.png", img, parents=False))
        paths.append(write_video(out_dir / f"{k}.gif", fr, fps))
        mp4 = write_video(out_dir / f"{k}.mp4", fr, fps)
        if mp4 is not None:
            paths.append(mp4)
        written[k] = paths
    return written


def write_video(path, frames: Sequence[np.ndarray], fps: int = 15):
    """Write frames as a GIF (always) or an MP4 (when imageio has an ffmpeg backend; else ``None``), atomically.

    Example:
        >>> import tempfile, os
        >>> frames = [np.zeros((4, 4, 3), np.uint8), np.full((4, 4, 3), 255, np.uint8)]
        >>> write_video(os.path.join(tempfile.mkdtemp(), "v.gif"), frames).name
        'v.gif'
    """
    path = Path(path)
    if path.suffix == ".gif":
        return write_image(path, np.stack(frames), parents=False, duration=1000.0 / fps, loop=0)
    import imageio.v3 as iio

    try:
        with atomic_path(path, parents=False) as tmp:  # the ffmpeg plugins write files, not bytes
            iio.imwrite(tmp, np.stack(frames), extension=".mp4", fps=fps, codec="libx264")
        return path
    except WriteError:  # the disk's fault, not a missing plugin
        raise
    except Exception:  # no ffmpeg plugin installed: the GIF is the video (nothing is left under its name)
        return None
