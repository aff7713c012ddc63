"""Memory: how much this machine has free, and whether a piece of work fits in it before it starts.

:func:`available_bytes` reads what the kernel says can still be allocated (``MemAvailable``, capped
by a container's cgroup limit; on a CUDA device, the free device memory). :func:`check_fits`
refuses work whose estimate exceeds a share of it (:data:`HEADROOM`: the rest is left to what no
estimate counts: Python, torch's own buffers, the page cache) with one line that names the work,
its estimate and what is available. The estimates: :func:`training_bytes` (a model's parameters,
gradients and Adam moments, counted from its config without allocating its large tensors:
:func:`big_tensors_on_meta`) and :func:`render_bytes` (a render's frame buffers and one chunk's
activations). The ``.npz`` loader checks its arrays' declared sizes here too
(:func:`toolkit.data.npz.check_npz_sizes`).
"""

from __future__ import annotations

import contextlib
import math
import os
from pathlib import Path
from typing import Optional, Sequence

import torch
from torch.overrides import TorchFunctionMode

from .errors import ToolkitError

__all__ = ["HEADROOM", "available_bytes", "format_bytes", "check_fits", "big_tensors_on_meta", "model_bytes",
           "training_bytes", "render_bytes"]

HEADROOM = 0.8  # the share of the available memory an estimate may take
META_MIN_ELEMENTS = 1 << 16  # tensors this large or larger are built on the meta device by big_tensors_on_meta
_CGROUP_FILES = (("/sys/fs/cgroup/memory.max", "/sys/fs/cgroup/memory.current"),  # cgroup v2, then v1
                 ("/sys/fs/cgroup/memory/memory.limit_in_bytes", "/sys/fs/cgroup/memory/memory.usage_in_bytes"))


def _meminfo_available(meminfo: str = "/proc/meminfo") -> Optional[int]:
    try:
        for line in Path(meminfo).read_text().splitlines():
            if line.startswith("MemAvailable:"):
                return int(line.split()[1]) * 1024
    except (OSError, ValueError, IndexError):
        pass
    return None


def _cgroup_available() -> Optional[int]:
    for limit_file, usage_file in _CGROUP_FILES:
        try:
            limit, usage = Path(limit_file).read_text().strip(), Path(usage_file).read_text().strip()
            if limit != "max":
                return max(0, int(limit) - int(usage))
        except (OSError, ValueError):
            continue
    return None


def available_bytes(device=None, meminfo: str = "/proc/meminfo") -> int:
    """The bytes that can still be allocated: on a CUDA ``device`` its free memory; else the host's
    ``MemAvailable`` (from ``meminfo``; where absent, the free physical pages from ``os.sysconf``),
    at most what a cgroup memory limit leaves.

    Example:
        >>> available_bytes() > 0
        True
    """
    device = torch.device(device) if device is not None else None
    if device is not None and device.type == "cuda":
        return int(torch.cuda.mem_get_info(device)[0])
    free = _meminfo_available(meminfo)
    if free is None:
        try:
            free = os.sysconf("SC_AVPHYS_PAGES") * os.sysconf("SC_PAGE_SIZE")
        except (ValueError, OSError, AttributeError):
            free = 0
    limit = _cgroup_available()
    return int(min(free, limit) if limit is not None and free else (free or limit or 0))


def format_bytes(n: float) -> str:
    """``n`` bytes in decimal units, three significant figures (GB from a gigabyte up).

    Example:
        >>> format_bytes(118_000_000), format_bytes(8.6e9), format_bytes(3e12), format_bytes(512)
        ('118 MB', '8.6 GB', '3000 GB', '512 B')
    """
    n = float(n)
    for unit, size in (("GB", 1e9), ("MB", 1e6), ("KB", 1e3)):
        if n >= size:
            v = n / size
            return f"{v:.3g} {unit}" if v < 1000 else f"{v:.0f} {unit}"
    return f"{n:.0f} B"


def check_fits(what: str, nbytes: int, device=None, available: Optional[int] = None) -> int:
    """Refuse ``what`` unless ``nbytes`` fit in :data:`HEADROOM` of the memory available (on
    ``device``; ``available``: that figure, known already); returns ``nbytes``.

    Raises:
        ToolkitError: one line naming ``what``, its estimate and the memory available.

    Example:
        >>> check_fits("a small array", 1000)
        1000
        >>> check_fits("images_train of shape (600, 256, 256, 3) uint8", 118_000_000, available=100_000_000)
        Traceback (most recent call last):
        ...
        toolkit.errors.ToolkitError: images_train of shape (600, 256, 256, 3) uint8 needs 118 MB of memory, more than this machine can spare (100 MB available)
    """
    avail = available_bytes(device) if available is None else int(available)
    if nbytes > HEADROOM * avail:
        where = "" if device is None or torch.device(device).type != "cuda" else f" on {device}"
        raise ToolkitError(f"{what} needs {format_bytes(nbytes)} of memory, more than this machine can spare "
                           f"({format_bytes(avail)} available{where})")
    return int(nbytes)


