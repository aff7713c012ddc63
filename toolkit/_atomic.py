"""Atomic file writes: write to a temporary file beside the target, then rename over it.

A reader (or a run killed mid-write) never sees half a file: the target is either the old file or
the complete new one. Every output the toolkit writes goes through :func:`atomic_path` (or
:func:`atomic_open`, :func:`write_image`); appended logs (``metrics.csv``, ``cameras.csv``) through
:func:`append_row`, a whole row in one write.

A write that fails for a reason of the disk (full, over quota, read-only, its folder removed) raises
:class:`WriteError`, an ``OSError`` naming the target rather than its temporary file, and
:func:`write_failure` says it in words (the ``toolkit`` command prints it as its one error line).
"""

from __future__ import annotations

import contextlib
import csv
import errno
import io
import os
import re
import tempfile
from pathlib import Path
from typing import Optional, Sequence

__all__ = ["TEMP_SUFFIX", "WriteError", "current_umask", "atomic_path", "atomic_open", "write_image", "append_row",
           "temp_files", "disk_full", "write_error", "write_failure"]

# mkstemp's names: the prefix, 8 characters of tempfile's alphabet, the suffix
_TEMP_CHARS = r"[a-z0-9_]{8}"
TEMP_SUFFIX = ".tmp"
# the disk faults a write reports, each with what the user can do about it
_DISK_FAULTS = {errno.ENOSPC: ("no space left on device writing {path}", "free space"),
                errno.EDQUOT: ("disk quota exceeded writing {path}", "free space within your quota"),
                errno.EROFS: ("cannot write {path}: the file system is read-only", "make it writable")}


class WriteError(OSError):
    """An output that could not be written for a reason of the disk: ``filename`` is the target, not its
    temporary file. Raised by :func:`atomic_path` and :func:`append_row`.

    Example:
        >>> e = WriteError(errno.ENOSPC, os.strerror(errno.ENOSPC), "runs/a/checkpoint.pt")
        >>> isinstance(e, OSError), e.errno == errno.ENOSPC, e.filename
        (True, True, 'runs/a/checkpoint.pt')
    """


def current_umask() -> int:
    """The process's umask (read without changing it, from ``/proc`` where there is one).

    Example:
        >>> 0 <= current_umask() <= 0o777
        True
    """
    try:
        with open("/proc/self/status") as fh:
            for line in fh:
                if line.startswith("Umask:"):
                    return int(line.split()[1], 8)
    except (OSError, ValueError, IndexError):
        pass
    mask = os.umask(0o022)
    os.umask(mask)
    return mask


def disk_full(folder) -> bool:
    """Whether the file system holding ``folder`` has no free block left (for this user: root may use
    the blocks reserved for it); ``False`` when it cannot be asked.

    Example:
        >>> import tempfile
        >>> disk_full(tempfile.gettempdir()), disk_full("/no/such/folder")
        (False, False)
    """
    try:
        st = os.statvfs(folder)
    except OSError:
        return False
    return (st.f_bfree if os.geteuid() == 0 else st.f_bavail) == 0


def _os_error_in(error: BaseException) -> Optional[OSError]:
    """``error`` if it is an ``OSError`` with an errno, else the first such error it was raised from or during."""
    seen = 0
    while error is not None and seen < 16:
        if isinstance(error, OSError) and error.errno is not None:
            return error
        error, seen = error.__cause__ or error.__context__, seen + 1
    return None


def write_error(error: BaseException, path) -> Optional[WriteError]:
    """The :class:`WriteError` that ``error``, raised while writing ``path``, amounts to; ``None`` for an
    error that is not the disk's.

    A disk fault is an ``OSError`` (raised, or the cause of another error: ``torch.save`` turns it
    into a ``RuntimeError``) of errno ``ENOSPC``, ``EDQUOT`` or ``EROFS``, a missing folder (``ENOENT``
    where the target's folder is gone), or any error while the disk is full (:func:`disk_full`).

    Example:
        >>> import tempfile
        >>> d = tempfile.mkdtemp()
        >>> try:
        ...     raise OSError(errno.ENOSPC, "No space left on device")
        ... except OSError as e:
        ...     inner = e
        >>> outer = RuntimeError("unexpected pos 576 vs 534"); outer.__context__ = inner
        >>> write_error(outer, os.path.join(d, "c.pt")).filename == os.path.join(d, "c.pt")
        True
        >>> write_error(FileNotFoundError(errno.ENOENT, "gone"), os.path.join(d, "gone", "m.csv")).errno == errno.ENOENT
        True
        >>> write_error(ValueError("bad frame"), os.path.join(d, "c.pt")) is None
        True
    """
    path = Path(path)
    found = _os_error_in(error)
    code = found.errno if found is not None else None
    if code not in _DISK_FAULTS:
        if code == errno.ENOENT and not path.parent.is_dir():
            code = errno.ENOENT
        elif disk_full(path.parent):
            code = errno.ENOSPC
        else:
            return None
    return WriteError(code, os.strerror(code), os.fspath(path))


