"""The pipeline subcommands of ``toolkit``: ``fit-image``, ``train``, ``render``, ``eval``, ``demo``."""

from __future__ import annotations

import argparse
import json
import sys
import textwrap
from pathlib import Path

from ..arguments import (check_output_dir, float_at_most, int_at_least, nonnegative_float, nonnegative_int,
                         positive_float, positive_int, positive_ints, seed_int, unit_float, unit_interval_floats)
from .. import settings
from ..errors import ToolkitError
from ..viewer.commands import add_server_flags
from ..settings import POSITIVE_SETTINGS, SETTING_RANGES  # noqa: F401  (importable from here, as before)

__all__ = ["register", "validate_config", "SETTING_RANGES", "POSITIVE_SETTINGS"]


# ---------------------------------------------------------------- fit-image
# defaults per encoding: CS180's for the sinusoidal MLP; for the grid a small decoder, a larger lr
# and large batches, chosen by benchmarks/image_psnr_vs_time.py (its results: docs/performance.md)
FIT_DEFAULTS = {
    "sinusoidal": {"steps": 2000, "width": 256, "layers": 4, "lr": 1e-2, "batch": 10000},
    "grid": {"steps": 300, "width": 32, "layers": 2, "lr": 3e-2, "batch": 65536},
}


def _fit_image(args) -> int:
    from .fit_image import default_image, fit_image, load_image

    check_output_dir(args.out, [args.image])
    grid = _sweep_grid(args.sweep) if args.sweep else None
    for k, v in FIT_DEFAULTS[args.encoding].items():
        if getattr(args, k) is None:
            setattr(args, k, v)
    image = load_image(args.image) if args.image else default_image()
    if grid:
        return _sweep(args, image, grid)
    res = fit_image(image, args.out, steps=args.steps, width=args.width, num_layers=args.layers, num_frequencies=args.L,
                    lr=args.lr, batch=args.batch, log_every=args.log_every, snapshots=args.snapshots,
                    encoding=args.encoding, seed=args.seed, progress=not args.quiet)
    print(f"PSNR {res.psnr:.2f} dB after {res.history[-1]['step']} steps, {res.seconds:.1f} s of training; wrote {args.out}/"
          "{metrics.csv,psnr.png,final.png,progress.png}")
    return 0


SWEEP_TYPES = {"width": positive_int, "L": nonnegative_int, "layers": int_at_least(2), "lr": positive_float, "batch": positive_int}


def _sweep_grid(items) -> dict:
    """``NAME=V1,V2`` sweep items as ``{name: [values]}``, each value checked like its flag."""
    grid = {}
    for item in items:
        if "=" not in item:
            raise ToolkitError(f"--sweep takes NAME=V1,V2 items (width, L, layers, lr, batch), got {item!r}")
        k, v = item.split("=", 1)
        if k not in SWEEP_TYPES:
            raise ToolkitError(f"cannot sweep {k!r}; choose from width, L, layers, lr, batch")
        try:
            grid[k] = [SWEEP_TYPES[k](x) for x in v.split(",")]
        except argparse.ArgumentTypeError as e:
            raise ToolkitError(f"--sweep {k}: {e}") from None
    return grid


def _sweep(args, image, grid) -> int:
    import csv
    import itertools

    from .._atomic import atomic_open
    from ..plots import image_grid
    from .fit_image import fit_image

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
    with atomic_open(out / "sweep.csv", "w", newline="") as fh:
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
    """``KEY=VALUE`` model settings; values are JSON (``aabb=[-1,-1,-1,1,1,1]``, ``resolution=160``) or plain strings.

    Every ``--set`` list applies; a setting given twice must have one value, and the model is
    chosen with ``--model`` only.

    Example:
        >>> _settings(["width=16", "aabb=[-1,-1,-1,1,1,1]", "width=16"])
        {'width': 16, 'aabb': [-1, -1, -1, 1, 1, 1]}
        >>> _settings(["width=16", "width=32"])
        Traceback (most recent call last):
        ...
        toolkit.errors.ToolkitError: --set width is given twice, as 16 and as 32; give it once
    """
    out = {}
    for item in items:
        if "=" not in item or not item.split("=", 1)[0]:
            raise ToolkitError(f"--set takes KEY=VALUE items, got {item!r}")
        k, v = item.split("=", 1)
        if k == "model":
            raise ToolkitError(f"--set model={v} is not a setting: choose the model with --model {v}")
        try:
            value = json.loads(v)
        except json.JSONDecodeError:
            value = v
        if k in out and json.dumps(out[k]) != json.dumps(value):
            raise ToolkitError(f"--set {k} is given twice, as {json.dumps(out[k])} and as {json.dumps(value)}; give it once")
        out[k] = value
    return out


