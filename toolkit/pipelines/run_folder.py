"""The run folder of ``toolkit train``: who may write to it, when, and what a failed run leaves.

* A folder that already holds a run (``checkpoint.pt``, ``metrics.csv``, ``psnr.png``, ``val/``, and
  a pose-refined run's ``cameras.csv``, ``corrections.csv``, ``corrections.png``)
  is continued only with ``resume=True`` and replaced only with ``overwrite=True``.
* While a run writes to the folder it holds ``.lock`` (``fcntl.flock``, the file holds the PID):
  a second run into the same folder is refused and told which process holds it. The kernel
  releases the lock when its process dies, so a lock left by a killed run is simply taken over.
* The folder is a transaction log (:mod:`~toolkit.pipelines.run_journal`): the previous run is set
  aside (moved for ``overwrite``, copied for ``resume``) into ``.previous-run/`` and kept until this run
  has written its first checkpoint (:func:`checkpoint_written`), then deleted. A run that fails before
  that leaves the folder as it was (a folder it created is removed); one that fails after it keeps its
  last checkpoint and says how to continue. A killed run is finished by the next run into the folder.
* Every entry is looked at first: a symbolic link or an entry of the wrong kind is refused, so a
  folder from someone else cannot make a run write outside it.
* ``resume`` is refused when the checkpoint cannot be continued: entries missing, or another dataset.

:func:`guarded` applies all of this to :func:`toolkit.pipelines.train_nerf.train_nerf`. Under torchrun
only rank 0 holds the folder (the lock, the checks, the undo); the other ranks wait for its verdict.
"""

from __future__ import annotations

import contextlib
import contextvars
import errno
import fcntl
import functools
import inspect
import json
import os
import shutil
import stat
from pathlib import Path
from typing import Optional

import torch

from .. import distributed
from .._atomic import write_failure
from ..arguments import one_line
from ..checkpoints import load_checkpoint
from ..errors import ToolkitError
from .run_journal import (BACKUP_NAME, LOCK_NAME, RUN_ENTRIES, check_folder, checkpoint_signature, discard, put_back,
                          recover, recovered_checkpoint, refuse_entry, set_aside)

__all__ = ["RUN_ENTRIES", "RunLock", "run_folder", "existing_run", "check_dataset", "check_resume",
           "check_resume_settings", "guarded", "checkpoint_written"]

RESUME_KEYS = ("config", "model", "optimizer", "step", "seconds", "history", "scene", "generator_state", "torch_rng_state")


def existing_run(folder) -> list:
    """The run entries (:data:`RUN_ENTRIES`) that ``folder`` already holds.

    Example:
        >>> import tempfile, os
        >>> d = tempfile.mkdtemp(); _ = open(os.path.join(d, "metrics.csv"), "w").write("step\\n")
        >>> existing_run(d), existing_run(os.path.join(d, "none"))
        (['metrics.csv'], [])
    """
    folder = Path(folder)
    return [e for e in RUN_ENTRIES if os.path.lexists(folder / e)] if folder.is_dir() else []


