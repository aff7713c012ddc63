"""The run folder as a transaction log: what its entries say about a run that was killed, and how to finish it.

A run folder may come from someone else (unpacked from an archive), so every entry is looked at
with ``lstat`` before anything is moved or written (:func:`check_folder`): a symbolic link, or an entry
of the wrong kind, is refused with one line, and so nothing outside the folder is ever written.

The entries, each the state of one step of :func:`~toolkit.pipelines.run_folder.run_folder`:

* :data:`RUN_ENTRIES`: the run itself; ``.lock``: the lock of the run writing to it;
* ``.previous-run/``: the run this one replaces (``--overwrite``) or continues (``--resume``, copies),
  complete, kept until this run has written its first checkpoint. Found at the start of a run
  (:func:`recover`): with a newer ``checkpoint.pt`` beside it the killed run had got that far and it
  is discarded; without one it comes back whole;
* ``.previous-run.partial/``: a previous run half set aside or half put back: what the folder lacks
  of it goes back, the rest (copies) is deleted;
* ``.previous-run.tmp/``: a previous run being deleted; ``checkpoint.ptXXXXXXXX.tmp`` and the like:
  writes of :func:`toolkit._atomic.atomic_path` in progress. Both are swept at the start.

A directory is renamed between these names in one step, so a kill at any point leaves a state that
:func:`recover` finishes.
"""

from __future__ import annotations

import contextlib
import os
import shutil
import stat
from pathlib import Path

from .._atomic import temp_files
from ..errors import ToolkitError

__all__ = ["RUN_ENTRIES", "LOCK_NAME", "BACKUP_NAME", "PARTIAL_NAME", "DISCARD_NAME", "refuse_entry", "check_entry",
           "check_folder", "recover", "set_aside", "put_back", "discard", "newer_checkpoint", "checkpoint_signature",
           "recovered_checkpoint"]

# what a run writes (a pose-refined run also its camera logs, which are appended to like metrics.csv)
RUN_ENTRIES = ("checkpoint.pt", "metrics.csv", "psnr.png", "val", "cameras.csv", "corrections.csv", "corrections.png")
FILE_ENTRIES = tuple(e for e in RUN_ENTRIES if e != "val")
APPENDED = ("metrics.csv", "cameras.csv")  # written in place: a second hard link would carry the writes elsewhere
LOCK_NAME = ".lock"
BACKUP_NAME = ".previous-run"
PARTIAL_NAME = BACKUP_NAME + ".partial"
DISCARD_NAME = BACKUP_NAME + ".tmp"


def refuse_entry(path, what: str):
    """Raise the one-line :class:`ToolkitError` refusing the run folder entry ``path``, which ``what``.

    Example:
        >>> refuse_entry("runs/a/val", "is a symbolic link")
        Traceback (most recent call last):
        ...
        toolkit.errors.ToolkitError: runs/a/val is a symbolic link; a run folder holds only the files a run writes: remove it or give another --out
    """
    raise ToolkitError(f"{path} {what}; a run folder holds only the files a run writes: remove it or give another --out")


def check_entry(path, kind: str = "file", single: bool = False) -> bool:
    """Whether ``path`` exists, refusing it (:func:`refuse_entry`) unless it is a ``kind`` (``"file"``: a
    regular file, ``"dir"``: a folder), not a symbolic link, and (``single``) a file with no other hard link.

    Example:
        >>> import tempfile, os
        >>> d = tempfile.mkdtemp(); os.symlink("/etc", os.path.join(d, "val"))
        >>> check_entry(os.path.join(d, "none")), check_entry(d, "dir")
        (False, True)
        >>> check_entry(os.path.join(d, "val"), "dir")
        Traceback (most recent call last):
        ...
        toolkit.errors.ToolkitError: .../val is a symbolic link; a run folder holds only the files a run writes: remove it or give another --out
    """
    try:
        st = os.lstat(path)
    except FileNotFoundError:
        return False
    if stat.S_ISLNK(st.st_mode):
        refuse_entry(path, "is a symbolic link")
    if kind == "dir" and not stat.S_ISDIR(st.st_mode):
        refuse_entry(path, "is not a folder")
    if kind == "file" and not stat.S_ISREG(st.st_mode):
        refuse_entry(path, "is not a regular file")
    if single and st.st_nlink > 1:
        refuse_entry(path, f"has {st.st_nlink - 1} other hard link(s), which a write would change too")
    return True