def _overrides(args) -> dict:
    """The settings of ``train``'s flags (``--width``, ``--lr``, ...) and ``--set``; one given both ways must agree.

    Example:
        >>> from toolkit.cli import build_parser
        >>> args = build_parser().parse_args(["train", "d.npz", "--out", "o", "--width", "16", "--set", "depth=2", "--set", "lr=1e-3"])
        >>> _overrides(args)
        {'width': 16, 'depth': 2, 'lr': 0.001}
        >>> _overrides(build_parser().parse_args(["train", "d.npz", "--out", "o", "--width", "16", "--set", "width=32"]))
        Traceback (most recent call last):
        ...
        toolkit.errors.ToolkitError: --width 16 and --set width=32 disagree; give the setting once
    """
    overrides = {k: getattr(args, k) for k in TRAIN_FLAGS if getattr(args, k) is not None}
    for k, v in _settings(args.set or []).items():
        if k in overrides and overrides[k] != v:
            raise ToolkitError(f"--{k.replace('_', '-')} {overrides[k]:g} and --set {k}={json.dumps(v)} disagree; "
                               "give the setting once")
        overrides[k] = v
    return overrides


def validate_config(cfg: dict) -> dict:
    """Check a model config's values (from ``--set`` and the flags) before any work: each setting
    against its declaration (:func:`toolkit.settings.validate_config`), and the MLP presets, cheap to
    build, through their constructors' own checks too.

    Raises:
        ToolkitError: naming the setting, its value and what was expected.

    Example:
        >>> from toolkit.models import model_config
        >>> validate_config(model_config("vanilla", width=16))["width"]
        16
        >>> validate_config(model_config("vanilla", batch_rays=0))
        Traceback (most recent call last):
        ...
        toolkit.errors.ToolkitError: --set batch_rays must be an integer >= 1, got 0
    """
    from ..memory import big_tensors_on_meta
    from ..models import MODEL_PRESETS, build_model

    def build(c):  # the constructors' checks; their large tensors on the meta device, so a huge width costs nothing
        with big_tensors_on_meta():
            return build_model(c)

    return settings.validate_config(cfg, MODEL_PRESETS[cfg["model"]][0], build if cfg["model"] != "fast" else None)


def _train(args) -> int:
    from .. import distributed
    from ..data import load_dataset
    from ..models import model_config
    from .run_folder import check_resume_settings
    from .train_nerf import train_nerf

    check_output_dir(args.out, [args.data])
    if args.resume and args.overwrite:
        raise ToolkitError("--resume and --overwrite exclude each other: continue the run or replace it")
    if args.steps is None and args.minutes is None:
        args.steps = 5000
    overrides = _overrides(args)
    if args.no_view_dependence:  # the MLP presets' flag, or the fast model's view grid
        overrides.update({"view_sh_degree": 0} if args.model == "fast" else {"view_dependent": False})
    try:
        model_config(args.model, **overrides)  # unknown model or setting: one error line before any work
    except ValueError as e:
        raise ToolkitError(str(e)) from None
    overrides = settings.resolve_lr_pair(overrides, settings.preset_defaults(args.model))
    full = model_config(args.model, **overrides)
    validate_config(full)
    pose_settings = _pose_settings(args)
    cfg = {"model": args.model, **overrides}  # what the preset leaves open, the dataset may fill (its box)
    if args.resume:
        check_resume_settings(Path(args.out) / "checkpoint.pt", overrides)
    background = args.background
    dataset = load_dataset(args.data, background=background) if Path(args.data).is_dir() else load_dataset(args.data)
    if args.near is not None or args.far is not None:
        dataset.near = args.near if args.near is not None else dataset.near
        dataset.far = args.far if args.far is not None else dataset.far
        if not 0 <= dataset.near < dataset.far:
            raise ToolkitError(f"need 0 <= near < far, got {dataset.near}, {dataset.far}")
    callbacks = _viewer_callbacks(args)
    with distributed.session():  # under torchrun: one rank of a data-parallel run (docs/distributed.md)
        res = train_nerf(dataset, cfg, args.out, steps=args.steps, minutes=args.minutes, val_every=args.val_every,
                         val_views=args.val_views, checkpoint_every=args.checkpoint_every,
                         checkpoint_minutes=args.checkpoint_minutes, resume=args.resume, overwrite=args.overwrite,
                         seed=args.seed, progress=not args.quiet, data_path=str(Path(args.data).resolve()), log_every=args.log_every,
                         refine_poses=args.refine_poses, refine_focal=args.refine_focal, pose_settings=pose_settings,
                         callbacks=callbacks)
        if not distributed.is_main():
            return 130 if res.interrupted else 0
    val = "n/a" if res.val_psnr is None else f"{res.val_psnr:.2f} dB"
    print(f"{'interrupted at' if res.interrupted else 'stopped at'} step {res.step} after {res.seconds:.1f} s of training; "
          f"val PSNR {val}; wrote {args.out}/metrics.csv, psnr.png, val/, checkpoint.pt", flush=True)
    if callbacks and not res.interrupted:
        _linger(callbacks[0].viewer)
    return 130 if res.interrupted else 0


