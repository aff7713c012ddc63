"""The pipeline subcommands of ``toolkit``: ``fit-image``, ``train``, ``render``, ``eval``, ``demo``."""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from ..arguments import parse_floats
from ..errors import ToolkitError

__all__ = ["register"]


def _ints(text: str) -> list:
    try:
        return [int(x) for x in text.split(",") if x.strip()]
    except ValueError:
        raise ToolkitError(f"expected comma-separated integers, got {text!r}") from None


# ---------------------------------------------------------------- fit-image
# defaults per encoding: CS180's for the sinusoidal MLP; for the grid a small decoder, a larger lr
# and large batches (measured in benchmarks/image_psnr_vs_time.py: 30 dB on 512x512 in ~7 s)
FIT_DEFAULTS = {
    "sinusoidal": {"steps": 2000, "width": 256, "layers": 4, "lr": 1e-2, "batch": 10000},
    "grid": {"steps": 300, "width": 32, "layers": 2, "lr": 3e-2, "batch": 65536},
}


def _fit_image(args) -> int:
    from .fit_image import default_image, fit_image, load_image

    for k, v in FIT_DEFAULTS[args.encoding].items():
        if getattr(args, k) is None:
            setattr(args, k, v)
    image = load_image(args.image) if args.image else default_image()
    if args.sweep:
        return _sweep(args, image)
    res = fit_image(image, args.out, steps=args.steps, width=args.width, num_layers=args.layers, num_frequencies=args.L,
                    lr=args.lr, batch=args.batch, log_every=args.log_every, snapshots=_ints(args.snapshots),
                    encoding=args.encoding, seed=args.seed, progress=not args.quiet)
    print(f"PSNR {res.psnr:.2f} dB after {res.history[-1]['step']} steps, {res.seconds:.1f} s of training; wrote {args.out}/"
          "{metrics.csv,psnr.png,final.png,progress.png}")
    return 0


def _sweep(args, image) -> int:
    import csv
    import itertools

    from ..plots import image_grid
    from .fit_image import fit_image

    grid = {}
    for item in args.sweep:
        if "=" not in item:
            raise ToolkitError(f"--sweep takes NAME=V1,V2 items (width, L, layers, lr, batch), got {item!r}")
        k, v = item.split("=", 1)
        if k not in ("width", "L", "layers", "lr", "batch"):
            raise ToolkitError(f"cannot sweep {k!r}; choose from width, L, layers, lr, batch")
        conv = float if k == "lr" else int
        try:
            grid[k] = [conv(x) for x in v.split(",")]
        except ValueError:
            raise ToolkitError(f"bad values for {k}: {v!r}") from None
    keys = list(grid)
    rows, images, labels = [], [], []
    out = Path(args.out)
    for combo in itertools.product(*(grid[k] for k in keys)):
        s = dict(width=args.width, L=args.L, layers=args.layers, lr=args.lr, batch=args.batch)
        s.update(zip(keys, combo))
        name = "_".join(f"{k}{v}" for k, v in zip(keys, combo))
        res = fit_image(image, out / name, steps=args.steps, width=s["width"], num_layers=s["layers"], num_frequencies=s["L"],
                        lr=s["lr"], batch=s["batch"], log_every=args.log_every, snapshots=(), encoding=args.encoding,
                        seed=args.seed, progress=not args.quiet)
        rows.append({**{k: s[k] for k in keys}, "psnr": round(res.psnr, 2), "seconds": round(res.seconds, 1)})
        images.append(res.final)
        labels.append(f"{name}: {res.psnr:.2f} dB")
    with open(out / "sweep.csv", "w", newline="") as fh:
        w = csv.DictWriter(fh, fieldnames=list(rows[0]))
        w.writeheader()
        w.writerows(rows)
    ncols = len(grid[keys[-1]])
    image_grid(out / "sweep.png", images, labels, ncols=ncols)
    print(" | ".join(list(rows[0])))
    for r in rows:
        print(" | ".join(str(v) for v in r.values()))
    print(f"wrote {out}/sweep.png and {out}/sweep.csv")
    return 0


# ---------------------------------------------------------------- train
TRAIN_FLAGS = ("width", "depth", "num_samples", "num_fine_samples", "batch_rays", "lr", "lr_final")


def _settings(items) -> dict:
    """``KEY=VALUE`` model settings; values are JSON (``aabb=[-1,-1,-1,1,1,1]``, ``resolution=160``) or plain strings."""
    out = {}
    for item in items:
        if "=" not in item:
            raise ToolkitError(f"--set takes KEY=VALUE items, got {item!r}")
        k, v = item.split("=", 1)
        try:
            out[k] = json.loads(v)
        except json.JSONDecodeError:
            out[k] = v
    return out