def write_failure(error: BaseException) -> Optional[tuple]:
    """``(what happened, what to do)`` for a disk fault in writing (``error`` or what it was raised from), in
    words naming the file; ``None`` for any other error. A missing folder counts only for a
    :class:`WriteError` (a read of a missing file is not a write that lost its folder).

    Example:
        >>> write_failure(WriteError(errno.ENOSPC, "No space left on device", "runs/a/checkpoint.pt"))
        ('no space left on device writing runs/a/checkpoint.pt', 'free space')
        >>> write_failure(WriteError(errno.ENOENT, "No such file or directory", "/no/such/run/metrics.csv"))
        ('the folder /no/such/run was removed while /no/such/run/metrics.csv was written', 'give a folder that stays')
        >>> write_failure(OSError(errno.EROFS, "Read-only file system", "/mnt/c.json"))[0]
        'cannot write /mnt/c.json: the file system is read-only'
        >>> write_failure(FileNotFoundError(errno.ENOENT, "No such file", "in.npz")), write_failure(ValueError("x"))
        (None, None)
    """
    found = _os_error_in(error)
    if found is None:
        return None
    path = found.filename if found.filename is not None else "an output"
    if found.errno in _DISK_FAULTS:
        what, remedy = _DISK_FAULTS[found.errno]
        return what.format(path=os.fspath(path)), remedy
    if found.errno == errno.ENOENT and isinstance(found, WriteError):
        return (f"the folder {os.path.dirname(os.fspath(path))} was removed while {os.fspath(path)} was written",
                "give a folder that stays")
    return None


def _fsync(path) -> None:
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


@contextlib.contextmanager
def atomic_path(path, parents: bool = True):
    """Yield a temporary path in ``path``'s folder; on success it is synced to disk and renamed to ``path``.

    ``parents``: create the folder if needed (``False``: a missing folder is an error, so that a run
    folder removed under a run is never made again). On an exception the temporary file is removed
    and ``path`` is left as it was; a disk fault is raised as :class:`WriteError` (:func:`write_error`).
    The writer must report its errors (VTK's do not: :func:`toolkit.export.formats.save_mesh` stages
    them). The file gets the
    permissions a plain ``open(path, "w")`` would give it (``0o666`` less the umask), not
    ``mkstemp``'s private ``0o600``.

    Example:
        >>> import tempfile, os
        >>> target = os.path.join(tempfile.mkdtemp(), "sub", "x.txt")
        >>> with atomic_path(target) as tmp:
        ...     _ = open(tmp, "w").write("done")
        >>> open(target).read(), os.listdir(os.path.dirname(target))
        ('done', ['x.txt'])
        >>> oct(os.stat(target).st_mode & 0o777) == oct(0o666 & ~current_umask())
        True
        >>> with atomic_path(os.path.join(tempfile.mkdtemp(), "gone", "x.txt"), parents=False) as tmp:
        ...     pass
        Traceback (most recent call last):
        ...
        toolkit._atomic.WriteError: [Errno 2] No such file or directory: '.../gone/x.txt'
    """
    path = Path(path)
    try:
        if parents:
            path.parent.mkdir(parents=True, exist_ok=True)
        fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=path.name, suffix=TEMP_SUFFIX)
    except OSError as e:
        raise (write_error(e, path) or e) from None
    try:
        os.fchmod(fd, 0o666 & ~current_umask())
    finally:
        os.close(fd)
    try:
        yield tmp
        _fsync(tmp)
        os.replace(tmp, path)
    except Exception as e:
        fault = write_error(e, path)
        if fault is None:
            raise
        raise fault from e
    finally:
        if os.path.exists(tmp):
            os.remove(tmp)