def _viewer_callbacks(args) -> list:
    """``--viewer``: the browser viewer as a training callback (rank 0 of a distributed run only)."""
    if not args.viewer:
        return []
    from .. import distributed

    if distributed.is_distributed():
        raise ToolkitError("--viewer watches a one-process run; leave it out under torchrun")
    from ..viewer.commands import require_viser
    from ..viewer.content import tag_corners_for
    from ..viewer.training import ViewerCallback, viewer_for_run

    require_viser()
    return [ViewerCallback(make_viewer=viewer_for_run(args.viewer_host, args.viewer_port, tag_corners_for(args.data)))]


def _linger(viewer) -> None:
    """After a --viewer run: keep showing the last weights until Ctrl-C."""
    if viewer is None:
        return
    from .train_nerf import sigterm_as_interrupt

    try:  # a Ctrl-C (or SIGTERM) right after the line is printed still lands inside
        with sigterm_as_interrupt():
            print(f"viewer: still at {viewer.url} with the final weights; Ctrl-C to stop", flush=True)
            viewer.serve_forever()
    except KeyboardInterrupt:
        pass
    finally:
        viewer.close()


POSE_FLAGS = {"pose_lr": "lr", "pose_lr_final": "lr_final", "pose_warmup_steps": "warmup_steps", "pose_weight": "weight",
              "pose_pivot": "pivot", "pose_zero_mean": "zero_mean"}


def _pose_help(key: str) -> str:
    """A ``--pose-*`` flag's help: the setting's doc and its default, as 1e-3, 100, 0 or on/off."""
    s = settings.POSE_SETTINGS[key]
    v = s.default
    said = ("on" if v else "off") if isinstance(v, bool) else (f"{v:.0e}".replace("e-0", "e-") if v else "0") \
        if isinstance(v, float) else str(v)
    return f"{s.doc} (default {said})"


def _pose_settings(args) -> dict:
    if not (args.refine_poses or args.refine_focal):
        given = [f for f in POSE_FLAGS if getattr(args, f) is not None]
        if given:
            raise ToolkitError(f"--{given[0].replace('_', '-')} needs --refine-poses (or --refine-focal)")
        return {}
    given = settings.resolve_lr_pair({k: getattr(args, f) for f, k in POSE_FLAGS.items() if getattr(args, f) is not None},
                                     settings.POSE_DEFAULTS)
    lr, final = given.get("lr", settings.POSE_DEFAULTS["lr"]), given.get("lr_final", settings.POSE_DEFAULTS["lr_final"])
    if final > lr:
        raise ToolkitError(f"--pose-lr-final {final:g} lies above --pose-lr {lr:g}: the camera lr decays from one to "
                           "the other; give --pose-lr-final <= --pose-lr")
    return given