def _train(args) -> int:
    from ..data import load_dataset
    from ..models import model_config
    from .train_nerf import train_nerf

    if args.steps is None and args.minutes is None:
        args.steps = 5000
    background = parse_floats(args.background, 3, "--background") if args.background else None
    dataset = load_dataset(args.data, background=background) if Path(args.data).is_dir() else load_dataset(args.data)
    if args.near is not None or args.far is not None:
        dataset.near = args.near if args.near is not None else dataset.near
        dataset.far = args.far if args.far is not None else dataset.far
        if not 0 <= dataset.near < dataset.far:
            raise ToolkitError(f"need 0 <= near < far, got {dataset.near}, {dataset.far}")
    overrides = {k: getattr(args, k) for k in TRAIN_FLAGS if getattr(args, k) is not None}
    overrides.update(_settings(args.set or []))
    if args.no_view_dependence:
        overrides["view_dependent"] = False
    try:
        model_config(args.model, **overrides)  # unknown model or setting: one error line before any work
    except ValueError as e:
        raise ToolkitError(str(e)) from None
    cfg = {"model": args.model, **overrides}
    res = train_nerf(dataset, cfg, args.out, steps=args.steps, minutes=args.minutes, val_every=args.val_every,
                     val_views=args.val_views, checkpoint_every=args.checkpoint_every,
                     checkpoint_minutes=args.checkpoint_minutes, resume=args.resume,
                     seed=args.seed, progress=not args.quiet, data_path=str(Path(args.data).resolve()), log_every=args.log_every)
    val = "n/a" if res.val_psnr is None else f"{res.val_psnr:.2f} dB"
    print(f"{'interrupted at' if res.interrupted else 'stopped at'} step {res.step} after {res.seconds:.1f} s of training; "
          f"val PSNR {val}; wrote {args.out}/metrics.csv, psnr.png, val/, checkpoint.pt")
    return 130 if res.interrupted else 0


# ---------------------------------------------------------------- render
def _render(args) -> int:
    import torch

    from ..cameras import Cameras
    from ..data import load_dataset
    from .render import model_from_checkpoint, render_path, scene_orbit

    model, ckpt = model_from_checkpoint(args.checkpoint)
    scene = ckpt["scene"]
    outputs = [o.strip() for o in args.outputs.split(",") if o.strip()]
    bad = set(outputs) - {"rgb", "depth", "opacity"}
    if bad or not outputs:
        raise ToolkitError(f"--outputs takes rgb,depth,opacity, got {args.outputs!r}")
    H, W = scene["height"], scene["width"]
    if args.poses == "test":
        data = args.data or scene.get("data")
        if not data:
            raise ToolkitError("the checkpoint names no dataset; pass --data")
        ds = load_dataset(data)
        c2w = ds.split("test").cameras.c2w
    else:
        c2w = scene_orbit(scene["train_c2ws"], args.frames)
    if args.max_frames:
        c2w = c2w[: args.max_frames]
    cams = Cameras.from_K(scene["K"], c2w, H, W)
    if args.scale != 1.0:
        cams = cams.resize(max(1, round(H * args.scale)), max(1, round(W * args.scale)))
    bg = parse_floats(args.background, 3, "--background") if args.background else scene.get("background")
    background = None if bg is None else torch.tensor(bg, dtype=torch.float32)
    written = render_path(model, cams, scene["near"], scene["far"], args.out, outputs, background, args.acc_thresh,
                          chunk=args.chunk, progress=not args.quiet, fps=args.fps)
    for k, paths in written.items():
        print(f"{k}: {len(cams)} frames in {Path(args.out) / k}/, video {paths[-1] if paths[-1].suffix == '.mp4' else paths[-1]}")
    return 0


# ---------------------------------------------------------------- eval
def _eval(args) -> int:
    from .evaluate import evaluate_checkpoint

    data = args.data
    if data is None:
        from ..checkpoints import load_checkpoint

        data = load_checkpoint(args.checkpoint).get("scene", {}).get("data")
        if not data:
            raise ToolkitError("the checkpoint names no dataset; pass --data")
    result = evaluate_checkpoint(args.checkpoint, data, args.split, chunk=args.chunk)
    print(json.dumps(result))
    return 0


# ---------------------------------------------------------------- demo
def _demo(args) -> int:
    from .demo import run_demo

    info = run_demo(args.out, minutes=args.minutes, steps=args.steps, size=args.size, model=args.model,
                    orbit_frames=args.frames, progress=not args.quiet)
    print(f"demo: trained the {info['model']} model for {info['steps']} steps ({info['seconds']} s); "
          f"val PSNR {info['val_psnr']} dB")
    for k in ("data", "metrics", "curves", "validation_renders", "checkpoint", "orbit_gif", "depth_gif"):
        print(f"  {k:20s} {info[k]}")
    return 0