class RunLock:
    """An exclusive lock on a run folder: ``folder/.lock``, locked with ``fcntl.flock``, holding the PID.

    The lock file is opened with ``O_NOFOLLOW``: a ``.lock`` that is a symbolic link, not a regular
    file, or a hard link to another file is refused, never written through.

    Example:
        >>> import tempfile
        >>> d = tempfile.mkdtemp()
        >>> with RunLock(d):
        ...     RunLock(d).acquire()
        Traceback (most recent call last):
        ...
        toolkit.errors.ToolkitError: --out ... is in use by another run (process ...); wait for it to end or give another --out
        >>> os.symlink("/etc/hostname", os.path.join(d, ".lock")); RunLock(d).acquire()
        Traceback (most recent call last):
        ...
        toolkit.errors.ToolkitError: .../.lock is a symbolic link; a run folder holds only the files a run writes: remove it or give another --out
    """

    def __init__(self, folder):
        self.folder = Path(folder)
        self.path = self.folder / LOCK_NAME
        self.fd = None

    def _open(self) -> int:
        flags = os.O_RDWR | os.O_CREAT | os.O_NOFOLLOW | os.O_NONBLOCK | getattr(os, "O_CLOEXEC", 0)
        try:
            fd = os.open(self.path, flags, 0o666)
        except OSError as e:
            if e.errno == errno.ELOOP:
                refuse_entry(self.path, "is a symbolic link")
            raise
        st = os.fstat(fd)
        if not stat.S_ISREG(st.st_mode) or st.st_nlink > 1:
            os.close(fd)
            refuse_entry(self.path, "is not a regular file of its own")
        return fd

    def acquire(self) -> "RunLock":
        """Take the lock (writing this process's PID into the lock file) or raise :class:`ToolkitError`.

        Example:
            >>> import tempfile
            >>> lock = RunLock(tempfile.mkdtemp()).acquire()
            >>> int(lock.path.read_text()) == os.getpid()
            True
            >>> lock.release()
        """
        while True:
            fd = self._open()
            try:
                fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
            except OSError:
                try:
                    pid = os.read(fd, 32).decode(errors="replace").strip() or "unknown"
                finally:
                    os.close(fd)
                raise ToolkitError(f"--out {self.folder} is in use by another run (process {pid}, lock file {self.path}); "
                                   "wait for it to end or give another --out") from None
            try:  # the file we locked must still be the one at the path (a releasing run unlinks it)
                current = os.path.samestat(os.fstat(fd), os.lstat(self.path))
            except FileNotFoundError:
                current = False
            if current:
                break
            os.close(fd)
        os.ftruncate(fd, 0)
        os.write(fd, f"{os.getpid()}\n".encode())
        self.fd = fd
        return self

    def release(self) -> None:
        """Give the lock back and remove the lock file (a no-op when not held).

        Example:
            >>> import tempfile
            >>> lock = RunLock(tempfile.mkdtemp()).acquire(); lock.release()
            >>> lock.path.exists()
            False
        """
        if self.fd is None:
            return
        with contextlib.suppress(FileNotFoundError):
            os.unlink(self.path)
        os.close(self.fd)
        self.fd = None

    def __enter__(self):
        return self.acquire()

    def __exit__(self, *exc):
        self.release()


class _Run:
    """What :func:`run_folder` knows of the run it holds: its checkpoint at the start, and the state
    of the trainer that told it of a checkpoint since (:func:`checkpoint_written`)."""

    def __init__(self, out: Path):
        self.out, self.start = out, checkpoint_signature(out / "checkpoint.pt")
        self.state, self.saved_step = None, None

    def checkpointed(self) -> bool:
        return self.saved_step is not None or checkpoint_signature(self.out / "checkpoint.pt") not in (None, self.start)

    def kept_message(self, error: BaseException) -> str:
        step = self.saved_step
        if step is None:  # a checkpoint written without telling us: ask the file
            with contextlib.suppress(ToolkitError):
                step = load_checkpoint(self.out / "checkpoint.pt").get("step")
        at = f" at step {self.state.step}" if self.state is not None else ""
        kept = "the checkpoint it wrote" if step is None else f"the checkpoint of step {step}"
        failure = write_failure(error)
        if failure is not None:  # the disk's fault: which file, and what to do
            return f"{failure[0]} ({kept} is kept): {failure[1]} and continue with --resume"
        return (f"the run in {self.out} failed{at} ({type(error).__name__}: {one_line(error)}): {kept} is kept; "
                "continue with --resume")


_ACTIVE: contextvars.ContextVar[Optional[_Run]] = contextvars.ContextVar("toolkit_run_folder", default=None)