def _check_run(folder: Path, backup: bool) -> None:
    """The run entries of ``folder`` (a backup: nothing else) and the files of its ``val/``."""
    for e in RUN_ENTRIES:
        check_entry(folder / e, "dir" if e == "val" else "file", single=e in APPENDED and not backup)
    if (folder / "val").is_dir():
        for child in sorted(os.listdir(folder / "val")):
            check_entry(folder / "val" / child)
    if backup:
        for child in sorted(set(os.listdir(folder)) - set(RUN_ENTRIES)):
            refuse_entry(folder / child, "is not a file a run writes")


def check_folder(out) -> None:
    """Refuse a run folder with an entry that is not what a run writes there (before it is touched).

    Example:
        >>> import tempfile, os
        >>> d = tempfile.mkdtemp(); os.mkdir(os.path.join(d, "val")); check_folder(d)
        >>> os.symlink("/tmp", os.path.join(d, "val", "step_000002.png")); check_folder(d)
        Traceback (most recent call last):
        ...
        toolkit.errors.ToolkitError: .../val/step_000002.png is a symbolic link; a run folder holds only the files a run writes: remove it or give another --out
    """
    out = Path(out)
    check_entry(out / LOCK_NAME, single=True)
    _check_run(out, backup=False)
    for name in (BACKUP_NAME, PARTIAL_NAME):
        if check_entry(out / name, "dir"):
            _check_run(out / name, backup=True)
    check_entry(out / DISCARD_NAME, "dir")
    for tmp in temp_files(out, FILE_ENTRIES):
        check_entry(tmp)


def _remove(path: Path) -> None:
    if path.is_dir() and not path.is_symlink():
        shutil.rmtree(path)
    elif os.path.lexists(path):
        path.unlink()


def _merge_partial(out: Path) -> None:
    """Finish a ``.previous-run.partial``: what ``out`` lacks goes back, the rest (copies) is deleted."""
    partial = out / PARTIAL_NAME
    for e in sorted(os.listdir(partial)):
        if os.path.lexists(out / e):
            _remove(partial / e)
        else:
            os.replace(partial / e, out / e)
    partial.rmdir()


def _copy_aside(src: Path, dst: Path) -> None:
    if src.is_dir():
        shutil.copytree(src, dst)
    elif src.name == "checkpoint.pt":  # only ever replaced by a rename: a hard link keeps the old one
        try:
            os.link(src, dst)
        except OSError:
            shutil.copy2(src, dst)
    else:  # metrics.csv is appended to in place
        shutil.copy2(src, dst)


def set_aside(out, entries, copy: bool) -> None:
    """Put the run ``entries`` of ``out`` into ``.previous-run/``: copied (a resumed run continues them)
    or moved (an overwritten one). Undone on an exception; finished by :func:`recover` after a kill.

    Example:
        >>> import tempfile, os
        >>> d = Path(tempfile.mkdtemp()); _ = (d / "metrics.csv").write_text("step\\n")
        >>> set_aside(d, ["metrics.csv"], copy=False); sorted(os.listdir(d)), os.listdir(d / BACKUP_NAME)
        (['.previous-run'], ['metrics.csv'])
    """
    out = Path(out)
    (out / PARTIAL_NAME).mkdir()
    try:
        for e in entries:
            (_copy_aside if copy else os.replace)(out / e, out / PARTIAL_NAME / e)
    except BaseException:
        with contextlib.suppress(OSError):
            _merge_partial(out)
        raise
    os.replace(out / PARTIAL_NAME, out / BACKUP_NAME)


def put_back(out) -> None:
    """Undo a run into ``out``: its run entries are removed and ``.previous-run/`` (if any) comes back whole.

    Example:
        >>> import tempfile, os
        >>> d = Path(tempfile.mkdtemp()); _ = (d / "metrics.csv").write_text("old")
        >>> set_aside(d, ["metrics.csv"], copy=False); _ = (d / "metrics.csv").write_text("new")
        >>> put_back(d); sorted(os.listdir(d)), (d / "metrics.csv").read_text()
        (['metrics.csv'], 'old')
    """
    out = Path(out)
    for e in RUN_ENTRIES:  # a resumed run's checkpoint.pt is a link to the one set aside
        _remove(out / e)
    if (out / BACKUP_NAME).is_dir():
        os.replace(out / BACKUP_NAME, out / PARTIAL_NAME)
        _merge_partial(out)


