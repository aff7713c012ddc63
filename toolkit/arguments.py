"""Parsers for command-line values shared by every command module (they raise :class:`ToolkitError`)."""

from __future__ import annotations

from .errors import ToolkitError

__all__ = ["parse_floats"]


def parse_floats(text: str, n: int, name: str) -> list:
    """``n`` comma-separated numbers from a command-line value, or a :class:`ToolkitError` naming the flag.

    Example:
        >>> parse_floats("1,0.5,0", 3, "--background")
        [1.0, 0.5, 0.0]
    """
    try:
        vals = [float(v) for v in str(text).split(",")]
    except ValueError:
        raise ToolkitError(f"{name} must be {n} comma-separated numbers, got {text!r}") from None
    if len(vals) != n:
        raise ToolkitError(f"{name} must be {n} comma-separated numbers, got {text!r}")
    return vals
