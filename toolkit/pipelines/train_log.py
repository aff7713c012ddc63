"""What a training run reports: ``metrics.csv``, validation renders, the PSNR curves and the progress bar.

* ``metrics.csv``: ``step,seconds,loss,train_psnr,val_psnr,lr,rays`` (:data:`METRICS_COLUMNS`;
  ``seconds``: wall-clock seconds spent training since the run began, validation and I/O excluded;
  ``val_psnr`` empty except on validation steps; ``lr`` the step's base learning rate; ``rays`` the
  step's batch), rewritten whole at the start (a resumed run's history, atomically) and appended to
  after, a whole row in one write (:func:`toolkit._atomic.append_row`);
* ``val/step_XXXXXX.png``: prediction, ground truth, depth on ``[near, far]`` and opacity of the
  first val view at each validation (:func:`validate`);
* ``psnr.png``: PSNR against steps and seconds, and the training loss and colour MSE (log scale).

A validation that finds the scene box empty warns once (:func:`empty_box_warning`). Rank 0 alone
writes; the mean loss over the ranks' batches is what it logs.
"""

from __future__ import annotations

import sys
from pathlib import Path
from typing import Optional

import torch

from .._atomic import append_row, atomic_open
from ..data import SceneDataset
from ..errors import ToolkitError
from ..metrics import mse_to_psnr, psnr
from ..plots import colorize, image_grid, plot_curves

__all__ = ["TrainLog", "metrics_text", "validate", "empty_box_warning", "validation_views", "METRICS_COLUMNS", "EMPTY_BOX_MIN_STEP",
           "EMPTY_BOX_OPACITY"]

METRICS_COLUMNS = ("step", "seconds", "loss", "train_psnr", "val_psnr", "lr", "rays")
# a validation from this step on whose first view is less opaque than EMPTY_BOX_OPACITY at every
# pixel says the scene box has gone empty (empty_box_warning)
EMPTY_BOX_MIN_STEP = 50
EMPTY_BOX_OPACITY = 0.01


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
        >>> from toolkit.models import build_model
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


def validation_views(dataset: SceneDataset, count: Optional[int]) -> list:
    """The val views a run validates on: the first ``count`` (at least 1; ``None``: all), none without val images.

    Example:
        >>> from toolkit.cameras import Cameras, orbit_poses
        >>> from toolkit.data import Split
        >>> cams = Cameras.from_focal(5.0, orbit_poses(3, 4.0), 4, 4)
        >>> ds = SceneDataset(train=Split(cams), val=Split(cams, torch.zeros(3, 4, 4, 3)))
        >>> validation_views(ds, None), validation_views(ds, 0), validation_views(SceneDataset(train=Split(cams)), 2)
        ([0, 1, 2], [0], [])
    """
    if dataset.val is None or dataset.val.images is None or len(dataset.val) == 0:
        return []
    views = list(range(len(dataset.val)))
    return views if count is None else views[: max(1, count)]


