"""Data-parallel training and sharded rendering on ``torch.distributed`` (launched by ``torchrun``).

One process per rank; ``torchrun`` sets ``RANK``, ``WORLD_SIZE``, ``LOCAL_RANK``, ``MASTER_ADDR`` and
``MASTER_PORT``, and :func:`init_from_env` joins the process group when ``WORLD_SIZE > 1`` (gloo on
the CPU, NCCL on CUDA). Without a process group every helper here is a no-op for a world of one,
so the single-process code path is the distributed one with ``world_size() == 1``.

What the trainer (:func:`toolkit.pipelines.train_nerf.train_nerf`) does with it:

* every rank builds the model from the same seed and :func:`broadcast_module` makes it rank 0's
  exactly; each rank draws its own rays from its own generator (:func:`rank_seed`), so the
  global batch is ``world_size * batch_rays``;
* :class:`GradientAllReduce` averages the gradients after ``backward`` (flattened buckets, one
  all-reduce each), so every rank takes the same optimiser step and the weights, the optimiser
  state and the voxel model's occupancy grid stay identical on every rank;
* :func:`broadcast_floats` hands rank 0's training clock (and its time-based checkpoint decision)
  to every rank, so a ``--minutes`` budget and the lr schedule end on the same step everywhere;
* :func:`is_main` guards what only rank 0 writes: metrics, validation renders, checkpoints.

Renders and evaluations split frames with :func:`shard` and collect them on rank 0 with
:func:`gather_to_main`.
"""

from __future__ import annotations

import contextlib
import hashlib
import os
from typing import Iterable, Optional, Sequence

import torch
import torch.distributed as dist

__all__ = [
    "backend_for", "init_from_env", "session", "is_distributed", "rank", "world_size", "local_rank", "is_main",
    "local_device", "rank_seed", "broadcast_module", "broadcast_object", "broadcast_floats", "all_mean",
    "GradientAllReduce", "shard", "gather_to_main", "gather_objects",
]


def backend_for(device) -> str:
    """The process-group backend for a compute device: ``"nccl"`` on CUDA, ``"gloo"`` otherwise.

    Example:
        >>> backend_for("cpu"), backend_for(torch.device("cuda", 1))
        ('gloo', 'nccl')
    """
    return "nccl" if torch.device(device).type == "cuda" else "gloo"


def is_distributed() -> bool:
    """Whether this process is one rank of an initialised process group of more than one.

    Example:
        >>> is_distributed()
        False
    """
    return dist.is_available() and dist.is_initialized() and dist.get_world_size() > 1


def rank() -> int:
    """This process's global rank (0 without a process group).

    Example:
        >>> rank()
        0
    """
    return dist.get_rank() if is_distributed() else 0


def world_size() -> int:
    """The number of ranks (1 without a process group).

    Example:
        >>> world_size()
        1
    """
    return dist.get_world_size() if is_distributed() else 1


def local_rank() -> int:
    """This process's rank on its own node (``LOCAL_RANK``, set by torchrun; 0 without one).

    Example:
        >>> local_rank() if "LOCAL_RANK" not in os.environ else 0
        0
    """
    return int(os.environ.get("LOCAL_RANK", "0")) if is_distributed() else 0


def is_main() -> bool:
    """True on rank 0 (and in a single process): the rank that writes files and prints results.

    Example:
        >>> is_main()
        True
    """
    return rank() == 0


def local_device(device=None) -> torch.device:
    """The device this rank computes on: ``cuda:LOCAL_RANK`` for a CUDA device in a process group,
    else ``device`` (default: CUDA if available, else the CPU).

    Example:
        >>> local_device("cpu")
        device(type='cpu')
    """
    device = torch.device(device or ("cuda" if torch.cuda.is_available() else "cpu"))
    if device.type == "cuda" and is_distributed():
        device = torch.device("cuda", local_rank())
        torch.cuda.set_device(device)
    return device


def init_from_env(device=None) -> bool:
    """Join the process group torchrun describes when ``WORLD_SIZE > 1``; returns whether this is a distributed run.

    The backend follows the device (:func:`backend_for`; default device: CUDA when available).
    ``WORLD_SIZE`` unset or 1 leaves everything single-process. Calling it again is harmless.

    Raises:
        ValueError: ``WORLD_SIZE``/``RANK`` are not integers, or the rank is outside the world.

    Example:
        >>> init_from_env("cpu") if os.environ.get("WORLD_SIZE", "1") == "1" else False
        False
    """
    try:
        world = int(os.environ.get("WORLD_SIZE", "1"))
        rank_ = int(os.environ.get("RANK", "0"))
    except ValueError:
        raise ValueError(f"WORLD_SIZE and RANK must be integers, got {os.environ.get('WORLD_SIZE')!r}, "
                         f"{os.environ.get('RANK')!r}") from None
    if world <= 1:
        return False
    if not 0 <= rank_ < world:
        raise ValueError(f"RANK {rank_} is outside a world of {world}")
    if dist.is_initialized():
        return is_distributed()
    device = torch.device(device or ("cuda" if torch.cuda.is_available() else "cpu"))
    backend = backend_for(device)
    if backend == "nccl":
        torch.cuda.set_device(int(os.environ.get("LOCAL_RANK", "0")))
    dist.init_process_group(backend=backend)
    return True


