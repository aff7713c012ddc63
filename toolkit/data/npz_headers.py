"""What an ``.npz`` file declares, read without loading it: each member's ``.npy`` header (shape,
dtype) and its sizes in the zip, so that an archive too large for the machine, a zip bomb or a
truncated member is refused before a byte of its data is decompressed (:func:`check_npz_sizes`).

An ``.npz`` is a zip of ``.npy`` files; a member's header is its first few hundred bytes, read here
through :mod:`numpy.lib.format` from the member's stream (only those bytes are inflated).
"""

from __future__ import annotations

import math
import zipfile
import zlib
from dataclasses import dataclass
from pathlib import Path
from typing import Optional

import numpy as np
from numpy.lib import format as npy_format

from ..errors import ToolkitError
from .. import memory
from ..memory import check_fits, format_bytes

__all__ = ["NpzMember", "npz_members", "check_npz_sizes", "MAX_INFLATION", "INFLATION_MIN_BYTES"]

# A compressed member may inflate at most this many times its packed size. Photographs deflate to
# near their raw size and renders on a plain background to a fraction of it, well inside this ratio;
# deflate's own ceiling (about a thousand to one) is reached only by data of one repeated value.
MAX_INFLATION = 100
INFLATION_MIN_BYTES = 64 * 2 ** 20  # smaller members are not checked for their ratio: they fit anyway


@dataclass(frozen=True)
class NpzMember:
    """One member of an ``.npz``: its key, the shape and dtype its header declares (``None`` for a
    member that is not an ``.npy`` array), its header's length and its sizes in the zip.

    Example:
        >>> m = NpzMember("images_train", (600, 256, 256, 3), np.dtype("uint8"), 128, 118_000_000, 122_000, True)
        >>> m.nbytes, m.describe()
        (117964800, 'images_train of shape (600, 256, 256, 3) uint8')
    """

    name: str
    shape: Optional[tuple]
    dtype: Optional[np.dtype]
    header: int
    size: int  # bytes once inflated (the zip's own record, which bounds what reading it yields)
    packed: int  # bytes in the file
    compressed: bool

    @property
    def nbytes(self) -> int:
        """The bytes its data take in memory (a raw member: its inflated size)."""
        if self.shape is None:
            return self.size
        return math.prod(self.shape) * self.dtype.itemsize

    def describe(self) -> str:
        return self.name if self.shape is None else f"{self.name} of shape {self.shape} {self.dtype}"


def _header(fh) -> tuple:
    """``(shape, dtype, header length)`` of an ``.npy`` stream, ``(None, None, 0)`` if it is not one."""
    try:
        version = npy_format.read_magic(fh)
    except ValueError:
        return None, None, 0
    if version == (1, 0):
        shape, _, dtype = npy_format.read_array_header_1_0(fh)
    else:  # 2.0 and 3.0 share the layout (3.0 only allows UTF-8 field names)
        shape, _, dtype = npy_format.read_array_header_2_0(fh)
    return tuple(int(s) for s in shape), dtype, fh.tell()


