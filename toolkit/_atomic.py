"""Atomic file writes: write to a temporary file beside the target, then rename over it.

A reader (or a run killed mid-write) never sees half a file: the target is either the old file or
the complete new one. Used for checkpoints, datasets and metric tables.
"""

from __future__ import annotations

import contextlib
import os
import re
import tempfile
from pathlib import Path

# mkstemp's names: the prefix, 8 characters of tempfile's alphabet, the suffix
_TEMP_CHARS = r"[a-z0-9_]{8}"
TEMP_SUFFIX = ".tmp"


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


@contextlib.contextmanager
def atomic_path(path):
    """Yield a temporary path in ``path``'s folder; on success it is renamed to ``path``.

    The folder is created if needed; on an exception the temporary file is removed and ``path``
    is left as it was. The file gets the permissions a plain ``open(path, "w")`` would give it
    (``0o666`` less the umask), not ``mkstemp``'s private ``0o600``.

    Example:
        >>> import tempfile, os
        >>> target = os.path.join(tempfile.mkdtemp(), "sub", "x.txt")
        >>> with atomic_path(target) as tmp:
        ...     _ = open(tmp, "w").write("done")
        >>> open(target).read(), os.listdir(os.path.dirname(target))
        ('done', ['x.txt'])
        >>> oct(os.stat(target).st_mode & 0o777) == oct(0o666 & ~current_umask())
        True
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=path.name, suffix=TEMP_SUFFIX)
    try:
        os.fchmod(fd, 0o666 & ~current_umask())
    finally:
        os.close(fd)
    try:
        yield tmp
        os.replace(tmp, path)
    finally:
        if os.path.exists(tmp):
            os.remove(tmp)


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