@contextlib.contextmanager
def session(device=None):
    """Run the body as one rank of torchrun's process group (if there is one) and leave it afterwards.

    Yields whether the run is distributed. A group that already existed is left alone.

    Example:
        >>> with session("cpu") as distributed:
        ...     distributed or os.environ.get("WORLD_SIZE", "1") != "1"
        False
    """
    was = dist.is_available() and dist.is_initialized()
    started = init_from_env(device)
    try:
        yield started
    finally:
        if started and not was and dist.is_initialized():
            dist.destroy_process_group()


def rank_seed(seed: int, rank_: Optional[int] = None, step: int = 0) -> int:
    """The seed of ``rank``'s ray generator: ``seed + rank`` for a fresh run (rank 0 draws what a single
    process draws), and a hash of ``(seed, step, rank)`` for a run resumed at ``step`` whose per-rank
    generator states cannot be restored (another world size).

    Example:
        >>> rank_seed(7, 0), rank_seed(7, 3), rank_seed(7, 1, step=100) == rank_seed(7, 1, step=100) != rank_seed(7, 2, step=100)
        (7, 10, True)
    """
    r = rank() if rank_ is None else int(rank_)
    if step == 0:
        return int(seed) + r
    digest = hashlib.sha256(f"toolkit:{int(seed)}:{int(step)}:{r}".encode()).digest()
    return int.from_bytes(digest[:8], "little") & (2 ** 63 - 1)


def broadcast_module(module: torch.nn.Module, src: int = 0) -> None:
    """Copy rank ``src``'s parameters and buffers into every rank's ``module`` (in place; no-op in a single process).

    Example:
        >>> m = torch.nn.Linear(2, 1); before = m.weight.clone()
        >>> broadcast_module(m); torch.equal(m.weight, before)
        True
    """
    if not is_distributed():
        return
    with torch.no_grad():
        for t in list(module.parameters()) + list(module.buffers()):
            if t.dtype == torch.bool:  # gloo and NCCL reduce numbers: send booleans as bytes
                tmp = t.to(torch.uint8)
                dist.broadcast(tmp, src)
                t.copy_(tmp.bool())
            else:
                dist.broadcast(t.data, src)


def _object_device() -> torch.device:
    if dist.get_backend() == "nccl":
        return torch.device("cuda", torch.cuda.current_device())
    return torch.device("cpu")


def broadcast_object(obj=None, src: int = 0):
    """Rank ``src``'s ``obj`` (any picklable object) on every rank; ``obj`` itself in a single process.

    Example:
        >>> broadcast_object({"step": 3})
        {'step': 3}
    """
    if not is_distributed():
        return obj
    box = [obj]
    dist.broadcast_object_list(box, src, device=_object_device())
    return box[0]


def broadcast_floats(*values: float, src: int = 0) -> tuple:
    """Rank ``src``'s numbers on every rank, as floats (one small broadcast).

    Used each training step for rank 0's clock, so a time budget ends on the same step everywhere.

    Example:
        >>> broadcast_floats(1.5, 0.0)
        (1.5, 0.0)
    """
    if not is_distributed():
        return tuple(float(v) for v in values)
    t = torch.tensor(values, dtype=torch.float64, device=_object_device())
    dist.broadcast(t, src)
    return tuple(t.tolist())


def all_mean(*values: float) -> tuple:
    """The mean over ranks of each number (one small all-reduce); the numbers themselves in a single process.

    Example:
        >>> all_mean(2.0, 4.0)
        (2.0, 4.0)
    """
    if not is_distributed():
        return tuple(float(v) for v in values)
    t = torch.tensor(values, dtype=torch.float64, device=_object_device())
    dist.all_reduce(t)
    return tuple((t / world_size()).tolist())