def checkpoint_written(state) -> None:
    """Tell the run folder held for ``state``'s run (``state.ckpt_path``, ``state.step``) that its checkpoint
    is on disk: from now on a failure keeps it, and the previous run set aside is deleted.

    A no-op outside :func:`run_folder` (or for a checkpoint elsewhere).

    Example:
        >>> import tempfile, types
        >>> out = Path(tempfile.mkdtemp()); _ = (out / "metrics.csv").write_text("old")
        >>> with run_folder(out, overwrite=True):
        ...     _ = (out / "checkpoint.pt").write_text("new")
        ...     checkpoint_written(types.SimpleNamespace(ckpt_path=out / "checkpoint.pt", step=5))
        ...     sorted(os.listdir(out))
        ['.lock', 'checkpoint.pt']
    """
    run = _ACTIVE.get()
    if run is None or os.path.abspath(Path(state.ckpt_path).parent) != os.path.abspath(run.out):
        return
    run.state, run.saved_step = state, state.step
    with contextlib.suppress(OSError):  # left, it is discarded at the next start (a newer checkpoint is beside it)
        discard(run.out)


def _make_folder(out: Path):
    """Create ``out``; returns the topmost folder created (``None`` if it existed), or refuses a file."""
    if out.exists() and not out.is_dir():
        raise ToolkitError(f"--out {out} is a file; give a folder")
    if out.exists():
        check_folder(out)  # before the lock is taken: nothing is written into a folder that is refused
        return None
    top = out
    while not top.parent.exists():
        top = top.parent
    out.mkdir(parents=True)
    return top


def _begin(out: Path, resume: bool, overwrite: bool, check) -> None:
    """Finish a killed run, apply the resume/overwrite rules, and set the previous run aside."""
    recover(out)
    existing = existing_run(out)
    if existing and not (resume or overwrite):
        raise ToolkitError(f"--out {out} already holds a run ({', '.join(existing)}); continue it with --resume "
                           "or replace it with --overwrite")
    if resume and not (out / "checkpoint.pt").is_file():
        raise ToolkitError(f"nothing to resume: {out / 'checkpoint.pt'} does not exist")
    if check is not None:
        check(out)
    if existing:
        set_aside(out, existing, copy=resume)


def _removed_message(out: Path) -> str:
    return f"the run folder {out} was removed while the run wrote to it; nothing of the run is left (start it again)"


def _check_still_there(out: Path) -> None:
    """Refuse to call a run done whose folder was removed after its last write."""
    if not os.path.isdir(out):
        raise ToolkitError(_removed_message(out))