# ---------------------------------------------------------------- render
MAX_SCALE = 16.0  # --scale: at most 16x the trained resolution (256x the pixels)


def _render(args) -> int:
    import torch

    from .. import distributed
    from ..cameras import Cameras
    from ..data import load_dataset
    from .render import model_from_checkpoint, render_path, scene_orbit

    check_output_dir(args.out, [args.checkpoint, args.data])
    outputs = [o.strip() for o in args.outputs.split(",") if o.strip()]
    bad = set(outputs) - {"rgb", "depth", "opacity"}
    if bad or not outputs:
        raise ToolkitError(f"--outputs takes rgb,depth,opacity, got {args.outputs!r}")
    model, ckpt = model_from_checkpoint(args.checkpoint)
    scene = ckpt["scene"]
    H, W = scene["height"], scene["width"]
    fov = None
    if args.path:
        from ..camera_path import load_path

        path = load_path(args.path)
        c2w, fov = (torch.as_tensor(a, dtype=torch.float32) for a in path.poses())
        args.fps = path.fps if args.fps is None else args.fps
    elif args.poses == "test":
        data = args.data or scene.get("data")
        if not data:
            raise ToolkitError("the checkpoint names no dataset; pass --data")
        ds = load_dataset(data)
        c2w = ds.split("test").cameras.c2w
        if "refined_c2ws" in scene:  # a pose-refined model: the given test poses moved into its frame
            from ..camera_opt import align_cameras, refined_frame_alignment

            c2w = align_cameras(c2w.double(), *refined_frame_alignment(scene["train_c2ws"], scene["refined_c2ws"])).float()
    else:  # the orbit about the cameras the model was trained with (the refined ones where refined)
        c2w = scene_orbit(scene.get("refined_c2ws", scene["train_c2ws"]), args.frames)
    if args.max_frames:
        c2w, fov = c2w[: args.max_frames], None if fov is None else fov[: args.max_frames]
    cams = _path_cameras(c2w, fov, H, W) if fov is not None else \
        Cameras.from_K(scene["refined_K"][0] if "refined_K" in scene else scene["K"], c2w, H, W)
    if args.scale != 1.0:
        cams = cams.resize(max(1, round(H * args.scale)), max(1, round(W * args.scale)))
    bg = args.background if args.background else scene.get("background")
    background = None if bg is None else torch.tensor(bg, dtype=torch.float32)
    with distributed.session("cpu"):  # under torchrun the ranks share the frames
        written = render_path(model, cams, scene["near"], scene["far"], args.out, outputs, background, args.acc_thresh,
                              chunk=args.chunk, progress=not args.quiet, fps=args.fps or 15)
    for k, paths in written.items():
        print(f"{k}: {len(cams)} frames in {Path(args.out) / k}/, video {paths[-1] if paths[-1].suffix == '.mp4' else paths[-1]}")
    return 0


def _path_cameras(c2w, fov, height: int, width: int):
    """Cameras of a camera path: each frame's vertical field of view at the trained image size (square pixels, centred)."""
    import torch

    from ..cameras import Cameras
    from ..viewer.frames import camera_K

    K = torch.stack([torch.as_tensor(camera_K(float(f), height, width), dtype=torch.float32) for f in fov])
    return Cameras.from_K(K, c2w, height, width)


# ---------------------------------------------------------------- eval
def _eval(args) -> int:
    from .. import distributed
    from .evaluate import evaluate_checkpoint

    data = args.data
    if data is None:
        from ..checkpoints import load_checkpoint

        scene = load_checkpoint(args.checkpoint).get("scene")
        data = scene.get("data") if isinstance(scene, dict) else None
        if not data:
            raise ToolkitError("the checkpoint names no dataset; pass --data")
    if args.align_steps and not args.align_poses:
        raise ToolkitError("--align-steps needs --align-poses")
    with distributed.session("cpu"):  # under torchrun the ranks share the views
        result = evaluate_checkpoint(args.checkpoint, data, args.split, chunk=args.chunk, notes=sys.stderr,
                                     align_poses=args.align_poses, align_steps=args.align_steps or 0)
    if result is not None:  # rank 0 (or the only process); strict JSON: no NaN or Infinity
        print(json.dumps(result, allow_nan=False))
    return 0