class GradientAllReduce:
    """Average the gradients of ``params`` over all ranks: flattened buckets, one all-reduce each.

    Call it after ``loss.backward()`` and before ``optimizer.step()``. Gradients are packed per
    dtype and device into buckets of at most ``bucket_mb`` MiB (a tensor larger than that is a
    bucket of its own), summed with ``all_reduce`` and divided by the world size. A parameter
    without a gradient on this rank contributes zeros; one without a gradient on *every* rank keeps
    ``grad = None`` (so Adam skips it, as it would in one process): a presence flag per parameter
    travels in the first bucket.

    Attributes ``bytes_per_step`` (what one call hands to all-reduce, flags included) and
    ``seconds`` (wall clock spent in the calls so far) are there for cost accounting.

    Example:
        >>> lin = torch.nn.Linear(3, 2)
        >>> lin(torch.ones(1, 3)).sum().backward()
        >>> reduce = GradientAllReduce(lin.parameters())
        >>> g = lin.weight.grad.clone(); reduce(); torch.equal(lin.weight.grad, g), reduce.bytes_per_step
        (True, 40)
    """

    def __init__(self, params: Iterable[torch.nn.Parameter], bucket_mb: float = 25.0):
        if not bucket_mb > 0:
            raise ValueError(f"bucket_mb must be positive, got {bucket_mb}")
        self.params = [p for p in params if p.requires_grad]
        limit = int(bucket_mb * 2 ** 20)
        self.buckets: list[list[torch.nn.Parameter]] = []
        open_: dict = {}
        for p in self.params:
            key = (p.dtype, p.device)
            b = open_.get(key)
            nbytes = p.numel() * p.element_size()
            if b is None or sum(q.numel() * q.element_size() for q in b) + nbytes > limit:
                b = []
                self.buckets.append(b)
                open_[key] = b
            b.append(p)
        flag_bytes = len(self.params) * (self.buckets[0][0].element_size() if self.buckets else 4)
        self.bytes_per_step = sum(p.numel() * p.element_size() for p in self.params) + flag_bytes
        self.seconds = 0.0
        self.calls = 0

    def __call__(self) -> None:
        import time

        t0 = time.perf_counter()
        world = world_size()
        if world > 1 and self.params:
            for i, bucket in enumerate(self.buckets):
                ref = bucket[0]
                parts = [p.grad.reshape(-1) if p.grad is not None else torch.zeros(p.numel(), dtype=p.dtype, device=p.device)
                         for p in bucket]
                if i == 0:  # presence flags of every parameter
                    parts.append(torch.tensor([p.grad is not None for p in self.params], dtype=ref.dtype, device=ref.device))
                flat = torch.cat(parts)
                dist.all_reduce(flat)
                flat /= world
                offset = 0
                for p in bucket:
                    n = p.numel()
                    g = flat[offset:offset + n].view_as(p)
                    if p.grad is None:
                        p.grad = g.clone()
                    else:
                        p.grad.copy_(g)
                    offset += n
                if i == 0:
                    present = flat[offset:] > 0
            for p, ok in zip(self.params, present.tolist()):
                if not ok:
                    p.grad = None
        self.seconds += time.perf_counter() - t0
        self.calls += 1


def shard(n: int, rank_: Optional[int] = None, world: Optional[int] = None) -> list:
    """The indices among ``range(n)`` that rank ``rank`` handles: ``rank, rank + world, ...`` (round robin,
    so ranks of a long orbit get frames of similar cost).

    Example:
        >>> shard(7, 0, 3), shard(7, 2, 3), shard(5)
        ([0, 3, 6], [2, 5], [0, 1, 2, 3, 4])
    """
    r = rank() if rank_ is None else rank_
    w = world_size() if world is None else world
    if not (w >= 1 and 0 <= r < w):
        raise ValueError(f"need 0 <= rank < world, got rank {r} of {w}")
    return list(range(r, n, w))


def gather_objects(obj) -> Optional[list]:
    """Every rank's ``obj`` as a list by rank on rank 0 (``None`` elsewhere); ``[obj]`` in a single process.

    Example:
        >>> gather_objects({"a": 1})
        [{'a': 1}]
    """
    if not is_distributed():
        return [obj]
    out = [None] * world_size() if is_main() else None
    dist.gather_object(obj, out, dst=0)
    return out


def gather_to_main(n: int, items: Sequence) -> Optional[list]:
    """Put the per-index results of :func:`shard` back in order on rank 0: ``items`` are this rank's results
    for ``shard(n)``, in that order. Returns the ``n`` results on rank 0, ``None`` on the others.

    Example:
        >>> gather_to_main(3, ["a", "b", "c"])
        ['a', 'b', 'c']
    """
    mine = shard(n)
    if len(items) != len(mine):
        raise ValueError(f"rank {rank()} handles {len(mine)} of {n} items but gave {len(items)}")
    parts = gather_objects(list(items))
    if parts is None:
        return None
    ordered: list = [None] * n
    for r, part in enumerate(parts):
        for i, item in zip(shard(n, r, len(parts)), part):
            ordered[i] = item
    return ordered
