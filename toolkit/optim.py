"""Adam that leaves alone the rows of a table no sample touched in a step (DVGO's and Plenoxels' choice).

A voxel grid's table is a parameter of ``T`` rows; a step's rays touch only the rows of the cells
they cross. Plain Adam still moves every row whose moments are nonzero (its momentum carries on
after the gradient has stopped), and the finer the grid, the more of its rows are moved by
momentum alone between the steps that see them. :class:`RowSparseAdam` is
:class:`torch.optim.Adam`, except that in a parameter group with ``"skip_zero_rows": True`` a row
whose gradient is all zeros this step keeps its value and its moments (bias correction by the
group's step count, as DVGO's masked Adam does). Other groups take torch's own (fused) Adam step.
The state has torch's Adam layout (``step``, ``exp_avg``, ``exp_avg_sq``), so a checkpoint loads
into either optimiser.

Example:
    >>> table = torch.nn.Parameter(torch.zeros(4, 2))
    >>> opt = RowSparseAdam([{"params": [table], "skip_zero_rows": True}], lr=0.1)
    >>> table.grad = torch.tensor([[1.0, 0], [0, 0], [0, -2.0], [0, 0]]); opt.step()
    >>> table.grad = torch.tensor([[0.0, 0], [0, 0], [0, 1.0], [0, 0]]); opt.step()
    >>> [[round(x, 4) for x in row] for row in table.detach().tolist()]  # rows 1, 3 never moved; row 0 not in step 2
    [[-0.1, 0.0], [0.0, 0.0], [0.0, 0.1266], [0.0, 0.0]]
"""

from __future__ import annotations

import torch

__all__ = ["RowSparseAdam"]


class RowSparseAdam(torch.optim.Adam):
    """:class:`torch.optim.Adam` whose ``skip_zero_rows`` groups update only the rows with a gradient.

    A ``skip_zero_rows`` group takes 2D parameters ``(rows, channels)`` and no weight decay,
    amsgrad or maximize. Everything else is torch's Adam (``fused=True`` and all).
    """

    def __init__(self, params, lr: float = 1e-3, **kwargs):
        super().__init__(params, lr=lr, **kwargs)
        for group in self.param_groups:
            self._check(group)

    def add_param_group(self, param_group: dict) -> None:
        super().add_param_group(param_group)
        self._check(self.param_groups[-1])

    @staticmethod
    def _check(group: dict) -> None:
        if not group.get("skip_zero_rows"):
            return
        if group.get("weight_decay") or group.get("amsgrad") or group.get("maximize"):
            raise ValueError("skip_zero_rows groups take no weight_decay, amsgrad or maximize")
        for p in group["params"]:
            if p.ndim != 2:
                raise ValueError(f"skip_zero_rows groups take (rows, channels) parameters, got shape {tuple(p.shape)}")

    @torch.no_grad()
    def step(self, closure=None):
        loss = None
        if closure is not None:
            with torch.enable_grad():
                loss = closure()
        sparse = [(g, p, p.grad) for g in self.param_groups if g.get("skip_zero_rows") for p in g["params"]]
        for _, p, _ in sparse:  # hidden from torch's step, which skips parameters without a gradient
            p.grad = None
        try:
            super().step()
        finally:
            for _, p, grad in sparse:
                p.grad = grad
        for group, p, grad in sparse:
            if grad is not None:
                self._row_step(group, p, grad)
        return loss

    def _row_step(self, group: dict, p: torch.Tensor, grad: torch.Tensor) -> None:
        state = self.state[p]
        if not state:
            state["step"] = torch.zeros((), dtype=torch.float32, device=p.device if group.get("fused") else "cpu")
            state["exp_avg"] = torch.zeros_like(p, memory_format=torch.preserve_format)
            state["exp_avg_sq"] = torch.zeros_like(p, memory_format=torch.preserve_format)
        state["step"] += 1
        t = float(state["step"])
        beta1, beta2 = group["betas"]
        lr = float(group["lr"])
        rows = grad.ne(0).any(dim=1).nonzero().squeeze(1)
        if rows.numel() == 0:
            return
        g = grad.index_select(0, rows)
        m = state["exp_avg"].index_select(0, rows).mul_(beta1).add_(g, alpha=1 - beta1)
        v = state["exp_avg_sq"].index_select(0, rows).mul_(beta2).addcmul_(g, g, value=1 - beta2)
        state["exp_avg"].index_copy_(0, rows, m)
        state["exp_avg_sq"].index_copy_(0, rows, v)
        denom = (v / (1 - beta2 ** t)).sqrt_().add_(group["eps"])
        p.index_add_(0, rows, m.div_(denom), alpha=-lr / (1 - beta1 ** t))