@contextlib.contextmanager
def run_folder(out_dir, resume: bool = False, overwrite: bool = False, check=None):
    """Hold ``out_dir`` for one run: lock it, apply the resume/overwrite rules, and undo or keep a failed run.

    ``check`` (optional) is called after the lock is taken and before anything is moved: it may
    raise to refuse the run. On an exception from the body before this run's first checkpoint the
    folder is put back as it was; after it the checkpoint is kept, and an ``Exception`` is raised
    again as a one-line :class:`ToolkitError` saying so (a disk fault: the file and what to do). A folder
    removed while the run wrote to it is one line too, and is not made again.

    Example:
        >>> import tempfile, os
        >>> out = os.path.join(tempfile.mkdtemp(), "run")
        >>> with run_folder(out):
        ...     _ = open(os.path.join(out, "metrics.csv"), "w").write("step\\n")
        >>> with run_folder(out):
        ...     pass
        Traceback (most recent call last):
        ...
        toolkit.errors.ToolkitError: --out ... already holds a run (metrics.csv); continue it with --resume or replace it with --overwrite
        >>> try:
        ...     with run_folder(out, overwrite=True):
        ...         _ = open(os.path.join(out, "metrics.csv"), "w").write("half")
        ...         raise RuntimeError("crash")
        ... except RuntimeError:
        ...     pass
        >>> open(os.path.join(out, "metrics.csv")).read(), sorted(os.listdir(out))
        ('step\\n', ['metrics.csv'])
        >>> with run_folder(out, overwrite=True):
        ...     _ = open(os.path.join(out, "checkpoint.pt"), "w").write("step 3")
        ...     raise RuntimeError("crash")
        Traceback (most recent call last):
        ...
        toolkit.errors.ToolkitError: the run in ... failed (RuntimeError: crash): the checkpoint it wrote is kept; continue with --resume
        >>> sorted(os.listdir(out))
        ['checkpoint.pt']
        >>> with run_folder(out, overwrite=True):
        ...     shutil.rmtree(out)
        Traceback (most recent call last):
        ...
        toolkit.errors.ToolkitError: the run folder ... was removed while the run wrote to it; nothing of the run is left (start it again)
        >>> os.path.exists(out)
        False
    """
    out = Path(out_dir)
    if resume and overwrite:
        raise ToolkitError("--resume and --overwrite exclude each other: continue the run or replace it")
    top = _make_folder(out)
    lock = RunLock(out)
    try:
        lock.acquire()
        _begin(out, resume, overwrite, check)
    except BaseException:
        lock.release()
        if top is not None:
            shutil.rmtree(top, ignore_errors=True)
        raise
    run = _Run(out)
    token = _ACTIVE.set(run)
    try:
        yield out
        _check_still_there(out)
    except BaseException as e:
        _ACTIVE.reset(token)
        if isinstance(e, Exception) and not os.path.isdir(out):  # nothing to keep or undo: say so, make nothing
            lock.release()
            raise ToolkitError(_removed_message(out)) from e
        kept = run.checkpointed()
        (discard if kept else put_back)(out)
        lock.release()
        if not kept and top is not None:
            shutil.rmtree(top, ignore_errors=True)
        if kept and isinstance(e, Exception):
            raise ToolkitError(run.kept_message(e)) from e
        raise
    else:
        _ACTIVE.reset(token)
        discard(out)
        lock.release()


def check_dataset(dataset) -> None:
    """Refuse, before the run folder is touched, a dataset with nothing to train on.

    Example:
        >>> from toolkit.data import SceneDataset, Split
        >>> from toolkit.cameras import Cameras, orbit_poses
        >>> check_dataset(SceneDataset(train=Split(Cameras.from_focal(5.0, orbit_poses(2, 4.0), 4, 4))))
        Traceback (most recent call last):
        ...
        toolkit.errors.ToolkitError: dataset: the train split has no images
    """
    train = getattr(dataset, "train", None)
    name = getattr(dataset, "source", "") or "dataset"
    if train is None:
        raise ToolkitError(f"{name} has no train split")
    if train.images is None or len(train) == 0 or train.images.shape[0] == 0:
        raise ToolkitError(f"{name}: the train split has no images")


def check_resume(ckpt_path, dataset) -> dict:
    """Refuse to resume a checkpoint that lacks an entry a run needs, or that was trained on another dataset.

    Returns the checkpoint.

    Example:
        >>> import tempfile, os
        >>> from toolkit.checkpoints import save_checkpoint
        >>> p = save_checkpoint(os.path.join(tempfile.mkdtemp(), "checkpoint.pt"), {"config": {"model": "vanilla"}})
        >>> check_resume(p, None)
        Traceback (most recent call last):
        ...
        toolkit.errors.ToolkitError: cannot resume ...: the checkpoint lacks 'model', 'optimizer', ... (start afresh with --overwrite)
    """
    ckpt = load_checkpoint(ckpt_path)
    missing = [k for k in RESUME_KEYS if k not in ckpt]
    if missing:
        raise ToolkitError(f"cannot resume {ckpt_path}: the checkpoint lacks {', '.join(map(repr, missing))} "
                           "(start afresh with --overwrite)")
    scene = ckpt["scene"] if isinstance(ckpt["scene"], dict) else {}
    if dataset is not None:
        cams = dataset.train.cameras
        theirs = torch.as_tensor(scene.get("train_c2ws", torch.zeros(0)), dtype=torch.float32)
        same = (scene.get("height"), scene.get("width")) == (cams.height, cams.width) and theirs.shape == cams.c2w.shape \
            and bool(torch.allclose(theirs, cams.c2w.detach().cpu().float(), atol=1e-4))
        if not same:
            raise ToolkitError(f"cannot resume {ckpt_path} on {dataset.source or 'this dataset'}: the run was trained on "
                               f"{scene.get('data')} (other views or image size); start afresh with --overwrite "
                               "or give another --out")
    return ckpt


