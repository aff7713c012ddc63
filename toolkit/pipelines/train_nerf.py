"""Train a radiance-field model on a :class:`~toolkit.data.SceneDataset`, with curves and checkpoints.

Every step draws ``batch_rays`` rays at random over all pixels of all training images (or, with a
``batch_samples`` target, the rays that make that many field evaluations: :func:`next_batch`), renders them
and takes an Adam step on the sum of the model's :meth:`~toolkit.models.Model.loss_dict` (the colour
MSE, plus the coarse pass's MSE or a regulariser where the model has one). The learning rate decays
exponentially from ``lr`` to ``lr_final`` over the run's budget: the fraction of the step budget or
of the time budget spent, whichever is larger, so a time-budgeted run also ends at ``lr_final``.

Written to ``out_dir``:

* ``metrics.csv``: ``step,seconds,loss,train_psnr,val_psnr,lr,rays`` (``seconds``: wall-clock seconds
  spent training since the run began, validation and I/O excluded; ``val_psnr`` empty except on
  validation steps; ``lr`` the step's base learning rate; ``rays`` the step's batch);
* ``checkpoint.pt`` every ``checkpoint_every`` steps and every ``checkpoint_minutes`` of wall
  clock, whichever comes first (atomic; ``weights_only`` loadable; model
  config, optimizer state, step, seconds, metric history and RNG states): ``resume=True`` continues
  exactly from it;
* ``val/step_XXXXXX.png`` (prediction, ground truth, depth on ``[near, far]`` and opacity of the
  first val view) at each validation; ``psnr.png``: PSNR against steps and seconds, and the
  training loss and colour MSE (log scale) against steps.

A validation that finds the scene box empty (its first view nowhere 0.01 opaque, from step 50 on)
prints a warning once and keeps it in :attr:`TrainResult.warnings` (:func:`empty_box_warning`).

Under ``torchrun`` (a process group of several ranks, :mod:`toolkit.distributed`) every rank trains
on its own ``batch_rays`` rays from its own generator, the gradients are averaged over the ranks
before each step, and rank 0 alone writes the files above (``metrics.csv`` reports the mean loss
over the ranks' batches). ``docs/distributed.md`` describes what resuming by another world size keeps.
"""

from __future__ import annotations

import csv
import signal
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Optional

import torch

from .. import distributed as dist
from .._atomic import atomic_path
from .._checks import value_checks
from ..checkpoints import load_checkpoint, save_checkpoint
from ..data import PixelRaySampler, SceneDataset
from ..errors import ToolkitError
from ..metrics import mse_to_psnr, psnr
from ..models import build_model, model_config, stored_config
from ..schedule import MIN_BATCH_SHARE, budget_fraction, lr_at, next_batch, set_lr, smallest_batch
from ..plots import colorize, image_grid, plot_curves
from .camera_refine import (_add_camera_group, aligned_val_cameras, camera_checkpoint, camera_lr, correction_from_checkpoint,
                            log_corrections, make_camera_correction, refined_scene)
from .run_folder import guarded

__all__ = ["train_nerf", "TrainResult", "empty_box_warning", "validate", "budget_fraction", "lr_at", "next_batch",
           "smallest_batch", "METRICS_COLUMNS"]

METRICS_COLUMNS = ("step", "seconds", "loss", "train_psnr", "val_psnr", "lr", "rays")
# a validation from this step on whose first view is less opaque than EMPTY_BOX_OPACITY at every
# pixel says the scene box has gone empty (empty_box_warning)
EMPTY_BOX_MIN_STEP = 50
EMPTY_BOX_OPACITY = 0.01


@dataclass
class TrainResult:
    """What a run produced: the model, the last step, training seconds, metric rows, the last val PSNR
    and the warnings its validations gave (:func:`empty_box_warning`).


    Example:
        >>> r = TrainResult(model=torch.nn.Linear(1, 1), step=3, seconds=0.5)
        >>> r.step, r.history, r.interrupted
        (3, [], False)
    """

    model: torch.nn.Module
    step: int
    seconds: float
    history: list = field(default_factory=list)
    val_psnr: Optional[float] = None
    out_dir: Optional[Path] = None
    interrupted: bool = False
    warnings: list = field(default_factory=list)