def npz_members(path) -> dict:
    """Every member of the ``.npz`` at ``path`` by key (the name without ``.npy``), from the zip's
    directory and each member's ``.npy`` header; no array is loaded.

    Raises:
        ToolkitError: no such file, not a zip archive, a corrupt or unreadable header, an object
            array (pickled Python objects, which the toolkit never loads).

    Example:
        >>> import tempfile, os
        >>> p = os.path.join(tempfile.mkdtemp(), "a.npz")
        >>> np.savez_compressed(p, focal=np.float32(5), c2ws_train=np.zeros((3, 4, 4), np.float32))
        >>> m = npz_members(p)
        >>> sorted(m), m["c2ws_train"].shape, str(m["c2ws_train"].dtype), m["c2ws_train"].nbytes
        (['c2ws_train', 'focal'], (3, 4, 4), 'float32', 192)
    """
    path = Path(path)
    if not path.is_file():
        raise ToolkitError(f"no such file: {path}")
    if not zipfile.is_zipfile(path):
        raise ToolkitError(f"{path} is not an .npz file (not a zip archive of arrays)")
    out, name = {}, None
    try:
        with zipfile.ZipFile(path) as z:
            for info in z.infolist():
                if info.is_dir():
                    continue
                name = info.filename[:-4] if info.filename.endswith(".npy") else info.filename
                with z.open(info) as fh:
                    shape, dtype, header = _header(fh)
                if dtype is not None and dtype.hasobject:
                    raise ToolkitError(f"{path}: member {name!r} is an object array (pickled Python objects), "
                                       "which the toolkit does not load; store numbers only")
                out[name] = NpzMember(name, shape, dtype, header, info.file_size, info.compress_size,
                                      info.compress_type != zipfile.ZIP_STORED)
    except ValueError as e:  # a header numpy cannot parse
        raise ToolkitError(f"cannot read {path}: member {name!r} has a bad .npy header ({e})") from None
    except (OSError, zipfile.BadZipFile, EOFError, zlib.error, NotImplementedError, RuntimeError) as e:
        where = f"member {name!r}" if name else "the archive"
        raise ToolkitError(f"cannot read {path}: {where} is corrupt ({e})") from None
    return out


def _load_cost(m: NpzMember) -> int:
    """What loading ``m`` holds: its data, and for images also their float32 RGB copy."""
    if m.shape is not None and m.name.startswith("images_") and len(m.shape) >= 3:
        return m.nbytes + math.prod(m.shape[:3]) * 3 * 4
    return m.nbytes


def check_npz_sizes(path, members: dict, available: Optional[int] = None) -> int:
    """Refuse to load ``members`` (:func:`npz_members`) of ``path`` when they need more memory than
    the machine can spare (each alone, then together; images count with their float32 copy), when a
    member declares more data than it holds (truncated), or when a compressed member would inflate
    more than :data:`MAX_INFLATION` times (a zip bomb). Returns the bytes loading them takes.

    Raises:
        ToolkitError: one line naming the file, the member, its shape and the sizes.

    Example:
        >>> big = NpzMember("images_train", (600, 256, 256, 3), np.dtype("uint8"), 128, 117964928, 122_000, True)
        >>> check_npz_sizes("zeros.npz", {"images_train": big}, available=10 ** 12)
        Traceback (most recent call last):
        ...
        toolkit.errors.ToolkitError: zeros.npz: images_train of shape (600, 256, 256, 3) uint8 would inflate 122 KB to 118 MB (967 times; photos and renders stay below 100): refused as a zip bomb (save it uncompressed, with np.savez, if it is meant)
        >>> check_npz_sizes("zeros.npz", {"images_train": big}, available=200_000_000)
        Traceback (most recent call last):
        ...
        toolkit.errors.ToolkitError: zeros.npz: loading images_train of shape (600, 256, 256, 3) uint8 (with its float32 copy) needs 590 MB of memory, more than this machine can spare (200 MB available)
    """
    avail = memory.available_bytes() if available is None else int(available)
    costs = {name: _load_cost(m) for name, m in members.items()}
    for name, m in sorted(members.items(), key=lambda item: -costs[item[0]]):
        copy = " (with its float32 copy)" if costs[name] > m.nbytes else ""
        check_fits(f"{path}: loading {m.describe()}{copy}", costs[name], available=avail)
        if m.shape is not None and m.header + m.nbytes > m.size:
            raise ToolkitError(f"{path}: {m.describe()} declares {format_bytes(m.nbytes)} of data but holds "
                               f"{format_bytes(max(0, m.size - m.header))}: the file is truncated or corrupt")
        if m.compressed and m.size >= INFLATION_MIN_BYTES and m.size > MAX_INFLATION * m.packed:
            raise ToolkitError(f"{path}: {m.describe()} would inflate {format_bytes(m.packed)} to {format_bytes(m.size)} "
                               f"({m.size / max(1, m.packed):.0f} times; photos and renders stay below {MAX_INFLATION}): "
                               "refused as a zip bomb (save it uncompressed, with np.savez, if it is meant)")
    return check_fits(f"{path}: loading its arrays together", sum(costs.values()), available=avail)
