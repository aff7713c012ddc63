"""The model contract: what the trainer, the renderers and the commands may ask of a model.

Every radiance-field model is a :class:`Model`. The trainer, :mod:`toolkit.pipelines` and the
``toolkit`` commands talk to a model only through these methods (as nerfstudio's ``Model`` does),
never by probing attributes:

=====================================================  ===========================================
``model(rays, outputs=("rgb",), background=None)``      dict of the requested outputs: ``rgb``
                                                        ``(N, 3)``, ``depth`` / ``opacity``
                                                        ``(N, 1)``, ``weights`` ``(N, S)``; in
                                                        training mode also what ``loss_dict`` needs
                                                        (``coarse``, ``sparsity``)
``model.density(positions)``                            ``(..., 3) -> (...)`` density of the final
                                                        pass's field (exporters, occupancy updates)
``model.param_groups(lr)``                              optimiser groups (``lr`` is the schedule's)
``model.make_optimizer(lr)``                            the optimiser the trainer uses over those
                                                        groups (:class:`~toolkit.optim.RowSparseAdam`)
``model.before_step(step, optimizer, fraction)``        called before each training step (1-based);
                                                        ``fraction``: the share of the run's budget
                                                        spent (``None`` where a loop has no budget)
``model.loss_dict(outputs, target)``                    named scalar losses; the trainer sums them
``model.render_rays(rays, outputs, chunk)``             no-grad chunked render of any bundle shape
``model.render_image(cameras, index, near, far, ...)``  one camera's ``(H, W, C)`` images
``model.samples_evaluated()``                           field evaluations the last forward made
                                                        (``None``: not counted); the trainer's
                                                        ``batch_samples`` sizes its batches by it
=====================================================  ===========================================
"""

from __future__ import annotations

from typing import Iterable, Optional

import torch
from torch import nn
from torch.nn import functional as F

from .._checks import check_positive_int
from ..cameras import Cameras
from ..optim import RowSparseAdam
from ..rays import RayBundle, camera_rays

__all__ = ["Model"]


class Model(nn.Module):
    """Base class of radiance-field models: the contract above, with the defaults most models want.

    Subclasses implement :meth:`forward` and :meth:`density`; they override :meth:`param_groups`,
    :meth:`before_step` and :meth:`loss_dict` when they need more than one Adam group, a per-step
    hook, or losses beyond the colour MSE.

    Example:
        >>> class Constant(Model):
        ...     def forward(self, rays, outputs=("rgb",), background=None, generator=None):
        ...         return {"rgb": torch.full((rays.numel(), 3), 0.5)}
        ...     def density(self, positions):
        ...         return torch.zeros(positions.shape[:-1])
        >>> rays = RayBundle.from_tensors(torch.zeros(2, 3, 3), torch.tensor([0.0, 0, 1]).expand(2, 3, 3), 2.0, 6.0)
        >>> Constant().render_rays(rays, chunk=4)["rgb"].shape
        torch.Size([2, 3, 3])
        >>> Constant().loss_dict({"rgb": torch.zeros(4, 3)}, torch.ones(4, 3))
        {'rgb': tensor(1.)}
    """

    def forward(self, rays: RayBundle, outputs: Iterable[str] = ("rgb",), background=None, generator=None) -> dict:
        raise NotImplementedError

    def density(self, positions: torch.Tensor) -> torch.Tensor:
        """Density ``(...)`` at world ``positions`` ``(..., 3)``."""
        raise NotImplementedError

    def param_groups(self, lr: float) -> list[dict]:
        """Optimiser groups: every trainable parameter at ``lr``."""
        return [{"params": [p for p in self.parameters() if p.requires_grad], "lr": lr}]

    def make_optimizer(self, lr: float) -> torch.optim.Optimizer:
        """The optimiser to train this model with: :class:`~toolkit.optim.RowSparseAdam` over
        :meth:`param_groups` ``(lr)``.

        Use this one rather than ``torch.optim.Adam(model.param_groups(lr))``: torch's Adam ignores the
        ``skip_zero_rows`` groups a voxel model may ask for. Each group records its lr relative to ``lr``
        as ``base_lr_scale``, so :func:`toolkit.schedule.set_lr` scales all groups together.

        Example:
            >>> opt = Model().make_optimizer(0.1)   # a model with no parameters still gets one group
            >>> type(opt).__name__, opt.param_groups[0]["base_lr_scale"]
            ('RowSparseAdam', 1.0)
        """
        groups = self.param_groups(lr)
        for g in groups:
            g.setdefault("lr", lr)
            g["base_lr_scale"] = g["lr"] / lr
        return RowSparseAdam(groups, lr=lr)

    def before_step(self, step: int, optimizer=None, fraction: Optional[float] = None) -> None:
        """Training hook, called before step ``step`` (1-based). Nothing by default.

        ``optimizer``: the trainer's, for a model that resizes its parameters (and so their moments).
        ``fraction``: how much of the run's budget is spent (:func:`toolkit.schedule.budget_fraction`),
        for what a model schedules by share of the run rather than by step.
        """

    def loss_dict(self, outputs: dict, target: torch.Tensor) -> dict:
        """Named scalar losses of a training forward pass; ``"rgb"`` is the colour MSE (reported as PSNR)."""
        return {"rgb": F.mse_loss(outputs["rgb"], target)}

    def samples_evaluated(self) -> Optional[int]:
        """How many samples the last forward evaluated its field on (``None``: this model does not count)."""
        return None

    @torch.no_grad()
    def render_rays(self, rays: RayBundle, outputs: Iterable[str] = ("rgb",), chunk: int = 8192, background=None) -> dict:
        """Render a bundle of any shape in chunks of ``chunk`` rays (memory stays flat with image size).

        Returns a dict of tensors shaped ``(*rays.shape, C)`` on the CPU.
        """
        check_positive_int("chunk", chunk)
        outputs = tuple(outputs)
        parts: dict[str, list] = {k: [] for k in outputs}
        for c in rays.split(chunk):
            out = self(c, outputs=outputs, background=background)
            for k in outputs:
                parts[k].append(out[k].float().cpu())
        return {k: torch.cat(v).reshape(*rays.shape, -1) for k, v in parts.items()}

    def render_image(self, cameras: Cameras, index: int, near: float, far: float, outputs=("rgb",), chunk: int = 8192,
                     background=None) -> dict:
        """Render camera ``index``: a dict of ``(H, W, C)`` tensors (``rgb`` C=3, ``depth``/``opacity`` C=1), in eval mode."""
        was_training = self.training
        self.eval()
        try:
            dev = next(iter(self.parameters()), torch.empty(0)).device
            rays = camera_rays(cameras.to(dev), index, near, far)
            return self.render_rays(rays, outputs, chunk, background)
        finally:
            self.train(was_training)