def discard(out) -> None:
    """Delete ``out/.previous-run`` (renamed first, so a kill halfway leaves nothing that looks like a run).

    Example:
        >>> import tempfile, os
        >>> d = Path(tempfile.mkdtemp()); (d / BACKUP_NAME).mkdir(); discard(d); os.listdir(d)
        []
    """
    out = Path(out)
    if (out / BACKUP_NAME).is_dir():
        _remove(out / DISCARD_NAME)
        os.replace(out / BACKUP_NAME, out / DISCARD_NAME)
    _remove(out / DISCARD_NAME)


def checkpoint_signature(path):
    """``(inode, size, mtime)`` of ``path`` (``None`` if missing): a checkpoint is only ever replaced by a
    rename, so a new one has another signature.

    Example:
        >>> checkpoint_signature("/no/such/checkpoint.pt") is None
        True
    """
    try:
        st = os.lstat(path)
    except FileNotFoundError:
        return None
    return st.st_ino, st.st_size, st.st_mtime_ns


def newer_checkpoint(out) -> bool:
    """Whether ``out/checkpoint.pt`` was written after the run set aside in ``out/.previous-run`` (not that
    run's own, nor a link to it or a copy of it).

    Example:
        >>> import tempfile
        >>> d = Path(tempfile.mkdtemp()); _ = (d / "checkpoint.pt").write_text("c")
        >>> set_aside(d, ["checkpoint.pt"], copy=True); newer_checkpoint(d)
        False
    """
    new, old = os.path.join(out, "checkpoint.pt"), os.path.join(out, BACKUP_NAME, "checkpoint.pt")
    if not os.path.lexists(new):
        return False
    if not os.path.lexists(old):
        return True
    a, b = os.lstat(new), os.lstat(old)
    return not (os.path.samestat(a, b) or (a.st_size, a.st_mtime_ns) == (b.st_size, b.st_mtime_ns))


def recover(out) -> None:
    """Finish what a killed run left in ``out`` (:func:`check_folder` first): a half-moved previous run
    is merged back; a ``.previous-run`` is discarded beside a newer checkpoint, else put back whole;
    temporary files are swept.

    Example:
        >>> import tempfile, os
        >>> d = Path(tempfile.mkdtemp()); (d / BACKUP_NAME).mkdir(); _ = (d / BACKUP_NAME / "metrics.csv").write_text("old")
        >>> _ = (d / "checkpoint.pt5g7h9j0k.tmp").write_bytes(b"half"); _ = (d / "metrics.csv").write_text("new")
        >>> recover(d); sorted(os.listdir(d)), (d / "metrics.csv").read_text()
        (['metrics.csv'], 'old')
    """
    out = Path(out)
    if (out / PARTIAL_NAME).is_dir():
        _merge_partial(out)
    if (out / BACKUP_NAME).is_dir():
        (discard if newer_checkpoint(out) else put_back)(out)
    _remove(out / DISCARD_NAME)
    for tmp in temp_files(out, FILE_ENTRIES):
        tmp.unlink()


def recovered_checkpoint(out):
    """The ``checkpoint.pt`` that ``out`` holds once :func:`recover` has run (``None``: none), without
    changing anything: the one beside, or the one a killed run set aside.

    Example:
        >>> import tempfile
        >>> d = Path(tempfile.mkdtemp()); (d / BACKUP_NAME).mkdir(); _ = (d / BACKUP_NAME / "checkpoint.pt").write_text("c")
        >>> recovered_checkpoint(d).relative_to(d).as_posix()
        '.previous-run/checkpoint.pt'
    """
    for where in (Path(out), Path(out) / PARTIAL_NAME, Path(out) / BACKUP_NAME):
        if (where / "checkpoint.pt").is_file():
            return where / "checkpoint.pt"
    return None