def _plain(v):
    return json.dumps(v, sort_keys=True) if isinstance(v, (list, tuple, dict)) else v


def check_resume_settings(ckpt_path, settings: dict) -> None:
    """Refuse ``settings`` given with ``--resume`` that differ from the checkpoint's model config
    (the run continues with its own settings; a different one would be silently ignored).

    Example:
        >>> import tempfile, os
        >>> from toolkit.checkpoints import save_checkpoint
        >>> p = save_checkpoint(os.path.join(tempfile.mkdtemp(), "c.pt"), {"config": {"model": "vanilla", "width": 16}})
        >>> check_resume_settings(p, {"width": 16})
        >>> check_resume_settings(p, {"width": 64})
        Traceback (most recent call last):
        ...
        toolkit.errors.ToolkitError: --resume continues ... with the settings it began with: width=64 differs from the checkpoint's width=16 (start afresh with --overwrite)
    """
    path = Path(ckpt_path)
    if path.parent.is_dir():  # the checkpoint a killed run set aside comes back first: that one is continued
        check_folder(path.parent)
        path = recovered_checkpoint(path.parent) or path
    if not path.is_file():
        return  # reported by the run folder: nothing to resume
    cfg = load_checkpoint(path).get("config") or {}
    diff = [f"{k}={_plain(v)} differs from the checkpoint's {k}={_plain(cfg.get(k))}"
            for k, v in settings.items() if k != "model" and _plain(v) != _plain(cfg.get(k))]
    if diff:
        raise ToolkitError(f"--resume continues {path.parent} with the settings it began with: {'; '.join(diff)} "
                           "(start afresh with --overwrite)")


def guarded(train):
    """Decorate a ``train(dataset, config, out_dir, ..., resume=, overwrite=)`` function with the
    run-folder rules: the dataset is checked, then the folder is held by :func:`run_folder`.

    Example:
        >>> @guarded
        ... def train(dataset, config, out_dir, resume=False, overwrite=False):
        ...     return "trained"
        >>> import tempfile
        >>> train(None, {}, tempfile.mkdtemp())
        Traceback (most recent call last):
        ...
        toolkit.errors.ToolkitError: dataset has no train split
    """
    signature = inspect.signature(train)

    @functools.wraps(train)
    def wrapper(*args, **kwargs):
        bound = signature.bind(*args, **kwargs)
        bound.apply_defaults()
        a = bound.arguments
        check_dataset(a["dataset"])
        if not distributed.is_main():  # rank 0 holds the folder; the others train once it has taken it
            verdict = distributed.broadcast_object(None)
            if verdict is not None:
                raise ToolkitError(f"rank 0 refused the run: {verdict}")
            return train(*bound.args, **bound.kwargs)
        check = (lambda out: check_resume(out / "checkpoint.pt", a["dataset"])) if a.get("resume") else None
        with contextlib.ExitStack() as stack:
            try:
                stack.enter_context(run_folder(a["out_dir"], resume=a.get("resume", False),
                                               overwrite=a.get("overwrite", False), check=check))
            except BaseException as e:
                distributed.broadcast_object(str(e) or type(e).__name__)
                raise
            distributed.broadcast_object(None)
            return train(*bound.args, **bound.kwargs)

    return wrapper