# ---------------------------------------------------------------- demo
def _demo(args) -> int:
    from ..models import MODEL_PRESETS
    from .demo import run_demo
    from .run_folder import existing_run

    out = check_output_dir(args.out)
    if args.model not in (None, "fast", "small") and args.model not in MODEL_PRESETS:
        raise ToolkitError(f"unknown model {args.model!r}; choose from {', '.join(sorted(set(MODEL_PRESETS) | {'fast', 'small'}))}")
    if existing_run(out / "train") and not args.overwrite:
        raise ToolkitError(f"--out {out} already holds a demo; replace it with --overwrite or give another --out")
    info = run_demo(args.out, minutes=args.minutes, steps=args.steps, size=args.size, model=args.model,
                    orbit_frames=args.frames, progress=not args.quiet, overwrite=args.overwrite)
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
    p.add_argument("--steps", type=positive_int, help="default 2000 (grid: 300)")
    p.add_argument("--width", type=positive_int, help="default 256 (grid: 32)")
    p.add_argument("--layers", type=int_at_least(2), help="linear layers including the output layer; default 4 (grid: 2)")
    p.add_argument("--L", type=nonnegative_int, default=10, help="positional-encoding frequencies")
    p.add_argument("--lr", type=positive_float, help="default 1e-2 (grid: 3e-2)")
    p.add_argument("--batch", type=positive_int, help="random pixels a step; default 10000 (grid: 65536)")
    p.add_argument("--encoding", choices=["sinusoidal", "grid"], default="sinusoidal")
    p.add_argument("--log-every", type=positive_int, default=25)
    p.add_argument("--snapshots", type=positive_ints(), default=[1, 100, 500, 2000], help="steps whose reconstruction is saved")
    p.add_argument("--sweep", nargs="+", metavar="NAME=V1,V2", help="train a grid, e.g. width=128,256 L=4,10")
    p.add_argument("--seed", type=seed_int, default=0)
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.set_defaults(func=_fit_image)

    p = subparsers.add_parser("train", help="train a NeRF on a dataset", formatter_class=argparse.RawDescriptionHelpFormatter,
                              description=textwrap.fill("Train a NeRF on a CS180 .npz or a Blender folder. Stops after "
                                                        "--steps or --minutes, whichever comes first; --resume continues "
                                                        "from DIR/checkpoint.pt.", 80),
                              epilog=settings.settings_help())
    p.add_argument("data", help="CS180-layout .npz or a folder with transforms_*.json")
    p.add_argument("--out", required=True)
    p.add_argument("--model", default="vanilla", help="vanilla (the CS180 network), hierarchical (coarse+fine) or fast; the MLP presets skip empty "
                   "space by default, --set occupancy=false is the reference path")
    p.add_argument("--steps", type=nonnegative_int)
    p.add_argument("--minutes", type=positive_float)
    p.add_argument("--val-every", type=positive_int, default=250)
    p.add_argument("--val-views", type=positive_int, help="val images rendered at each validation (default all)")
    p.add_argument("--checkpoint-every", type=positive_int, help="default: --val-every")
    p.add_argument("--checkpoint-minutes", type=positive_float, default=5.0,
                   help="also checkpoint after this many minutes of wall clock since the last one (default 5)")
    p.add_argument("--resume", action="store_true", help="continue the run in --out from its checkpoint.pt")
    p.add_argument("--overwrite", action="store_true", help="replace the run --out holds (else it is refused)")
    p.add_argument("--background", type=unit_interval_floats(3), help="r,g,b in [0,1] to composite RGBA images on (Blender folders)")
    p.add_argument("--near", type=nonnegative_float)
    p.add_argument("--far", type=positive_float)
    for k in TRAIN_FLAGS:
        p.add_argument("--" + k.replace("_", "-"), type=positive_float if k.startswith("lr") else positive_int, dest=k,
                       help=f"--set {k}: {settings.SETTINGS[k].doc}")
    p.add_argument("--set", nargs="+", action="extend", metavar="KEY=VALUE",
                   help="any setting listed below, e.g. --set resolution=160 aabb=[-1,-1,-1,1,1,1] (given again: added to)")
    p.add_argument("--log-every", type=positive_int, default=10, help="steps between metrics.csv rows")
    p.add_argument("--no-view-dependence", action="store_true",
                   help="diffuse colour: no direction input (MLP presets), no view grid (fast)")
    p.add_argument("--refine-poses", action="store_true", help="learn a per-frame pose correction with the field")
    p.add_argument("--refine-focal", action="store_true", help="learn a focal scale shared by all frames (with the poses)")
    p.add_argument("--pose-lr", type=positive_float, help=_pose_help("lr"))
    p.add_argument("--pose-lr-final", type=positive_float, help=_pose_help("lr_final"))
    p.add_argument("--pose-warmup-steps", type=nonnegative_int, help=_pose_help("warmup_steps"))
    p.add_argument("--pose-weight", type=nonnegative_float, help=_pose_help("weight"))
    p.add_argument("--pose-pivot", choices=list(settings.POSE_SETTINGS["pivot"].choices),
                   help="turn each camera about the point of its axis nearest the scene centre (default) or its own centre")
    p.add_argument("--pose-zero-mean", action=argparse.BooleanOptionalAction, default=None, help=_pose_help("zero_mean"))
    p.add_argument("--viewer", action="store_true", help="watch the run in the browser (prints the URL; after the run it "
                   "stays up with the final weights until Ctrl-C); needs the viewer extra")
    add_server_flags(p, "viewer-")
    p.add_argument("--seed", type=seed_int, default=0)
    p.add_argument("--quiet", action="store_true")
    p.set_defaults(func=_train)

    p = subparsers.add_parser("render", help="render a trained checkpoint along a camera path")
    p.add_argument("checkpoint")
    p.add_argument("--out", required=True)
    p.add_argument("--poses", choices=["test", "orbit"], default="orbit")
    p.add_argument("--path", help="a camera path JSON (the viewer's Save button writes one): render along it instead of --poses")
    p.add_argument("--data", help="dataset with c2ws_test (default: the one the checkpoint was trained on)")
    p.add_argument("--outputs", default="rgb", help="comma-separated: rgb,depth,opacity")
    p.add_argument("--background", type=unit_interval_floats(3), help="r,g,b in [0,1]")
    p.add_argument("--acc-thresh", type=unit_float, help="mask depth where opacity is below this (e.g. 0.3)")
    p.add_argument("--frames", type=positive_int, default=60, help="frames of the orbit")
    p.add_argument("--max-frames", type=positive_int)
    p.add_argument("--scale", type=float_at_most(MAX_SCALE), default=1.0,
                   help=f"resolution scale in (0, {MAX_SCALE}] (intrinsics scaled exactly)")
    p.add_argument("--fps", type=positive_int, help="default 15 (a --path: its own)")
    p.add_argument("--chunk", type=positive_int, default=8192, help="rays per forward pass (memory)")
    p.add_argument("--quiet", action="store_true")
    p.set_defaults(func=_render)

    p = subparsers.add_parser("eval", help="PSNR/SSIM of a checkpoint on a split, as JSON")
    p.add_argument("checkpoint")
    p.add_argument("--data", help="dataset (default: the one the checkpoint was trained on)")
    p.add_argument("--split", choices=["val", "test", "train"], default="val")
    p.add_argument("--chunk", type=positive_int, default=8192)
    p.add_argument("--align-poses", action="store_true",
                   help="move the evaluated cameras into the model's frame (Umeyama: given -> refined training cameras)")
    p.add_argument("--align-steps", type=nonnegative_int,
                   help="with --align-poses: also fit each view's pose to its image for N steps, model frozen")
    p.set_defaults(func=_eval)

    p = subparsers.add_parser("demo", help="the whole NeRF job on a generated scene (no download)")
    p.add_argument("--out", default="demo_out")
    p.add_argument("--minutes", type=positive_float, default=3.0)
    p.add_argument("--steps", type=positive_int)
    p.add_argument("--size", type=int_at_least(4), default=64, help="image size of the generated scene")
    p.add_argument("--model", help="fast (default where available), small, vanilla, hierarchical")
    p.add_argument("--frames", type=positive_int, default=36)
    p.add_argument("--overwrite", action="store_true", help="replace the demo --out already holds")
    p.add_argument("--quiet", action="store_true")
    p.set_defaults(func=_demo)
