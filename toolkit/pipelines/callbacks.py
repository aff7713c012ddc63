"""Training callbacks: the hooks through which optional parts join :func:`~toolkit.pipelines.train_nerf.train_nerf`.

The training loop knows nothing of pose refinement, viewers or custom logging: each is a
:class:`TrainingCallback` (nerfstudio's ``TrainingCallback`` is the model), handed to
``train_nerf(..., callbacks=[...])``, and the loop calls every callback's hooks in order. Each hook
receives the run's :class:`~toolkit.pipelines.train_state.TrainState` (model, optimiser, config,
step, seconds, history, ...) and may read or change it. A hook a callback does not define does
nothing.

============================================  ==========================================================
hook                                          when, and what it may do
============================================  ==========================================================
``setup(state, checkpoint)``                  once, after the model and optimiser exist and before the
                                              optimiser's state is restored from ``checkpoint`` (``None``
                                              on a fresh run): add parameter groups, restore own state,
                                              append modules trained beside the model to ``state.modules``
``before_step(state, fraction)``              before each step; ``fraction`` of the budget is spent
``rays(state, rays, cameras)``                the step's ray batch (drawn through ``cameras``); returns
                                              the rays to render (e.g. through corrected cameras)
``loss(state)``                               an extra loss term added to the model's (or ``None``)
``after_step(state)``                         after the optimiser's step
``val_cameras(state)``                        the val cameras to validate with (``None``: the dataset's)
``on_log(state, row)``                        after each logged metrics row (``row["val_psnr"]`` is set on
                                              validation steps); a live viewer reads the curve here
``on_validation(state, row)``                 after each validation
``checkpoint(state, payload)``                before a checkpoint is written: add entries to ``payload``
``on_end(state)``                             once, after the final checkpoint
============================================  ==========================================================

A callback that stores state in the checkpoint names its entry in ``checkpoint_key``; resuming a
checkpoint that holds the entry without that callback (or the callback without the entry) is
refused, so a run is always resumed the way it was trained.

Example:
    >>> class CountSteps(TrainingCallback):
    ...     steps = 0
    ...     def after_step(self, state):
    ...         self.steps += 1
    >>> calls = Callbacks([CountSteps()])
    >>> calls.after_step(None); calls.after_step(None); calls.items[0].steps
    2
    >>> calls.rays(None, "the rays", None)
    'the rays'
"""

from __future__ import annotations

from typing import Iterable, Optional

from ..errors import ToolkitError

__all__ = ["TrainingCallback", "Callbacks"]


class TrainingCallback:
    """Base class of training callbacks: every hook does nothing (override the ones you need)."""

    checkpoint_key: Optional[str] = None  # the checkpoint entry this callback owns, if any
    description: str = "a training callback"

    def setup(self, state, checkpoint: Optional[dict]) -> None:
        """Once, before the optimiser's state is restored from ``checkpoint`` (``None``: a fresh run)."""

    def before_step(self, state, fraction: float) -> None:
        """Before each step; ``fraction`` of the run's budget is spent."""

    def rays(self, state, rays, cameras):
        """The step's ray batch, drawn through ``cameras``: return the rays to render."""
        return rays

    def loss(self, state):
        """An extra loss term for this step (a scalar tensor), or ``None``."""
        return None

    def after_step(self, state) -> None:
        """After the optimiser's step."""

    def val_cameras(self, state):
        """The cameras to validate with, or ``None`` for the dataset's val cameras."""
        return None

    def on_log(self, state, row: dict) -> None:
        """After each metrics row is logged (rank 0)."""

    def on_validation(self, state, row: dict) -> None:
        """After each validation (rank 0)."""

    def checkpoint(self, state, payload: dict) -> None:
        """Before a checkpoint is written (rank 0): add this callback's entries to ``payload``."""

    def on_end(self, state) -> None:
        """Once, after the final checkpoint."""


# checkpoint entries of the built-in callbacks, and what wrote them (for the refusal on resume)
KNOWN_ENTRIES = {"camera": "pose refinement"}


class Callbacks:
    """The run's callbacks, called in order: each hook of :class:`TrainingCallback` calls it on every item."""

    def __init__(self, items: Iterable[TrainingCallback] = ()):
        self.items = list(items)
        for c in self.items:
            if not isinstance(c, TrainingCallback):
                raise TypeError(f"callbacks must be TrainingCallback instances, got {type(c).__name__}")

    def setup(self, state, checkpoint: Optional[dict], source="the checkpoint") -> None:
        if checkpoint is not None:
            self.check_resumable(checkpoint, source)
        for c in self.items:
            c.setup(state, checkpoint)

    def check_resumable(self, checkpoint: dict, source) -> None:
        """Refuse a checkpoint whose callback entries do not match these callbacks'."""
        owned = {c.checkpoint_key: c.description for c in self.items if c.checkpoint_key}
        for key, what in {**KNOWN_ENTRIES, **owned}.items():
            if (checkpoint.get(key) is not None) != (key in owned):
                how = "with" if checkpoint.get(key) is not None else "without"
                raise ToolkitError(f"{source} was trained {how} {what}; resume it the same way")

    def before_step(self, state, fraction: float) -> None:
        for c in self.items:
            c.before_step(state, fraction)

    def rays(self, state, rays, cameras):
        for c in self.items:
            rays = c.rays(state, rays, cameras)
        return rays

    def loss(self, state):
        terms = [t for t in (c.loss(state) for c in self.items) if t is not None]
        return sum(terms) if terms else None

    def val_cameras(self, state):
        for c in self.items:
            cams = c.val_cameras(state)
            if cams is not None:
                return cams
        return None

    def after_step(self, state) -> None:
        for c in self.items:
            c.after_step(state)

    def on_log(self, state, row: dict) -> None:
        for c in self.items:
            c.on_log(state, row)

    def on_validation(self, state, row: dict) -> None:
        for c in self.items:
            c.on_validation(state, row)

    def checkpoint(self, state, payload: dict) -> None:
        for c in self.items:
            c.checkpoint(state, payload)

    def on_end(self, state) -> None:
        for c in self.items:
            c.on_end(state)