class _BigOnMeta(TorchFunctionMode):
    """Factory calls of at least :data:`META_MIN_ELEMENTS` elements go to the meta device."""

    FACTORIES = (torch.empty, torch.zeros, torch.ones, torch.full, torch.rand, torch.randn)

    def __torch_function__(self, func, types, args=(), kwargs=None):
        kwargs = dict(kwargs or {})
        if func in self.FACTORIES and args:
            size = args[0] if isinstance(args[0], (tuple, list, torch.Size)) else \
                [a for a in (args if func is not torch.full else args[:1]) if isinstance(a, int)]
            if math.prod(int(s) for s in size) >= META_MIN_ELEMENTS:
                kwargs["device"] = "meta"
        return func(*args, **kwargs)


@contextlib.contextmanager
def big_tensors_on_meta():
    """Inside, large tensors made by torch's factories (``empty``, ``zeros``, ``randn``...) live on
    the meta device (a shape and dtype, no storage); small ones stay real, so a constructor's own
    checks on its small inputs still run. A model built inside costs no memory but has its true
    parameter shapes.

    Example:
        >>> with big_tensors_on_meta():
        ...     layer = torch.nn.Linear(100_000, 100_000)   # 40 GB of weights as a real tensor
        >>> layer.weight.device.type, layer.weight.shape, torch.zeros(3).device.type
        ('meta', torch.Size([100000, 100000]), 'cpu')
    """
    with _BigOnMeta():
        yield


def model_bytes(cfg: dict) -> tuple:
    """``(parameter bytes, buffer bytes)`` of the model ``cfg`` builds, at its largest: a grid
    that starts coarse is counted at its final resolution. Built with :func:`big_tensors_on_meta`,
    so a model too large for the machine costs nothing to count.

    Example:
        >>> from toolkit.models import build_model
        >>> cfg = {"model": "vanilla", "width": 16, "depth": 2, "skips": [], "occupancy": False}
        >>> model_bytes(cfg)[0] == sum(p.numel() * 4 for p in build_model(cfg).parameters())
        True
        >>> model_bytes({"model": "fast", "resolution": 512})[0] > 512 ** 3 * 4 * 4   # density + RGB at 512^3
        True
    """
    from .models import build_model, model_config

    cfg = model_config(cfg["model"], **{k: v for k, v in cfg.items() if k != "model"})
    if cfg.get("coarse_resolution"):
        cfg["coarse_resolution"] = 0
    with big_tensors_on_meta():
        model = build_model(cfg)
    size = lambda ts: sum(t.numel() * t.element_size() for t in ts)  # noqa: E731
    return size(model.parameters()), size(model.buffers())


def training_bytes(cfg: dict) -> int:
    """The least memory training ``cfg``'s model takes: its parameters, their gradients and Adam's
    two moments (four copies), and its buffers (:func:`model_bytes`). The batch's activations come on
    top.

    Example:
        >>> params, buffers = model_bytes({"model": "fast", "resolution": 256})
        >>> training_bytes({"model": "fast", "resolution": 256}) == 4 * params + buffers
        True
    """
    params, buffers = model_bytes(cfg)
    return 4 * params + buffers


def _widest(model: torch.nn.Module) -> int:
    """The most channels a sample carries through ``model``: its widest linear layer or grid table."""
    widths = [m.out_features for m in model.modules() if isinstance(m, torch.nn.Linear)]
    widths += [p.shape[-1] for p in model.parameters() if p.ndim == 2 and not widths]
    return max(widths or [1])


def render_bytes(model: torch.nn.Module, frames: int, height: int, width: int, outputs: Sequence[str] = ("rgb",),
                 chunk: int = 8192) -> int:
    """What rendering ``frames`` frames of ``height`` x ``width`` with ``model`` holds at least: every
    frame of every output kept for the videos (8-bit RGB; depth also as floats and a mask until it
    is coloured) and stacked once to write them, one frame's float outputs, and one chunk's
    activations (``chunk`` rays x samples a ray x the model's widest layer, as float32).

    Example:
        >>> from toolkit.models import build_model
        >>> model = build_model({"model": "vanilla", "width": 8, "depth": 2, "skips": [], "num_samples": 4})
        >>> small = render_bytes(model, 2, 4, 4)
        >>> render_bytes(model, 60, 3200, 3200, ("rgb", "depth")) > 60 * 3200 * 3200 * 3 * 2
        True
    """
    pixels = height * width
    kept = sum(3 + (5 if k == "depth" else 0) for k in outputs)  # uint8 RGB; depth: + float32 and a mask
    stacked = 3 * pixels * frames  # np.stack of one output's frames when writing its video
    frame = pixels * 4 * (3 + 2) * 2  # rgb, depth, opacity as float32, chunks and their concatenation
    samples = sum(int(getattr(getattr(model, name, None), "num_samples", 0) or 0) for name in ("sampler", "pdf_sampler"))
    samples = max(samples, int(getattr(model, "num_samples", 0) or 0), 1)  # the fine pass: coarse + fine samples
    activations = min(chunk, pixels) * samples * _widest(model) * 4
    return kept * pixels * frames + stacked + frame + activations
