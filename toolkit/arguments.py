"""Command-line values and places shared by every command module.

* :class:`ToolkitArgumentParser`: an ``argparse`` parser whose usage errors are one
  ``error: ...`` line on stderr (exit 2), like every other user error of the ``toolkit`` command;
* ``type=`` callables with ranges (:func:`positive_int`, :func:`nonnegative_int`,
  :func:`positive_float`, :func:`nonnegative_float`, :func:`finite_float`, :func:`fraction`,
  :func:`unit_interval_floats`, :func:`positive_ints`, ...) that raise
  ``argparse.ArgumentTypeError``, so argparse names the flag in the message;
* :func:`check_output_file` and :func:`check_output_dir`: run before any work, they refuse an
  output that is empty, of the wrong kind, not writable, or one of the command's inputs;
* :func:`parse_floats` for values parsed after argparse (raises :class:`ToolkitError`).
"""

from __future__ import annotations

import argparse
import math
import os
import re
from pathlib import Path
from typing import Iterable, Sequence

from .errors import ToolkitError

__all__ = [
    "ToolkitArgumentParser", "parse_floats", "positive_int", "nonnegative_int", "seed_int", "positive_float",
    "nonnegative_float", "finite_float", "fraction", "unit_float", "unit_interval_floats", "finite_floats",
    "positive_ints", "int_at_least", "int_in_range", "float_at_most", "check_output_file", "check_output_dir", "one_line",
]

MAX_SEED = 2 ** 63 - 1


def one_line(message) -> str:
    """``message`` with its whitespace (newlines included) collapsed, for a one-line error.

    Example:
        >>> one_line("cannot read\\n  the file ")
        'cannot read the file'
    """
    return " ".join(str(message).split())


class ToolkitArgumentParser(argparse.ArgumentParser):
    """An ``ArgumentParser`` that reports a usage error as one line, ``error: <message>``, and exits 2.

    Used for the root parser and (through ``parser_class``) every subcommand's parser.

    Example:
        >>> p = ToolkitArgumentParser(prog="toolkit")
        >>> _ = p.add_argument("--steps", type=positive_int)
        >>> import contextlib, io
        >>> err = io.StringIO()
        >>> with contextlib.redirect_stderr(err):
        ...     try:
        ...         p.parse_args(["--steps", "-1"])
        ...     except SystemExit as e:
        ...         print(e.code)
        2
        >>> err.getvalue()
        'error: argument --steps: must be a positive integer, got -1\\n'
    """

    def __init__(self, *args, **kwargs):
        super().__init__(*args, **kwargs)
        # a value such as -1e16 or -inf is a (bad) number, not an unknown option
        self._negative_number_matcher = re.compile(r"^-(\d+\.?\d*|\.\d+)([eE][+-]?\d+)?$|^-(inf|infinity|nan)$", re.IGNORECASE)

    def error(self, message):
        """Print ``error: <message>`` on one line on stderr and exit with status 2 (see the class example)."""
        self.exit(2, "error: " + one_line(message) + "\n")


def _number(text, kind, what):
    text = str(text).strip()
    try:
        value = int(text) if kind is int else float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"must be {what}, got {text!r}") from None
    if kind is float and not math.isfinite(value):
        raise argparse.ArgumentTypeError(f"must be {what}, got {text}")
    return value


def _float_where(text, what: str, ok) -> float:
    """A finite number for which ``ok(value)`` holds, else ``must be <what>, got <value>``."""
    value = _number(text, float, what)
    if not ok(value):
        raise argparse.ArgumentTypeError(f"must be {what}, got {value:g}")
    return value


def int_at_least(low: int, what: str | None = None):
    """A ``type=`` callable: an integer >= ``low``.

    Example:
        >>> int_at_least(8)("16"), int_at_least(8).__name__
        (16, 'integer >= 8')
    """
    what = what or f"an integer >= {low}"

    def parse(text):
        value = _number(text, int, what)
        if value < low:
            raise argparse.ArgumentTypeError(f"must be {what}, got {value}")
        return value

    parse.__name__ = what.replace("an ", "").replace("a ", "")
    return parse


def int_in_range(low: int, high: int):
    """A ``type=`` callable: an integer in ``[low, high]``.

    Example:
        >>> int_in_range(2, 2048)("256"), int_in_range(2, 2048).__name__
        (256, 'integer in [2, 2048]')
    """
    what = f"an integer in [{low}, {high}]"

    def parse(text):
        value = int_at_least(low, what)(text)
        if value > high:
            raise argparse.ArgumentTypeError(f"must be {what}, got {value}")
        return value

    parse.__name__ = what.replace("an ", "")
    return parse