def empty_box_warning(step: int, opacity: torch.Tensor, has_background_field: bool) -> Optional[str]:
    """The warning a validation gives when the scene box renders empty, else ``None``.

    ``opacity`` is the first val view's rendered opacity. From step :data:`EMPTY_BOX_MIN_STEP` on, an
    opacity below :data:`EMPTY_BOX_OPACITY` at every pixel means the box holds nothing any ray sees and
    the renders show the background alone: either the scene has nothing in the box, or the model's
    density has died out (an MLP beside a capture's room: docs/capture.md).

    Example:
        >>> empty_box_warning(100, torch.zeros(4, 4, 1), True)[:40]
        'step 100: the scene box renders empty (t'
        >>> empty_box_warning(100, torch.full((4, 4, 1), 0.5), True) is None, empty_box_warning(10, torch.zeros(1), True)
        (True, None)
    """
    if step < EMPTY_BOX_MIN_STEP or float(opacity.max()) >= EMPTY_BOX_OPACITY:
        return None
    painted = "the background field paints every pixel" if has_background_field else "the renders are the background colour alone"
    return (f"step {step}: the scene box renders empty (the first val view's opacity is below {EMPTY_BOX_OPACITY:g} at "
            f"every pixel): {painted}. Either nothing lies in the box, or the model's density has died out: on a "
            f"real capture the MLP presets lose their box to the room this way (docs/capture.md); the fast model keeps it.")


def validate(model, dataset: SceneDataset, views, background=None, chunk: int = 8192, cameras=None,
             extras: Optional[dict] = None) -> tuple[float, list, list]:
    """Render the given val views; returns ``(mean PSNR, per-image PSNRs, rendered images)``.

    ``cameras``: the val cameras to render from (default the dataset's; a pose-refined run passes
    them moved into its refined frame). Given a dict ``extras``, the first view's ``depth`` and
    ``opacity`` ``(H, W, 1)`` are rendered in the same pass as its colour and stored in it.


    Example:
        >>> from toolkit.cameras import Cameras, orbit_poses
        >>> from toolkit.data import Split
        >>> cams = Cameras.from_focal(5.0, orbit_poses(2, 4.0), 4, 4)
        >>> ds = SceneDataset(train=Split(cams, torch.zeros(2, 4, 4, 3)), val=Split(cams, torch.zeros(2, 4, 4, 3)))
        >>> model = build_model({"model": "vanilla", "width": 8, "depth": 2, "skips": [], "num_samples": 4})
        >>> mean, per_image, renders = validate(model, ds, [0, 1])
        >>> len(per_image), renders[0].shape
        (2, torch.Size([4, 4, 3]))
    """
    val = dataset.split("val")
    if val.images is None:
        raise ToolkitError("the val split has no images")
    psnrs, renders = [], []
    cameras = val.cameras if cameras is None else cameras
    for n, i in enumerate(views):
        outputs = ("rgb", "depth", "opacity") if extras is not None and n == 0 else ("rgb",)
        out = model.render_image(cameras, i, dataset.near, dataset.far, outputs, chunk, background)
        if len(outputs) > 1:
            extras.update(depth=out["depth"], opacity=out["opacity"])
        renders.append(out["rgb"])
        psnrs.append(psnr(out["rgb"], val.images[i]))
    return float(sum(psnrs) / len(psnrs)), psnrs, renders


def _raise_interrupt(signum, frame):
    raise KeyboardInterrupt


def _csv_row(row: dict) -> dict:
    return {k: ("" if row.get(k) is None else row[k]) for k in METRICS_COLUMNS}


def _write_metrics(path: Path, rows: list) -> None:
    with atomic_path(path) as tmp, open(tmp, "w", newline="") as fh:
        w = csv.DictWriter(fh, fieldnames=METRICS_COLUMNS)
        w.writeheader()
        w.writerows(_csv_row(r) for r in rows)


def _append_metrics(path: Path, row: dict) -> None:
    with open(path, "a", newline="") as fh:
        csv.DictWriter(fh, fieldnames=METRICS_COLUMNS).writerow(_csv_row(row))