def register(subparsers) -> None:
    """Add the NeRF commands (``fit-image``, ``train``, ``render``, ``eval``, ``demo``) to an argparse subparsers object.

    Example:
        >>> import argparse
        >>> sub = argparse.ArgumentParser(prog="toolkit").add_subparsers(dest="command")
        >>> register(sub)
        >>> sorted(sub.choices)
        ['demo', 'eval', 'fit-image', 'render', 'train']
    """
    p = subparsers.add_parser("fit-image", help="fit a 2D neural field to an image",
                              description="Fit a 2D neural field (positional encoding + MLP) to an image; with no IMAGE, "
                              "a photograph shipped with scikit-image. Defaults follow CS180.")
    p.add_argument("image", nargs="?", help="image file (default: scikit-image's astronaut)")
    p.add_argument("--out", required=True, help="output folder")
    p.add_argument("--steps", type=int, help="default 2000 (grid: 300)")
    p.add_argument("--width", type=int, help="default 256 (grid: 32)")
    p.add_argument("--layers", type=int, help="linear layers including the output layer; default 4 (grid: 2)")
    p.add_argument("--L", type=int, default=10, help="positional-encoding frequencies")
    p.add_argument("--lr", type=float, help="default 1e-2 (grid: 3e-2)")
    p.add_argument("--batch", type=int, help="random pixels a step; default 10000 (grid: 65536)")
    p.add_argument("--encoding", choices=["sinusoidal", "grid"], default="sinusoidal")
    p.add_argument("--log-every", type=int, default=25)
    p.add_argument("--snapshots", default="1,100,500,2000", help="steps whose reconstruction is saved")
    p.add_argument("--sweep", nargs="+", metavar="NAME=V1,V2", help="train a grid, e.g. width=128,256 L=4,10")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.set_defaults(func=_fit_image)

    p = subparsers.add_parser("train", help="train a NeRF on a dataset",
                              description="Train a NeRF on a CS180 .npz or a Blender folder. Stops after --steps or "
                              "--minutes, whichever comes first; --resume continues from DIR/checkpoint.pt.")
    p.add_argument("data", help="CS180-layout .npz or a folder with transforms_*.json")
    p.add_argument("--out", required=True)
    p.add_argument("--model", default="vanilla", help="vanilla (CS180 reference), hierarchical (coarse+fine) or fast")
    p.add_argument("--steps", type=int)
    p.add_argument("--minutes", type=float)
    p.add_argument("--val-every", type=int, default=250)
    p.add_argument("--val-views", type=int, help="val images rendered at each validation (default all)")
    p.add_argument("--checkpoint-every", type=int, help="default: --val-every")
    p.add_argument("--checkpoint-minutes", type=float, default=5.0,
                   help="also checkpoint after this many minutes of wall clock since the last one (default 5)")
    p.add_argument("--resume", action="store_true")
    p.add_argument("--background", help="r,g,b in [0,1] to composite RGBA images on (Blender folders)")
    p.add_argument("--near", type=float)
    p.add_argument("--far", type=float)
    for k in TRAIN_FLAGS:
        p.add_argument("--" + k.replace("_", "-"), type=float if k.startswith("lr") else int, dest=k)
    p.add_argument("--set", nargs="+", metavar="KEY=VALUE", help="any model setting, e.g. --set resolution=160 aabb=[-1,-1,-1,1,1,1]")
    p.add_argument("--log-every", type=int, default=10, help="steps between metrics.csv rows")
    p.add_argument("--no-view-dependence", action="store_true")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--quiet", action="store_true")
    p.set_defaults(func=_train)

    p = subparsers.add_parser("render", help="render a trained checkpoint along a camera path")
    p.add_argument("checkpoint")
    p.add_argument("--out", required=True)
    p.add_argument("--poses", choices=["test", "orbit"], default="orbit")
    p.add_argument("--data", help="dataset with c2ws_test (default: the one the checkpoint was trained on)")
    p.add_argument("--outputs", default="rgb", help="comma-separated: rgb,depth,opacity")
    p.add_argument("--background", help="r,g,b in [0,1]")
    p.add_argument("--acc-thresh", type=float, help="mask depth where opacity is below this (e.g. 0.3)")
    p.add_argument("--frames", type=int, default=60, help="frames of the orbit")
    p.add_argument("--max-frames", type=int)
    p.add_argument("--scale", type=float, default=1.0, help="resolution scale (intrinsics scaled exactly)")
    p.add_argument("--fps", type=int, default=15)
    p.add_argument("--chunk", type=int, default=8192, help="rays per forward pass (memory)")
    p.add_argument("--quiet", action="store_true")
    p.set_defaults(func=_render)

    p = subparsers.add_parser("eval", help="PSNR/SSIM of a checkpoint on a split, as JSON")
    p.add_argument("checkpoint")
    p.add_argument("--data", help="dataset (default: the one the checkpoint was trained on)")
    p.add_argument("--split", choices=["val", "test", "train"], default="val")
    p.add_argument("--chunk", type=int, default=8192)
    p.set_defaults(func=_eval)

    p = subparsers.add_parser("demo", help="the whole NeRF job on a generated scene (no download)")
    p.add_argument("--out", default="demo_out")
    p.add_argument("--minutes", type=float, default=3.0)
    p.add_argument("--steps", type=int)
    p.add_argument("--size", type=int, default=64, help="image size of the generated scene")
    p.add_argument("--model", help="fast (default where available), small, vanilla, hierarchical")
    p.add_argument("--frames", type=int, default=36)
    p.add_argument("--quiet", action="store_true")
    p.set_defaults(func=_demo)
