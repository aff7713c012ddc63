"""The training schedule: how much of a run's budget is spent, the learning rate there, and each step's batch.

A run has a budget of steps, of minutes, or both; :func:`budget_fraction` says how much of it is spent
(whichever ends first). The learning rate decays exponentially from ``lr`` to ``lr_final`` over that
fraction (:func:`lr_at`), and :func:`set_lr` hands it to every optimiser group, each scaled by the
``base_lr_scale`` that :meth:`toolkit.models.Model.make_optimizer` recorded (a model's groups keep their
ratios to the base rate). With a ``batch_samples`` target, :func:`next_batch` sizes each step's batch by
the field evaluations the last step made (nerfacc's dynamic batch).

A loop of your own uses them as :func:`toolkit.pipelines.train_nerf.train_nerf` does::

    optimizer = model.make_optimizer(cfg["lr"])
    for step in range(1, steps + 1):
        set_lr(optimizer, lr_at(cfg, budget_fraction(step, seconds, steps, None)))
        ...

Example:
    >>> opt = torch.optim.Adam([{"params": [torch.zeros(1)], "base_lr_scale": 1.0},
    ...                         {"params": [torch.zeros(1)], "base_lr_scale": 3.0}], lr=1.0)
    >>> set_lr(opt, lr_at({"lr": 1e-2, "lr_final": 1e-3}, budget_fraction(50, 0.0, 100, None)))
    0.0031622776601683794
    >>> [round(g["lr"], 6) for g in opt.param_groups]
    [0.003162, 0.009487]
"""

from __future__ import annotations

from typing import Optional

__all__ = ["budget_fraction", "lr_at", "set_lr", "next_batch", "smallest_batch", "MIN_BATCH_SHARE"]

# with a batch_samples target, a step draws no fewer rays than this share of batch_rays
MIN_BATCH_SHARE = 1.0 / 16


def budget_fraction(step: int, seconds: float, steps: Optional[int], minutes: Optional[float]) -> float:
    """How much of the run's budget is spent: the larger of ``step / steps`` and ``seconds / (60 minutes)``.

    Example:
        >>> budget_fraction(50, 30.0, 100, None), budget_fraction(10, 90.0, None, 2.0), budget_fraction(10, 90.0, 100, 2.0)
        (0.5, 0.75, 0.75)
    """
    fracs = [0.0]
    if steps:
        fracs.append(step / steps)
    if minutes:
        fracs.append(seconds / (60.0 * minutes))
    return min(max(fracs), 1.0)


def lr_at(cfg: dict, fraction: float) -> float:
    """The learning rate ``lr * (lr_final / lr) ** fraction`` at a ``fraction`` of the budget.

    Example:
        >>> round(lr_at({"lr": 1e-2, "lr_final": 1e-3}, 0.5), 6), lr_at({"lr": 1e-2, "lr_final": 1e-3}, 1.0)
        (0.003162, 0.001)
    """
    lr, lr_final = float(cfg["lr"]), float(cfg.get("lr_final", cfg["lr"]))
    return lr * (lr_final / lr) ** min(max(fraction, 0.0), 1.0)


def set_lr(optimizer, lr: float) -> float:
    """Set every group's lr to ``lr`` times its ``base_lr_scale`` (1 where a group has none); returns ``lr``.

    A group with ``base_lr_scale`` 0 (a pose correction's, which keeps a schedule of its own) is left at 0.
    """
    for g in optimizer.param_groups:
        g["lr"] = lr * g.get("base_lr_scale", 1.0)
    return lr


def smallest_batch(cap: int) -> int:
    """The fewest rays a step draws under a ``batch_samples`` target (and its first step's batch):
    ``cap * MIN_BATCH_SHARE``, at least 1.

    Example:
        >>> smallest_batch(4096), smallest_batch(8)
        (256, 1)
    """
    return max(1, int(cap * MIN_BATCH_SHARE))


def next_batch(batch_samples: int, rays: int, evaluated: Optional[int], cap: int) -> int:
    """The rays of the next step under a ``batch_samples`` target (nerfacc's dynamic batch): as many
    as make ``batch_samples`` field evaluations at the last step's samples per ray, within
    ``[cap * MIN_BATCH_SHARE, cap]``. While the occupancy grid still holds most of the box, a ray
    costs many evaluations and steps are small and cheap; once it is carved, they grow to ``cap``.

    Example:
        >>> next_batch(32768, 512, 512 * 64, 4096), next_batch(32768, 1024, 1024 * 4, 4096), next_batch(32768, 512, 0, 4096)
        (512, 4096, 4096)
    """
    low = smallest_batch(cap)
    if evaluated is None:
        return cap
    per_ray = evaluated / max(rays, 1)
    if per_ray <= 0:
        return cap
    return int(min(cap, max(low, round(batch_samples / per_ray))))
