"""How a training run spans ranks: the strategy the loop calls for everything that crosses processes.

In one process every method is a plain pass-through (:mod:`toolkit.distributed` is a no-op there);
under ``torchrun`` each rank trains on its own rays, rank 0's weights are the start, gradients are
averaged before each step, rank 0's clock decides the budget, the schedule, timed checkpoints and the
batch, and rank 0 alone writes files. The loop itself has no ``if distributed`` branch.

Example:
    >>> ranks = Ranks()
    >>> ranks.is_main, ranks.world, ranks.sync_step(1.5, True, 64), ranks.mean(2.0, 4.0)
    (True, 1, (1.5, True, 64, False), (2.0, 4.0))
"""

from __future__ import annotations

from .. import distributed as dist

__all__ = ["Ranks"]


class Ranks:
    """The ranks of one training run (one rank outside ``torchrun``)."""

    def __init__(self):
        self.rank, self.world, self.is_main = dist.rank(), dist.world_size(), dist.is_main()
        self.reduce_grads = lambda: None

    def seed(self, seed: int, step: int = 0) -> int:
        """This rank's ray-stream seed (:func:`toolkit.distributed.rank_seed`)."""
        return dist.rank_seed(seed, step=step)

    def broadcast(self, obj):
        """Rank 0's ``obj`` on every rank."""
        return dist.broadcast_object(obj)

    def share(self, state) -> None:
        """Every rank starts from rank 0's model (and the modules trained beside it); gradients of all
        of them are averaged by :meth:`reduce_grads`."""
        dist.broadcast_module(state.model)
        trained = list(state.model.parameters())
        for module in state.modules:
            dist.broadcast_module(module)
            trained += list(module.parameters())
        self.reduce_grads = dist.GradientAllReduce(trained)

    def sync_step(self, seconds: float, due: bool, batch: int, stop: bool = False) -> tuple:
        """Rank 0's clock, checkpoint verdict, next batch and stop request, on every rank."""
        if not dist.is_distributed():
            return seconds, due, batch, stop
        seconds, due, batch, stop = dist.broadcast_floats(seconds, float(due), float(batch), float(stop))
        return seconds, bool(due), int(batch), bool(stop)

    def mean(self, *values: float) -> tuple:
        """The mean of each number over the ranks."""
        return dist.all_mean(*values)

    def gather(self, obj):
        """Every rank's ``obj``, as a list on rank 0."""
        return dist.gather_objects(obj)
