"""Train a radiance-field model on a :class:`~toolkit.data.SceneDataset`: the training loop.

Every step draws ``batch_rays`` rays at random over all pixels of all training images (or, with a
``batch_samples`` target, the rays that make that many field evaluations:
:func:`toolkit.schedule.next_batch`), renders them and takes an Adam step on the sum of the model's
:meth:`~toolkit.models.Model.loss_dict` (the colour MSE, plus the coarse pass's MSE or a regulariser
where the model has one). The learning rate decays exponentially from ``lr`` to ``lr_final`` over the
run's budget: the fraction of the step budget or of the time budget spent, whichever is larger, so a
time-budgeted run also ends at ``lr_final`` (:mod:`toolkit.schedule`).

The loop (:func:`run_loop`, :func:`train_step`) is short because the rest lives in named parts:

* :mod:`toolkit.schedule`: budget fraction, learning rate, batch sizing;
* :mod:`~toolkit.pipelines.train_state`: the run's state, built fresh or resumed, and its checkpoint
  (``checkpoint.pt`` every ``checkpoint_every`` steps and every ``checkpoint_minutes``; atomic;
  ``weights_only`` loadable; ``resume=True`` continues exactly from it);
* :mod:`~toolkit.pipelines.train_log`: ``metrics.csv``, ``val/step_XXXXXX.png``, ``psnr.png``, the
  progress bar, the empty-box warning;
* :mod:`~toolkit.pipelines.callbacks`: optional parts (pose refinement,
  :class:`~toolkit.pipelines.camera_refine.PoseRefinement`; a viewer; your own) as
  :class:`~toolkit.pipelines.callbacks.TrainingCallback` objects;
* :mod:`~toolkit.pipelines.parallel`: what crosses ranks under ``torchrun`` (every rank trains on its
  own rays, gradients are averaged, rank 0 writes; ``docs/distributed.md``).
"""

from __future__ import annotations

import signal
import time
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path
from typing import Iterable, Optional

import torch

from .. import distributed as dist
from .._checks import value_checks
from ..data import SceneDataset
from ..schedule import MIN_BATCH_SHARE, budget_fraction, lr_at, next_batch, set_lr, smallest_batch
from .. import kernels
from .callbacks import Callbacks, TrainingCallback
from .camera_refine import PoseRefinement
from .parallel import Ranks
from .run_folder import guarded
from .train_log import METRICS_COLUMNS, TrainLog, empty_box_warning, metrics_row, validation_views, validate
from .train_state import TrainState, save_state, start_state

__all__ = ["train_nerf", "TrainOptions", "TrainResult", "run_loop", "train_step", "empty_box_warning", "validate",
           "budget_fraction", "lr_at", "next_batch", "smallest_batch", "MIN_BATCH_SHARE", "METRICS_COLUMNS"]