def positive_int(text) -> int:
    """An integer >= 1 (``type=`` for argparse).

    Example:
        >>> positive_int("3")
        3
        >>> positive_int("0")
        Traceback (most recent call last):
        ...
        argparse.ArgumentTypeError: must be a positive integer, got 0
    """
    return int_at_least(1, "a positive integer")(text)


def nonnegative_int(text) -> int:
    """An integer >= 0.

    Example:
        >>> nonnegative_int("0")
        0
    """
    return int_at_least(0, "a non-negative integer")(text)


def seed_int(text) -> int:
    """A random seed: an integer in ``[0, 2**63 - 1]``.

    Example:
        >>> seed_int("7")
        7
    """
    value = nonnegative_int(text)
    if value > MAX_SEED:
        raise argparse.ArgumentTypeError(f"must be an integer in [0, 2**63 - 1], got {value}")
    return value


def finite_float(text) -> float:
    """Any finite number (no NaN, no inf).

    Example:
        >>> finite_float("-2.5")
        -2.5
        >>> finite_float("nan")
        Traceback (most recent call last):
        ...
        argparse.ArgumentTypeError: must be a finite number, got nan
    """
    return _number(text, float, "a finite number")


def positive_float(text) -> float:
    """A finite number > 0.

    Example:
        >>> positive_float("1e-3")
        0.001
    """
    return _float_where(text, "a positive number", lambda v: v > 0)


def nonnegative_float(text) -> float:
    """A finite number >= 0.

    Example:
        >>> nonnegative_float("0")
        0.0
    """
    return _float_where(text, "a non-negative number", lambda v: v >= 0)


def unit_float(text) -> float:
    """A number in ``[0, 1]``.

    Example:
        >>> unit_float("0.3")
        0.3
    """
    return _float_where(text, "a number in [0, 1]", lambda v: 0 <= v <= 1)


def fraction(text) -> float:
    """A number in ``[0, 1)``.

    Example:
        >>> fraction("0.1")
        0.1
    """
    return _float_where(text, "a number in [0, 1)", lambda v: 0 <= v < 1)


def float_at_most(high: float, low_exclusive: float = 0.0):
    """A ``type=`` callable: a number in ``(low_exclusive, high]``.

    Example:
        >>> float_at_most(16)("0.5")
        0.5
    """
    what = f"a number in ({low_exclusive:g}, {high:g}]"

    def parse(text):
        return _float_where(text, what, lambda v: low_exclusive < v <= high)

    parse.__name__ = what
    return parse


def _numbers(n, kind, what, check=None):
    def parse(text):
        parts = str(text).split(",")
        try:
            values = [(int if kind is int else float)(v) for v in parts]
        except ValueError:
            values = None
        if values is None or len(values) != n or (kind is float and not all(math.isfinite(v) for v in values)) \
                or (check is not None and not all(check(v) for v in values)):
            raise argparse.ArgumentTypeError(f"must be {what}, got {text!r}")
        return values

    parse.__name__ = what
    return parse


def unit_interval_floats(n: int):
    """A ``type=`` callable: ``n`` comma-separated numbers in ``[0, 1]`` (a colour: ``n=3``).

    Example:
        >>> unit_interval_floats(3)("1,0.5,0")
        [1.0, 0.5, 0.0]
        >>> unit_interval_floats(3)("5,-3,2")
        Traceback (most recent call last):
        ...
        argparse.ArgumentTypeError: must be 3 comma-separated numbers in [0, 1], got '5,-3,2'
    """
    return _numbers(n, float, f"{n} comma-separated numbers in [0, 1]", lambda v: 0 <= v <= 1)


def finite_floats(n: int):
    """A ``type=`` callable: ``n`` comma-separated finite numbers.

    Example:
        >>> finite_floats(3)("0,0,0.1")
        [0.0, 0.0, 0.1]
    """
    return _numbers(n, float, f"{n} comma-separated finite numbers")


def positive_ints(n: int | None = None):
    """A ``type=`` callable: ``n`` (or, with ``None``, one or more) comma-separated positive integers.

    Example:
        >>> positive_ints(2)("1200,900"), positive_ints()("1,100,500")
        ([1200, 900], [1, 100, 500])
    """
    if n is not None:
        return _numbers(n, int, f"{n} comma-separated positive integers", lambda v: v >= 1)
    what = "comma-separated positive integers"

    def parse(text):
        parts = [p for p in str(text).split(",") if p.strip()]
        try:
            values = [int(p) for p in parts]
        except ValueError:
            values = None
        if not values or not all(v >= 1 for v in values):
            raise argparse.ArgumentTypeError(f"must be {what}, got {text!r}")
        return values

    parse.__name__ = what
    return parse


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
    if len(vals) != n or not all(math.isfinite(v) for v in vals):
        raise ToolkitError(f"{name} must be {n} comma-separated finite numbers, got {text!r}")
    return vals