@contextlib.contextmanager
def atomic_open(path, mode: str = "w", parents: bool = True, **kwargs):
    """:func:`atomic_path` with the temporary file opened in ``mode`` (``"w"`` or ``"wb"``; ``kwargs`` go to
    ``open``): closed, synced and renamed to ``path`` when the block ends without an error.

    Example:
        >>> import tempfile, json
        >>> p = os.path.join(tempfile.mkdtemp(), "r.json")
        >>> with atomic_open(p) as fh:
        ...     json.dump({"a": 1}, fh)
        >>> json.load(open(p))
        {'a': 1}
    """
    if mode not in ("w", "wb"):
        raise ValueError(f"atomic_open writes a new file: mode 'w' or 'wb', got {mode!r}")
    with atomic_path(path, parents=parents) as tmp, open(tmp, mode, **kwargs) as fh:
        yield fh


def write_image(path, image, parents: bool = True, **kwargs):
    """Write ``image`` (or a stack of frames: a ``.gif``) with imageio, atomically; the extension picks the
    format and ``kwargs`` go to ``imageio.v3.imwrite``. Returns ``path`` as a ``Path``.

    The file is encoded in memory and written by :func:`atomic_open`, so a full disk is one
    :class:`WriteError` (imageio writing the file itself would fail again when it is collected).

    Example:
        >>> import tempfile, numpy as np, imageio.v3 as iio
        >>> p = write_image(os.path.join(tempfile.mkdtemp(), "a.png"), np.zeros((2, 3, 3), np.uint8))
        >>> iio.imread(p).shape, os.listdir(p.parent)
        ((2, 3, 3), ['a.png'])
    """
    import imageio.v3 as iio

    path = Path(path)
    data = iio.imwrite("<bytes>", image, extension=path.suffix.lower(), **kwargs)
    with atomic_open(path, "wb", parents=parents) as fh:
        fh.write(data)
    return path


def _csv_text(rows) -> str:
    buf = io.StringIO()
    csv.writer(buf).writerows(rows)
    return buf.getvalue()


def append_row(path, row: dict, columns: Sequence[str]) -> None:
    """Append ``row`` (its values in ``columns``' order, ``None`` empty) to the CSV file ``path`` in one
    ``write`` call, unbuffered; a missing or empty file gets the header first, in the same write.

    The file is opened ``O_APPEND`` (never through a symbolic link) and the folder is never created: a
    folder removed under the writer raises :class:`WriteError`. A row the disk takes only in part is
    taken back (the file is cut to its length before), so the file holds whole rows only.

    Example:
        >>> import tempfile
        >>> p = os.path.join(tempfile.mkdtemp(), "metrics.csv")
        >>> append_row(p, {"step": 1, "loss": 0.5}, ["step", "loss"]); append_row(p, {"step": 2}, ["step", "loss"])
        >>> open(p, newline="").read()
        'step,loss\\r\\n1,0.5\\r\\n2,\\r\\n'
    """
    line = _csv_text([["" if row.get(k) is None else row[k] for k in columns]])
    flags = os.O_WRONLY | os.O_APPEND | os.O_CREAT | getattr(os, "O_NOFOLLOW", 0) | getattr(os, "O_CLOEXEC", 0)
    try:
        fd = os.open(path, flags, 0o666)
    except OSError as e:
        raise (write_error(e, path) or e) from None
    try:
        size = os.fstat(fd).st_size
        data = ((_csv_text([list(columns)]) if size == 0 else "") + line).encode()
        try:
            if os.write(fd, data) != len(data):
                raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC), os.fspath(path))
        except OSError as e:
            with contextlib.suppress(OSError):
                os.ftruncate(fd, size)
            raise (write_error(e, path) or e) from None
    finally:
        os.close(fd)


def temp_files(folder, names) -> list:
    """The temporary files :func:`atomic_path` made in ``folder`` for the targets ``names``, sorted.

    A process killed while it writes leaves them behind (``checkpoint.ptXXXXXXXX.tmp``); nothing else
    has their names, so whoever owns the folder may delete them.

    Example:
        >>> import tempfile, os
        >>> d = tempfile.mkdtemp()
        >>> for name in ("checkpoint.ptab_12xyz.tmp", "checkpoint.pt", "notes.tmp", "metrics.csvq1w2e3r4.tmp"):
        ...     _ = open(os.path.join(d, name), "w").write("")
        >>> [p.name for p in temp_files(d, ["checkpoint.pt", "metrics.csv"])]
        ['checkpoint.ptab_12xyz.tmp', 'metrics.csvq1w2e3r4.tmp']
    """
    folder = Path(folder)
    pattern = re.compile("(?:" + "|".join(map(re.escape, names)) + ")" + _TEMP_CHARS + re.escape(TEMP_SUFFIX))
    try:
        found = os.listdir(folder)
    except (FileNotFoundError, NotADirectoryError):
        return []
    return [folder / n for n in sorted(found) if pattern.fullmatch(n)]