@dataclass
class TrainResult:
    """What a run produced: the model, the last step, training seconds, metric rows, the last val PSNR
    and the warnings its validations gave (:func:`~toolkit.pipelines.train_log.empty_box_warning`).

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


@dataclass
class TrainOptions:
    """How long a run trains and how often it reports.

    Attributes:
        steps, minutes: the budget (either may be ``None``, not both); the run stops at the first.
        val_every: validate (and log a ``val_psnr``) every so many steps; the last step always.
        val_views: how many val images to render each time (default: all).
        checkpoint_every: checkpoint interval in steps (default ``val_every``).
        checkpoint_minutes: also checkpoint when this much wall clock has passed since the last
            one (``None``: steps only), so a slow run killed without warning loses little.
        log_every: a ``metrics.csv`` row every so many steps (and at step 1 and every validation).
        progress: show a progress bar.
        lr_decay_steps, lr_decay_minutes: the budget the lr decays over (default: the run's own), so
            a run stopped and resumed at marks of a longer budget keeps the one schedule of that budget.

    Example:
        >>> TrainOptions(steps=100, val_every=20).checkpoint_every, TrainOptions(steps=10, lr_decay_minutes=5).schedule
        (20, (None, 5))
        >>> TrainOptions(steps=None)
        Traceback (most recent call last):
        ...
        ValueError: give steps or minutes (or both)
    """

    steps: Optional[int] = 5000
    minutes: Optional[float] = None
    val_every: int = 250
    val_views: Optional[int] = None
    checkpoint_every: Optional[int] = None
    checkpoint_minutes: Optional[float] = 5.0
    log_every: int = 10
    progress: bool = True
    lr_decay_steps: Optional[int] = None
    lr_decay_minutes: Optional[float] = None

    def __post_init__(self):
        if self.steps is None and self.minutes is None:
            raise ValueError("give steps or minutes (or both)")
        if self.steps is not None and self.steps < 0:
            raise ValueError(f"steps must be >= 0, got {self.steps}")
        if self.val_every < 1 or self.log_every < 1:
            raise ValueError("val_every and log_every must be >= 1")
        if self.checkpoint_minutes is not None and not self.checkpoint_minutes > 0:
            raise ValueError(f"checkpoint_minutes must be positive, got {self.checkpoint_minutes}")
        self.checkpoint_every = self.checkpoint_every or self.val_every

    @property
    def schedule(self) -> tuple:
        """The ``(steps, minutes)`` budget the learning rate decays over."""
        if self.lr_decay_minutes:
            return self.lr_decay_steps, self.lr_decay_minutes
        return (self.lr_decay_steps, None) if self.lr_decay_steps else (self.steps, self.minutes)

    def spent(self, step: int, seconds: float) -> bool:
        """Whether the budget is spent after ``step`` steps and ``seconds`` of training."""
        return (self.steps is not None and step >= self.steps) or (self.minutes is not None and seconds >= self.minutes * 60)


@guarded  # the run folder: --resume / --overwrite, a lock, a failed run undone
def train_nerf(dataset: SceneDataset, config: dict, out_dir, steps: Optional[int] = 5000, minutes: Optional[float] = None,
               val_every: int = 250, val_views: Optional[int] = None, checkpoint_every: Optional[int] = None,
               checkpoint_minutes: Optional[float] = 5.0, log_every: int = 10, resume: bool = False, seed: int = 0,
               progress: bool = True, device: Optional[str] = None, data_path: Optional[str] = None,
               lr_decay_steps: Optional[int] = None, overwrite: bool = False, lr_decay_minutes: Optional[float] = None,
               refine_poses: bool = False, refine_focal: bool = False, pose_settings: Optional[dict] = None,
               callbacks: Iterable[TrainingCallback] = ()) -> TrainResult:
    """Train ``config``'s model on ``dataset`` into ``out_dir``; stop after ``steps`` or ``minutes``, whichever first.

    ``config`` is a flat settings dict ``{"model": name, **settings}`` (missing settings take the
    preset's defaults; the dataset's box and background fill those it leaves:
    :func:`~toolkit.pipelines.train_state.run_config`). The budget and reporting arguments are
    :class:`TrainOptions`'. ``resume`` continues from ``out_dir/checkpoint.pt``; ``overwrite`` replaces
    the run ``out_dir`` holds (:mod:`toolkit.pipelines.run_folder`). ``data_path`` is recorded so
    ``toolkit render --poses test`` finds the poses. ``refine_poses`` / ``refine_focal`` add the
    :class:`~toolkit.pipelines.camera_refine.PoseRefinement` callback (``pose_settings`` override
    :data:`~toolkit.camera_opt.POSE_DEFAULTS`); ``callbacks`` are called after it, in order.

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
    opts = TrainOptions(steps, minutes, val_every, val_views, checkpoint_every, checkpoint_minutes, log_every, progress,
                        lr_decay_steps, lr_decay_minutes)
    pose = [PoseRefinement(refine_focal, pose_settings)] if refine_poses or refine_focal else []
    parts, ranks, out_dir = Callbacks(pose + list(callbacks)), Ranks(), Path(out_dir)
    if ranks.is_main:
        out_dir.mkdir(parents=True, exist_ok=True)
    state = start_state(dataset, config, out_dir, parts, ranks, resume, seed, dist.local_device(device), data_path)
    kernels.prepare(state.model)  # a first build of the fused kernels happens here, off the run's clock
    log = TrainLog(out_dir, dataset, validation_views(dataset, opts.val_views), ranks.is_main, opts.progress, opts.steps,
                   state.step, state.cfg["model"], opts.minutes)
    log.start(state.history)
    interrupted = run_loop(state, opts, log, parts, ranks)
    save_state(state, parts, ranks, gather=not interrupted)
    log.close(state.history)
    parts.on_end(state)
    return TrainResult(state.model, state.step, state.seconds, state.history, log.last_val, out_dir, interrupted,
                       log.warnings)


def run_loop(state: TrainState, opts: TrainOptions, log: TrainLog, callbacks: Callbacks, ranks: Ranks) -> bool:
    """Train until ``opts``' budget is spent, logging and checkpointing on the way; ``True`` if interrupted.

    A callback may end it early by setting ``state.stop``: set in ``before_step`` or ``after_step``,
    that step is the last (and validated); set in ``on_log`` or ``on_validation``, the next one is.
    Ctrl-C and SIGTERM stop it between steps (the step in flight is not applied: ``state.step``
    falls back to the last completed one) and the caller writes the last checkpoint.
    """
    last_checkpoint = time.monotonic()
    state.model.train()
    try:
        with sigterm_as_interrupt():
            stop = False
            while not stop and not opts.spent(state.step, state.seconds):
                loss, mse, rays = train_step(state, opts, callbacks, ranks)
                due = opts.checkpoint_minutes is not None and time.monotonic() - last_checkpoint >= 60 * opts.checkpoint_minutes
                # rank 0's clock decides the budget, the schedule, timed checkpoints, the batch and a stop
                state.seconds, due, state.batch, stop = ranks.sync_step(state.seconds, due, state.batch, state.stop)
                _report(state, opts, log, callbacks, ranks, (loss, mse), rays, last=stop)
                if state.step % opts.checkpoint_every == 0 or due:
                    last_checkpoint = time.monotonic()
                    save_state(state, callbacks, ranks)
                log.bar.update(1)
    except KeyboardInterrupt:
        state.step = state.completed
        return True
    return False


def train_step(state: TrainState, opts: TrainOptions, callbacks: Callbacks, ranks: Ranks) -> tuple:
    """One optimiser step on a fresh batch; returns ``(loss, colour MSE, rays drawn)`` and advances the clock."""
    t0 = time.perf_counter()
    state.step += 1
    fraction = budget_fraction(state.step, state.seconds, *opts.schedule)
    state.lr = set_lr(state.optimizer, lr_at(state.cfg, fraction))
    callbacks.before_step(state, fraction)
    state.model.before_step(state.step, state.optimizer, fraction)
    with value_checks(False):  # the sampler's images and cameras were checked when it was built
        rays, target = state.sampler.sample(state.batch)
        rays = callbacks.rays(state, rays, state.sampler.cameras)
    losses = state.model.loss_dict(state.model(rays, outputs=("rgb",), background=state.background,
                                               generator=state.generator), target)
    evaluated = state.model.samples_evaluated()  # this forward's, whatever a callback renders after it
    loss, extra = sum(losses.values()), callbacks.loss(state)
    if extra is not None:
        loss = loss + extra
    state.optimizer.zero_grad(set_to_none=True)
    loss.backward()
    ranks.reduce_grads()  # the mean gradient over the ranks (no-op in one process)
    state.optimizer.step()
    callbacks.after_step(state)
    state.completed, rays_drawn = state.step, state.batch
    if state.batch_samples:
        state.batch = next_batch(state.batch_samples, state.batch, evaluated, state.batch_cap)
    state.seconds += time.perf_counter() - t0 - state.idle
    state.idle = 0.0
    return loss, losses["rgb"], rays_drawn


def _report(state: TrainState, opts: TrainOptions, log: TrainLog, callbacks: Callbacks, ranks: Ranks, losses: tuple,
            rays: int, last: bool = False) -> None:
    """The step's metrics row (every ``log_every`` steps, step 1 and validations), with a validation
    where due (every ``val_every`` steps and the ``last``)."""
    step = state.step
    last = last or opts.spent(step, state.seconds)
    validating = log.has_val and (step % opts.val_every == 0 or last)
    if not (step % opts.log_every == 0 or validating or step == 1):
        return
    loss, mse = ranks.mean(*(float(t.item()) for t in losses))
    if not ranks.is_main:
        return
    row = metrics_row(step, state.seconds, loss, mse, state.lr, rays)
    log.record(state, row, validating, callbacks.val_cameras(state) if validating else None)
    if validating:
        callbacks.on_validation(state, row)
    callbacks.on_log(state, row)


@contextmanager
def sigterm_as_interrupt():
    """SIGTERM (a stopped job) raises KeyboardInterrupt inside, so the last state is saved (and a
    server stops the way Ctrl-C stops it)."""
    def interrupt(signum, frame):
        raise KeyboardInterrupt

    try:
        previous = signal.signal(signal.SIGTERM, interrupt)
    except ValueError:  # not the main thread: leave signals alone
        previous = None
    try:
        yield
    finally:
        if previous is not None:
            signal.signal(signal.SIGTERM, previous)