class TrainLog:
    """The run's reports (rank 0 writes; the other ranks only join the mean of the losses).

    ``views``: the val views validated (:func:`validation_views`); ``progress``: show a progress bar of
    ``total`` steps (``None``: a time budget) starting at ``initial``.
    """

    def __init__(self, out_dir: Path, dataset: SceneDataset, views: list, is_main: bool = True, progress: bool = True,
                 total: Optional[int] = None, initial: int = 0, title: str = "", minutes: Optional[float] = None):
        from tqdm import tqdm

        self.out_dir, self.dataset, self.views, self.is_main = Path(out_dir), dataset, views, is_main
        self.metrics_path = self.out_dir / "metrics.csv"
        self.title, self.minutes = title, minutes
        self.last_val: Optional[float] = None
        self.warnings: list = []
        self.bar = tqdm(total=total, initial=initial, disable=not progress or not is_main, unit="step",
                        dynamic_ncols=True, desc=f"train {title}")

    @property
    def has_val(self) -> bool:
        return bool(self.views)

    def start(self, history: list) -> None:
        """Write ``metrics.csv`` anew with the rows a resumed run already has."""
        if not self.is_main:
            return
        with atomic_open(self.metrics_path, "w", parents=False, newline="") as fh:
            fh.write(metrics_text(history))

    def record(self, state, row: dict, validating: bool, val_cameras=None) -> None:
        """Log ``row`` (validating first where asked), append it to the history and ``metrics.csv``."""
        if validating:
            row["val_psnr"] = round(self.validation(state, val_cameras), 3)
        state.history.append(row)
        append_row(self.metrics_path, row, METRICS_COLUMNS)
        info = {"psnr": row["train_psnr"], "val": None if self.last_val is None else round(self.last_val, 2)}
        if self.minutes is not None:  # the time budget's ETA (tqdm's own ETA covers the step budget)
            info["time_left"] = f"{max(0.0, self.minutes * 60 - state.seconds) / 60:.1f}min"
        self.bar.set_postfix(info)

    def validation(self, state, cameras=None) -> float:
        """Validate ``state.model``: the mean val PSNR; writes the first view's snapshot, warns once if the box is empty."""
        extras: dict = {}
        self.last_val, _, renders = validate(state.model, self.dataset, self.views, state.background, cameras=cameras,
                                             extras=extras)
        has_field = getattr(state.model, "background_field", None) is not None
        warning = empty_box_warning(state.step, extras["opacity"], has_field)
        if warning and not self.warnings:  # said once, when it is first seen (a run can then be stopped)
            self.warnings.append(warning)
            self.bar.write(f"warning: {warning}", file=sys.stderr)
        self.snapshot(state.step, renders[0], extras)
        state.model.train()
        return self.last_val

    def snapshot(self, step: int, render: torch.Tensor, extras: dict) -> None:
        """``val/step_XXXXXX.png``: the first val view's prediction, ground truth, depth and opacity."""
        ds, truth = self.dataset, self.dataset.val.images[self.views[0]]
        (self.out_dir / "val").mkdir(exist_ok=True)
        depth = colorize(extras["depth"][..., 0], ds.near, ds.far, mask=extras["opacity"][..., 0] > 0.3)
        image_grid(self.out_dir / "val" / f"step_{step:06d}.png", [render, truth, depth, extras["opacity"].expand(-1, -1, 3)],
                   [f"step {step}: {psnr(render, truth):.2f} dB", "ground truth",
                    f"depth ({ds.near:g} to {ds.far:g}; opacity > 0.3)", "opacity"])

    def close(self, history: list) -> None:
        """Close the bar and plot the curves of ``history``."""
        self.bar.close()
        if history and self.is_main:
            curves = [dict(r, rgb_mse=10.0 ** (-float(r["train_psnr"]) / 10.0)) for r in history]
            plot_curves(self.out_dir / "psnr.png", curves, ["train_psnr", "val_psnr"], title=f"{self.title} NeRF",
                        loss_series=["loss", "rgb_mse"])


def metrics_text(rows: list) -> str:
    """``metrics.csv`` holding ``rows``: the header and a line a row (``None`` empty), as :func:`append_row` writes them.

    Example:
        >>> metrics_text([{"step": 1, "seconds": 0.5, "loss": 0.1, "train_psnr": 10.0, "lr": 0.001, "rays": 64}])
        'step,seconds,loss,train_psnr,val_psnr,lr,rays\\r\\n1,0.5,0.1,10.0,,0.001,64\\r\\n'
    """
    import csv
    import io

    buf = io.StringIO()
    w = csv.writer(buf)
    w.writerow(METRICS_COLUMNS)
    w.writerows(["" if r.get(k) is None else r[k] for k in METRICS_COLUMNS] for r in rows)
    return buf.getvalue()


def metrics_row(step: int, seconds: float, loss: float, mse: float, lr: float, rays: int) -> dict:
    """One ``metrics.csv`` row (``val_psnr`` empty until a validation fills it).

    Example:
        >>> metrics_row(3, 1.23456, 0.01, 0.01, 1e-3, 64)
        {'step': 3, 'seconds': 1.235, 'loss': 0.01, 'train_psnr': 20.0, 'val_psnr': None, 'lr': 0.001, 'rays': 64}
    """
    return {"step": step, "seconds": round(seconds, 3), "loss": loss, "train_psnr": round(mse_to_psnr(mse), 3),
            "val_psnr": None, "lr": float(f"{lr:.6g}"), "rays": rays}