# ------------------------------------------------------------------------------------- outputs
def _same(a: Path, b: Path) -> bool:
    try:
        return a.exists() and b.exists() and os.path.samefile(a, b)
    except OSError:
        return False


def _inside(child: Path, folder: Path) -> bool:
    try:
        return child.resolve().is_relative_to(folder.resolve())
    except OSError:
        return False


def _check_place(path: Path, name: str) -> None:
    """The nearest existing folder above ``path`` is a folder we may write to."""
    parent = path.parent
    while not parent.exists():
        if parent == parent.parent:
            break
        parent = parent.parent
    if not parent.is_dir():
        raise ToolkitError(f"{name} {path}: {parent} is a file, not a folder")
    if not os.access(parent, os.W_OK | os.X_OK):
        raise ToolkitError(f"{name} {path}: the folder {parent} is not writable")


def _as_path(path, name: str) -> Path:
    if path is None or not str(path).strip():
        raise ToolkitError(f"{name} must name a file or folder, got an empty path")
    return Path(path)


def check_output_file(path, suffixes: Sequence[str], inputs: Iterable = (), name: str = "--out",
                      reads: Sequence[str] = (), picks_format: bool = False) -> Path:
    """Check, before any work, that ``path`` can take a new file: its suffix is one of ``suffixes``,
    it is not a folder, its folder is writable, and it is none of ``inputs`` (files or folders;
    inside an input folder only if its suffix is not among ``reads``, the suffixes that folder's
    files are read by). With ``picks_format``, the suffix chooses the file's format among
    ``suffixes``, and a wrong one is refused in those words.

    Raises:
        ToolkitError: naming ``name`` and what is wrong.

    Example:
        >>> import tempfile, os
        >>> d = tempfile.mkdtemp(); photo = os.path.join(d, "IMG_1.jpg"); _ = open(photo, "w").write("x")
        >>> check_output_file(os.path.join(d, "camera.json"), (".json",), [d], reads=(".jpg",)).name
        'camera.json'
        >>> check_output_file(photo, (".json",), [d])
        Traceback (most recent call last):
        ...
        toolkit.errors.ToolkitError: --out ... must end in .json, got 'IMG_1.jpg'
        >>> check_output_file("mesh.xyz", (".ply", ".obj"), picks_format=True)
        Traceback (most recent call last):
        ...
        toolkit.errors.ToolkitError: --out mesh.xyz: the extension picks the format, one of .ply, .obj
    """
    path = _as_path(path, name)
    if path.suffix.lower() not in tuple(s.lower() for s in suffixes):
        if picks_format:
            raise ToolkitError(f"{name} {path}: the extension picks the format, one of {', '.join(suffixes)}")
        raise ToolkitError(f"{name} {path} must end in {' or '.join(suffixes)}, got {path.name!r}")
    if path.is_dir():
        raise ToolkitError(f"{name} {path} is a folder; give a file name ending in {' or '.join(suffixes)}")
    for item in inputs:
        if item is None or not str(item).strip():
            continue
        item = Path(item)
        if _same(path, item):
            raise ToolkitError(f"{name} {path} is one of the inputs; write the output to another file")
        if item.is_dir() and _inside(path, item) and (not reads or path.suffix.lower() in reads):
            raise ToolkitError(f"{name} {path} lies inside the input folder {item}, where it would be read as an input")
    if path.exists() and not os.access(path, os.W_OK):
        raise ToolkitError(f"{name} {path} exists and is not writable")
    _check_place(path, name)
    return path


def check_output_dir(path, inputs: Iterable = (), name: str = "--out") -> Path:
    """Check, before any work, that ``path`` can be an output folder: not empty, not a file,
    writable (or creatable), and not one of ``inputs``.

    Raises:
        ToolkitError: naming ``name`` and what is wrong.

    Example:
        >>> import tempfile, os
        >>> d = tempfile.mkdtemp()
        >>> check_output_dir(os.path.join(d, "run")).name
        'run'
        >>> check_output_dir("")
        Traceback (most recent call last):
        ...
        toolkit.errors.ToolkitError: --out must name a file or folder, got an empty path
    """
    path = _as_path(path, name)
    if path.exists() and not path.is_dir():
        raise ToolkitError(f"{name} {path} is a file; give a folder")
    for item in inputs:
        if item is not None and str(item).strip() and _same(path, Path(item)):
            raise ToolkitError(f"{name} {path} is one of the inputs; write the outputs to another folder")
    if path.is_dir():
        if not os.access(path, os.W_OK | os.X_OK):
            raise ToolkitError(f"{name} {path} is not writable")
    else:
        _check_place(path, name)
    return path

