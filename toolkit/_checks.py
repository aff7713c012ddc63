"""Input checks shared by the library: each raises a ``ValueError`` that names the argument.

They run before any work, so a bad call fails fast with a message instead of a shape error deep
inside a matrix product. Shape and type checks are free; *value* checks (NaN/inf, rigid poses,
``near <= far``) read tensor values, which on a GPU is a host sync per call. Like kornia's
checks they can be switched off where the inputs are known good (a hot loop over validated data):
``with toolkit.value_checks(False): ...``, or ``TOOLKIT_VALUE_CHECKS=0`` in the environment.
"""

from __future__ import annotations

import contextlib
import math
import os
from typing import Sequence

import torch

_VALUE_CHECKS = os.environ.get("TOOLKIT_VALUE_CHECKS", "1") != "0"


def value_checks_enabled() -> bool:
    """Whether value checks (those that read tensor values) run; see :func:`value_checks`."""
    return _VALUE_CHECKS


@contextlib.contextmanager
def value_checks(enabled: bool):
    """Turn the value checks on or off inside a ``with`` block (shape checks always run).

    >>> with value_checks(False):
    ...     check_finite("x", torch.tensor([float("nan")])).shape   # not read, so no error
    torch.Size([1])
    """
    global _VALUE_CHECKS
    previous, _VALUE_CHECKS = _VALUE_CHECKS, bool(enabled)
    try:
        yield
    finally:
        _VALUE_CHECKS = previous


def check_tensor(name: str, x, ndim_min: int | None = None) -> torch.Tensor:
    """Raise ``TypeError`` unless ``x`` is a tensor (with at least ``ndim_min`` dimensions)."""
    if not isinstance(x, torch.Tensor):
        raise TypeError(f"{name} must be a torch.Tensor, got {type(x).__name__}")
    if ndim_min is not None and x.ndim < ndim_min:
        raise ValueError(f"{name} must have at least {ndim_min} dimensions, got shape {tuple(x.shape)}")
    return x


def check_last_dims(name: str, x: torch.Tensor, dims: Sequence[int]) -> torch.Tensor:
    """Raise ``ValueError`` unless the trailing dimensions of ``x`` equal ``dims``.

    >>> check_last_dims("uv", torch.zeros(5, 2), (2,)).shape
    torch.Size([5, 2])
    """
    check_tensor(name, x)
    dims = tuple(dims)
    if x.ndim < len(dims) or tuple(x.shape[x.ndim - len(dims):]) != dims:
        want = "(..., " + ", ".join(str(d) for d in dims) + ")"
        raise ValueError(f"{name} must have shape {want}, got {tuple(x.shape)}")
    return x


def check_finite(name: str, x: torch.Tensor) -> torch.Tensor:
    """Raise ``ValueError`` if ``x`` holds NaN or inf (a value check)."""
    if _VALUE_CHECKS and x.is_floating_point() and not bool(torch.isfinite(x).all()):
        raise ValueError(f"{name} holds NaN or inf values")
    return x


def check_rigid(name: str, T: torch.Tensor, atol: float = 1e-3) -> torch.Tensor:
    """Raise ``ValueError`` unless every ``(..., 4, 4)`` matrix in ``T`` is a rigid transform.

    Rigid means: finite, last row ``[0, 0, 0, 1]``, rotation block orthonormal with determinant +1
    (to within ``atol``).

    >>> check_rigid("c2w", torch.eye(4)).shape
    torch.Size([4, 4])
    >>> check_rigid("c2w", 2 * torch.eye(4))
    Traceback (most recent call last):
    ...
    ValueError: c2w is not a rigid transform: last row must be [0, 0, 0, 1]
    """
    check_last_dims(name, T, (4, 4))
    if not _VALUE_CHECKS:
        return T
    check_finite(name, T)
    Td = T.detach().to(torch.float64)
    bottom = torch.tensor([0.0, 0.0, 0.0, 1.0], dtype=torch.float64, device=T.device)
    if not torch.allclose(Td[..., 3, :], bottom.expand_as(Td[..., 3, :]), atol=atol):
        raise ValueError(f"{name} is not a rigid transform: last row must be [0, 0, 0, 1]")
    R = Td[..., :3, :3]
    eye = torch.eye(3, dtype=torch.float64, device=T.device)
    err = (R.transpose(-1, -2) @ R - eye).abs().amax() if R.numel() else torch.tensor(0.0)
    if float(err) > atol:
        raise ValueError(
            f"{name} is not a rigid transform: its rotation block is not orthonormal "
            f"(max |R^T R - I| = {float(err):.3g}); scaled or sheared poses are not supported"
        )
    if R.numel() and bool((torch.linalg.det(R) < 0).any()):
        raise ValueError(f"{name} is not a rigid transform: its rotation block is a reflection (det < 0)")
    return T


def check_nonnegative_int(name: str, value) -> int:
    """Raise ``ValueError`` unless ``value`` is an integer >= 0."""
    if isinstance(value, bool) or not isinstance(value, int) or value < 0:
        raise ValueError(f"{name} must be a non-negative integer, got {value!r}")
    return value


def check_positive_int(name: str, value) -> int:
    """Raise ``ValueError`` unless ``value`` is an integer >= 1."""
    if isinstance(value, bool) or not isinstance(value, int) or value < 1:
        raise ValueError(f"{name} must be a positive integer, got {value!r}")
    return value