@guarded  # the run folder: --resume / --overwrite, a lock, a failed run undone
def train_nerf(
    dataset: SceneDataset,
    config: dict,
    out_dir,
    steps: Optional[int] = 5000,
    minutes: Optional[float] = None,
    val_every: int = 250,
    val_views: Optional[int] = None,
    checkpoint_every: Optional[int] = None,
    checkpoint_minutes: Optional[float] = 5.0,
    log_every: int = 10,
    resume: bool = False,
    seed: int = 0,
    progress: bool = True,
    device: Optional[str] = None,
    data_path: Optional[str] = None,
    lr_decay_steps: Optional[int] = None,
    overwrite: bool = False,
    lr_decay_minutes: Optional[float] = None,
    refine_poses: bool = False,
    refine_focal: bool = False,
    pose_settings: Optional[dict] = None,
) -> TrainResult:
    """Train ``config``'s model on ``dataset``; stop after ``steps`` or ``minutes``, whichever first.

    Args:
        dataset: the scene (needs a train split; val images for validation).
        config: a model config (``{"model": name, **settings}``; missing settings take the preset's
            defaults, :func:`toolkit.models.model_config`); ``batch_rays``, ``lr`` and ``lr_final``
            are read from it, and ``batch_samples`` where the preset has it: a step's target of
            field evaluations, which sizes each step's batch (:func:`next_batch`, ``batch_rays`` at
            most; the reference path, ``occupancy: false``, keeps ``batch_rays``). The dataset's
            scene box (``dataset.aabb``) and background fill the model's settings it knows (``aabb``, ``background_model``, ``background``; see
            :meth:`~toolkit.data.SceneDataset.scene_config`) when ``config`` does not set them.
        out_dir: where metrics, renders and the checkpoint go.
        steps, minutes: the budget (either may be ``None``, not both).
        val_every: validate (and log a ``val_psnr``) every so many steps.
        val_views: how many val images to render each time (default: all).
        checkpoint_every: checkpoint interval in steps (default ``val_every``).
        checkpoint_minutes: also checkpoint when this much wall clock has passed since the last
            one (``None``: steps only), so a slow run killed without warning loses little.
        resume: continue from ``out_dir/checkpoint.pt`` (its config must match ``config``'s model).
        overwrite: replace the run ``out_dir`` holds (else a folder with a run needs ``resume``; see
            :mod:`toolkit.pipelines.run_folder`).
        data_path: recorded in the checkpoint so ``toolkit render --poses test`` finds the poses.
        lr_decay_steps: steps over which the lr decays to ``lr_final`` (default: the budget,
            ``steps`` and/or ``minutes``, whichever ends first).
        lr_decay_minutes: or the training minutes over which it decays (a run stopped and resumed
            at marks of a longer budget keeps the one schedule of that budget).
        refine_poses, refine_focal: learn a per-frame pose correction (and a shared focal scale)
            with the field (:mod:`toolkit.camera_opt`); ``pose_settings`` overrides
            :data:`~toolkit.camera_opt.POSE_DEFAULTS`. The checkpoint then holds the correction and
            the refined cameras, validation renders the val cameras moved into the refined frame
            (Umeyama on the camera centres), and ``out_dir/cameras.csv`` lists each frame's
            correction at each validation.

    Example:
        >>> import tempfile, os
        >>> from toolkit.cameras import Cameras, orbit_poses
        >>> from toolkit.data import Split
        >>> cams = Cameras.from_focal(5.0, orbit_poses(3, 4.0), 4, 4)
        >>> ds = SceneDataset(train=Split(cams, torch.rand(3, 4, 4, 3)), val=Split(cams[:1], torch.rand(1, 4, 4, 3)))
        >>> cfg = {"model": "vanilla", "width": 8, "depth": 2, "skips": [], "num_samples": 4, "batch_rays": 16}
        >>> out = tempfile.mkdtemp()
        >>> r = train_nerf(ds, cfg, out, steps=2, val_every=2, progress=False)
        >>> r.step, sorted(os.listdir(out)), list(r.history[-1])
        (2, ['checkpoint.pt', 'metrics.csv', 'psnr.png', 'val'], ['step', 'seconds', 'loss', 'train_psnr', 'val_psnr', 'lr', 'rays'])
    """
    if steps is None and minutes is None:
        raise ValueError("give steps or minutes (or both)")
    if steps is not None and steps < 0:
        raise ValueError(f"steps must be >= 0, got {steps}")
    if val_every < 1 or log_every < 1:
        raise ValueError("val_every and log_every must be >= 1")
    if checkpoint_minutes is not None and not checkpoint_minutes > 0:
        raise ValueError(f"checkpoint_minutes must be positive, got {checkpoint_minutes}")
    checkpoint_every = checkpoint_every or val_every
    device = dist.local_device(device)
    out_dir = Path(out_dir)
    if dist.is_main():
        out_dir.mkdir(parents=True, exist_ok=True)
    ckpt_path, metrics_path = out_dir / "checkpoint.pt", out_dir / "metrics.csv"

    cfg = model_config(config["model"], **{k: v for k, v in config.items() if k != "model"})
    # scene facts the dataset knows travel into the model's config, unless the config sets them
    for key, value in dataset.scene_config().items():
        if key in cfg and key not in config:
            cfg[key] = value
    if cfg.get("background") is None and dataset.background is not None:
        cfg["background"] = list(dataset.background)
    background = None if cfg.get("background") is None else torch.tensor(cfg["background"], dtype=torch.float32, device=device)

    torch.manual_seed(seed)
    model = build_model(cfg).to(device)
    lr0 = float(cfg["lr"])
    optimizer = model.make_optimizer(lr0)
    generator = torch.Generator().manual_seed(dist.rank_seed(seed))
    start_step, seconds, history = 0, 0.0, []
    train = dataset.split("train")
    correction, pose_cfg = None, None
    if refine_poses or refine_focal:
        correction, pose_cfg = make_camera_correction(train.cameras, dataset, refine_focal, pose_settings)
        correction = correction.to(device)
        _add_camera_group(optimizer, correction, pose_cfg, lr0)

    # rank 0 reads the checkpoint and hands it to the others (the run folder need not be shared)
    ckpt = dist.broadcast_object(load_checkpoint(ckpt_path) if resume and dist.is_main() and ckpt_path.exists() else None)
    if ckpt is not None:
        if ckpt.get("config", {}).get("model") != cfg["model"]:
            raise ToolkitError(f"{ckpt_path} is from a {ckpt.get('config', {}).get('model')!r} model, not {cfg['model']!r}")
        cfg = stored_config(ckpt["config"], ckpt.get("model"))
        model = build_model(cfg).to(device)
        try:
            model.load_state_dict(ckpt["model"])
        except RuntimeError as e:
            raise ToolkitError(f"{ckpt_path} does not match its model config: {str(e).splitlines()[0]}") from None
        optimizer = model.make_optimizer(lr0)
        if (ckpt.get("camera") is not None) != (correction is not None):
            raise ToolkitError(f"{ckpt_path} was trained {'with' if ckpt.get('camera') else 'without'} pose refinement; resume it the same way")
        if correction is not None:  # rebuilt as the run built it (its translation unit and pivots)
            correction = correction_from_checkpoint(ckpt).to(device)
            pose_cfg = dict(ckpt["camera"].get("pose_settings") or pose_cfg, **(pose_settings or {}))
            _add_camera_group(optimizer, correction, pose_cfg, lr0)
        optimizer.load_state_dict(ckpt["optimizer"])
        start_step, seconds, history = int(ckpt["step"]), float(ckpt["seconds"]), list(ckpt["history"])
        # one ray stream per rank; a single-process run's checkpoint holds its one stream as generator_state
        states = ckpt.get("generator_states") or ([ckpt["generator_state"]] if ckpt.get("world_size", 1) == 1 else [])
        if len(states) == dist.world_size():
            generator.set_state(states[dist.rank()])
        else:  # written by another number of ranks: fresh per-rank streams, the same for the same world size
            generator.manual_seed(dist.rank_seed(seed, step=start_step))
        torch.set_rng_state(ckpt["torch_rng_state"])
    elif resume:
        raise ToolkitError(f"nothing to resume: {ckpt_path} does not exist")
    dist.broadcast_module(model)  # every rank starts from rank 0's weights and buffers
    trained = list(model.parameters())
    if correction is not None:  # the cameras are shared by the ranks too
        dist.broadcast_module(correction)
        trained += list(correction.parameters())
    reduce_grads = dist.GradientAllReduce(trained)
    if dist.is_main():
        _write_metrics(metrics_path, history)

    if train.images is None:
        raise ToolkitError("the train split has no images")
    sampler = PixelRaySampler(train.images.to(device), train.cameras.to(device), dataset.near, dataset.far, generator)
    has_val = dataset.val is not None and dataset.val.images is not None and len(dataset.val) > 0
    views = list(range(len(dataset.val))) if has_val else []
    if has_val and val_views is not None:
        views = views[: max(1, val_views)]
    schedule_steps, schedule_minutes = (lr_decay_steps, None) if lr_decay_steps else (steps, minutes)
    if lr_decay_minutes:
        schedule_steps, schedule_minutes = lr_decay_steps, lr_decay_minutes
    batch_cap = int(cfg["batch_rays"])
    batch_samples = int(cfg.get("batch_samples") or 0)
    if batch_samples < 0:
        raise ToolkitError(f"batch_samples must be >= 0 (0: a fixed batch_rays), got {batch_samples}")
    if not cfg.get("occupancy", True):  # the reference path (no sample filter) keeps the seeds' fixed batch
        batch_samples = 0
    # a batch_samples target starts at its smallest batch (nothing is known of a ray's cost yet)
    batch = batch_cap if not batch_samples else int(ckpt.get("batch_rays_now", 0) if ckpt else 0) or \
        smallest_batch(batch_cap)
    scene = {
        "near": dataset.near, "far": dataset.far, "height": train.cameras.height, "width": train.cameras.width,
        "K": train.cameras.K[0].cpu(), "train_c2ws": train.cameras.c2w.cpu(), "data": data_path or dataset.source,
        "background": cfg.get("background"),
        "aabb": list(cfg["aabb"]) if cfg.get("aabb") is not None else (list(dataset.aabb) if dataset.aabb is not None else None),
    }

    last_checkpoint = time.monotonic()

    def checkpoint(step: int, gather: bool = True) -> None:
        # every rank's ray generator, so the same number of ranks continues bit-identically; not after
        # an interrupt, where the ranks may stand at different points (a collective could hang)
        nonlocal last_checkpoint
        last_checkpoint = time.monotonic()
        states = dist.gather_objects(generator.get_state()) if gather or dist.world_size() == 1 else None
        if not dist.is_main():
            return
        payload = {
            "config": cfg, "model": model.state_dict(), "optimizer": optimizer.state_dict(), "step": step,
            "seconds": seconds, "history": history, "scene": scene, "generator_state": generator.get_state(),
            "torch_rng_state": torch.get_rng_state(), "world_size": dist.world_size(), "batch_rays_now": batch,
            **({"generator_states": states} if states else {}),
        }
        if correction is not None:
            payload["camera"] = camera_checkpoint(correction, pose_cfg, train.cameras)
            scene.update(refined_scene(payload["camera"]))
        save_checkpoint(ckpt_path, payload)

    from tqdm import tqdm

    bar = tqdm(total=steps, initial=start_step, disable=not progress or not dist.is_main(), unit="step", dynamic_ncols=True,
               desc=f"train {cfg['model']}")
    step, last_val, interrupted = start_step, None, False
    warnings: list = []
    completed = start_step  # the last step whose update was applied (what an interrupt checkpoints)
    model.train()
    # SIGTERM (a stopped job) is turned into KeyboardInterrupt so the last state is saved
    try:
        previous = signal.signal(signal.SIGTERM, _raise_interrupt)
    except ValueError:  # not the main thread: leave signals alone
        previous = None
    try:
        while (steps is None or step < steps) and (minutes is None or seconds < minutes * 60):
            t0 = time.perf_counter()
            step += 1
            lr = lr_at(cfg, budget_fraction(step, seconds, schedule_steps, schedule_minutes))
            set_lr(optimizer, lr)
            if correction is not None:
                camera_lr(optimizer, pose_cfg, step, budget_fraction(step, seconds, schedule_steps, schedule_minutes))
            model.before_step(step, optimizer)
            with value_checks(False):  # the sampler's images and cameras were checked when it was built
                rays, target = sampler.sample(batch)
                if correction is not None:  # the same pixels through the corrected cameras
                    rays = correction.correct_rays(rays, sampler.cameras)
            out = model(rays, outputs=("rgb",), background=background, generator=generator)
            losses = model.loss_dict(out, target)
            mse = losses["rgb"]
            loss = sum(losses.values())
            if correction is not None and pose_cfg["weight"] > 0:
                loss = loss + pose_cfg["weight"] * correction.regularizer()
            optimizer.zero_grad(set_to_none=True)
            loss.backward()
            reduce_grads()  # the mean gradient over the ranks (no-op in one process)
            optimizer.step()
            if correction is not None and pose_cfg.get("zero_mean"):
                correction.remove_common_motion_()
            completed = step
            rays_drawn = batch
            if batch_samples:
                batch = next_batch(batch_samples, batch, model.samples_evaluated(), batch_cap)
            seconds += time.perf_counter() - t0
            due = checkpoint_minutes is not None and time.monotonic() - last_checkpoint >= 60.0 * checkpoint_minutes
            if dist.is_distributed():  # rank 0's clock decides the budget, the schedule, timed checkpoints, the batch
                seconds, due, batch = dist.broadcast_floats(seconds, float(due), float(batch))
                batch = int(batch)
            last = step == steps or (minutes is not None and seconds >= minutes * 60)
            is_val = has_val and (step % val_every == 0 or last)  # the final step is always validated
            if step % log_every == 0 or is_val or step == 1:
                loss_value, mse_value = dist.all_mean(loss.item(), mse.item())
            if (step % log_every == 0 or is_val or step == 1) and dist.is_main():
                row = {"step": step, "seconds": round(seconds, 3), "loss": loss_value, "train_psnr": round(mse_to_psnr(mse_value), 3),
                       "val_psnr": None, "lr": float(f"{lr:.6g}"), "rays": rays_drawn}
                if is_val:
                    val_cams = None if correction is None else aligned_val_cameras(correction, train.cameras, dataset)
                    extras: dict = {}
                    last_val, _, renders = validate(model, dataset, views, background, cameras=val_cams, extras=extras)
                    if correction is not None:
                        log_corrections(out_dir / "cameras.csv", correction, step, seconds, dataset)
                    row["val_psnr"] = round(last_val, 3)
                    warning = empty_box_warning(step, extras["opacity"], getattr(model, "background_field", None) is not None)
                    if warning and not warnings:  # said once, when it is first seen (a run can then be stopped)
                        warnings.append(warning)
                        tqdm.write(f"warning: {warning}", file=sys.stderr)
                    (out_dir / "val").mkdir(exist_ok=True)
                    image_grid(out_dir / "val" / f"step_{step:06d}.png",
                               [renders[0], dataset.val.images[views[0]],
                                colorize(extras["depth"][..., 0], dataset.near, dataset.far, mask=extras["opacity"][..., 0] > 0.3),
                                extras["opacity"].expand(-1, -1, 3)],
                               [f"step {step}: {psnr(renders[0], dataset.val.images[views[0]]):.2f} dB", "ground truth",
                                f"depth ({dataset.near:g} to {dataset.far:g}; opacity > 0.3)", "opacity"])
                    model.train()
                history.append(row)
                _append_metrics(metrics_path, row)
                info = {"psnr": row["train_psnr"], "val": None if last_val is None else round(last_val, 2)}
                if minutes is not None:  # the time budget's ETA (tqdm's own ETA covers the step budget)
                    info["time_left"] = f"{max(0.0, minutes * 60 - seconds) / 60:.1f}min"
                bar.set_postfix(info)
            if step % checkpoint_every == 0 or due:
                checkpoint(step)
            bar.update(1)
    except KeyboardInterrupt:
        interrupted = True
        step = completed  # stopped inside a step: its update was not applied
    finally:
        bar.close()
        if previous is not None:
            signal.signal(signal.SIGTERM, previous)
    checkpoint(step, gather=not interrupted)
    if history and dist.is_main():
        curves = [dict(r, rgb_mse=10.0 ** (-float(r["train_psnr"]) / 10.0)) for r in history]
        plot_curves(out_dir / "psnr.png", curves, ["train_psnr", "val_psnr"], title=f"{cfg['model']} NeRF",
                    loss_series=["loss", "rgb_mse"])
    return TrainResult(model, step, seconds, history, last_val, out_dir, interrupted, warnings)