def check_positive_number(name: str, value) -> float:
    """Raise ``ValueError`` unless ``value`` is a finite number > 0; returns it as a float."""
    try:
        number = float(value)
    except (TypeError, ValueError):
        number = float("nan")
    if not (math.isfinite(number) and number > 0):
        raise ValueError(f"{name} must be a number > 0, got {value!r}")
    return number


def check_aabb(aabb, name: str = "aabb") -> torch.Tensor:
    """A ``(6,)`` float32 box ``[xmin, ymin, zmin, xmax, ymax, zmax]`` from a list or tensor, checked.

    >>> check_aabb([-1, -1, -1, 1, 1, 1])
    tensor([-1., -1., -1.,  1.,  1.,  1.])
    """
    try:
        box = torch.as_tensor(aabb, dtype=torch.float32).flatten()
    except (TypeError, ValueError, RuntimeError):
        box = None
    if box is None or box.shape != (6,) or not bool(torch.isfinite(box).all()) or bool((box[3:] <= box[:3]).any()):
        raise ValueError(f"{name} must be 6 finite numbers [xmin, ymin, zmin, xmax, ymax, zmax] with max > min, got {aabb!r}")
    return box


def check_int_at_least(name: str, value, low: int) -> int:
    """Raise ``ValueError`` unless ``value`` is an integer >= ``low``.

    >>> check_int_at_least("width", 3, 8)
    Traceback (most recent call last):
    ...
    ValueError: width must be an integer >= 8, got 3
    """
    if isinstance(value, bool) or not isinstance(value, int) or value < low:
        raise ValueError(f"{name} must be an integer >= {low}, got {value!r}")
    return value


def check_in_interval(name: str, value, low: float, high: float = math.inf, closed: str = "left") -> float:
    """Raise ``ValueError`` unless ``value`` is a number in the interval from ``low`` to ``high``;
    ``closed`` names the ends that belong to it: ``"left"`` (``[low, high)``), ``"right"``,
    ``"both"`` or ``"neither"``. Returns the value as a float.

    >>> check_in_interval("val_fraction", 0.2, 0.0, 1.0)
    0.2
    >>> check_in_interval("val_fraction", 1.0, 0.0, 1.0)
    Traceback (most recent call last):
    ...
    ValueError: val_fraction must lie in [0, 1), got 1.0
    >>> check_in_interval("oversample", 0.5, 1.0)
    Traceback (most recent call last):
    ...
    ValueError: oversample must be >= 1, got 0.5
    """
    if closed not in ("left", "right", "both", "neither"):
        raise ValueError(f"closed must be 'left', 'right', 'both' or 'neither', got {closed!r}")
    low_in, high_in = closed in ("left", "both"), closed in ("right", "both")
    try:
        number = float(value)
    except (TypeError, ValueError):
        number = math.nan
    above = number >= low if low_in else number > low
    below = number <= high if high_in else number < high
    if not (above and below):
        if math.isinf(high):
            want = f"be {'>=' if low_in else '>'} {low:g}"
        else:
            want = f"lie in {'[' if low_in else '('}{low:g}, {high:g}{']' if high_in else ')'}"
        raise ValueError(f"{name} must {want}, got {value!r}")
    return number


def check_dict(name: str, value, keys: Sequence[str] = (), non_empty: bool = False, what: str = "a dict") -> dict:
    """Raise ``ValueError`` unless ``value`` is a dict holding every key of ``keys`` (and, with
    ``non_empty``, at least one entry); ``what`` words the dict the message asks for.

    >>> check_dict("camera", {"K": 1}, ("K", "dist", "image_size"))
    Traceback (most recent call last):
    ...
    ValueError: camera must be a dict with K, dist and image_size (missing dist, image_size)
    """
    keys = list(keys)
    listed = ", ".join(keys[:-1]) + " and " + keys[-1] if len(keys) > 1 else "".join(keys)
    want = f"{what} with {listed}" if keys else what
    if not isinstance(value, dict):
        raise ValueError(f"{name} must be {want}, got {type(value).__name__}")
    missing = [k for k in keys if k not in value]
    if missing:
        raise ValueError(f"{name} must be {want} (missing {', '.join(missing)})")
    if non_empty and not value:
        raise ValueError(f"{name} must be {want}, got an empty dict")
    return value


def check_not_empty(name: str, items, why: str):
    """Raise ``ValueError(f"{name}: {why}")`` when ``items`` (a sequence or array) holds nothing.

    >>> check_not_empty("photos", [], "no image files given")
    Traceback (most recent call last):
    ...
    ValueError: photos: no image files given
    """
    if len(items) == 0:
        raise ValueError(f"{name}: {why}")
    return items


def check_array_shape(name: str, x, shape: Sequence):
    """Raise ``ValueError`` unless the array ``x`` has ``shape``, where a string entry (``"N"``)
    stands for any size. Returns ``x``.

    >>> import numpy as np
    >>> check_array_shape("c2ws", np.zeros((2, 4, 4)), ("N", 4, 4)).shape
    (2, 4, 4)
    >>> check_array_shape("K", np.eye(4), (3, 3))
    Traceback (most recent call last):
    ...
    ValueError: K must have shape (3, 3), got (4, 4)
    """
    got = tuple(getattr(x, "shape", ()))
    if len(got) != len(shape) or any(not isinstance(w, str) and g != w for g, w in zip(got, shape)):
        raise ValueError(f"{name} must have shape ({', '.join(str(w) for w in shape)}), got {got}")
    return x
