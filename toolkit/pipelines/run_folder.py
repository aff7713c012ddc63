"""The run folder of ``toolkit train``: who may write to it, when, and what a failed run leaves.

* A folder that already holds a run (``checkpoint.pt``, ``metrics.csv``, ``psnr.png``, ``val/``, and
  a pose-refined run's ``cameras.csv``, ``corrections.csv``, ``corrections.png``)
  is continued only with ``resume=True`` and replaced only with ``overwrite=True``.
* While a run writes to the folder it holds ``.lock`` (``fcntl.flock``, the file holds the PID):
  a second run into the same folder is refused and told which process holds it. The kernel
  releases the lock when its process dies, so a lock left by a killed run is simply taken over.
* A run that fails (an exception) leaves the folder as it was: the previous run's files are moved
  (``overwrite``) or copied (``resume``) aside first (into ``.previous-run/``) and put back; a folder
  the run created is removed. Should the run be killed before it wrote anything, the next run into
  the folder puts the previous run back first.
* ``resume`` is refused when the checkpoint cannot be continued: entries missing, or another dataset.

:func:`guarded` applies all of this to :func:`toolkit.pipelines.train_nerf.train_nerf`. Under torchrun
only rank 0 holds the folder (the lock, the checks, the undo); the other ranks wait for its verdict.
"""

from __future__ import annotations

import contextlib
import fcntl
import functools
import inspect
import json
import os
import shutil
from pathlib import Path

import torch

from .. import distributed
from ..checkpoints import load_checkpoint
from ..errors import ToolkitError

__all__ = ["RUN_ENTRIES", "RunLock", "run_folder", "existing_run", "check_dataset", "check_resume",
           "check_resume_settings", "guarded"]

# what a run writes (a pose-refined run also its camera logs, which are appended to like metrics.csv)
RUN_ENTRIES = ("checkpoint.pt", "metrics.csv", "psnr.png", "val", "cameras.csv", "corrections.csv", "corrections.png")
LOCK_NAME = ".lock"
BACKUP_NAME = ".previous-run"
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
    return [e for e in RUN_ENTRIES if (folder / e).exists()] if folder.is_dir() else []


class RunLock:
    """An exclusive lock on a run folder: ``folder/.lock``, locked with ``fcntl.flock``, holding the PID.

    Example:
        >>> import tempfile
        >>> d = tempfile.mkdtemp()
        >>> with RunLock(d):
        ...     RunLock(d).acquire()
        Traceback (most recent call last):
        ...
        toolkit.errors.ToolkitError: --out ... is in use by another run (process ...); wait for it to end or give another --out
    """

    def __init__(self, folder):
        self.folder = Path(folder)
        self.path = self.folder / LOCK_NAME
        self.fd = None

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
            fd = os.open(self.path, os.O_RDWR | os.O_CREAT, 0o666)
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
                current = os.path.samestat(os.fstat(fd), os.stat(self.path))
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


def _remove(path: Path) -> None:
    if path.is_dir() and not path.is_symlink():
        shutil.rmtree(path)
    elif path.exists() or path.is_symlink():
        path.unlink()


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


@contextlib.contextmanager
def run_folder(out_dir, resume: bool = False, overwrite: bool = False, check=None):
    """Hold ``out_dir`` for one run: lock it, apply the resume/overwrite rules, and undo a failed run.

    ``check`` (optional) is called after the lock is taken and before anything is moved: it may
    raise to refuse the run. On an exception from the body the folder is put back as it was.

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
    """
    out = Path(out_dir)
    if resume and overwrite:
        raise ToolkitError("--resume and --overwrite exclude each other: continue the run or replace it")
    if out.exists() and not out.is_dir():
        raise ToolkitError(f"--out {out} is a file; give a folder")
    top = None
    if not out.exists():
        top = out
        while not top.parent.exists():
            top = top.parent
        out.mkdir(parents=True)
    lock = RunLock(out)
    try:
        lock.acquire()
    except BaseException:
        if top is not None:
            shutil.rmtree(top, ignore_errors=True)
        raise
    backup = out / BACKUP_NAME
    try:
        if backup.is_dir() and not existing_run(out):  # a killed --overwrite that wrote nothing: the old run comes back
            for e in os.listdir(backup):
                os.replace(backup / e, out / e)
            shutil.rmtree(backup)
        existing = existing_run(out)
        if existing and not (resume or overwrite):
            raise ToolkitError(f"--out {out} already holds a run ({', '.join(existing)}); continue it with --resume "
                               "or replace it with --overwrite")
        if resume and not (out / "checkpoint.pt").is_file():
            raise ToolkitError(f"nothing to resume: {out / 'checkpoint.pt'} does not exist")
        if check is not None:
            check(out)
        if backup.exists():  # left by a killed run that wrote a run of its own: the one it kept was to be replaced
            shutil.rmtree(backup)
        backup.mkdir()
        for e in existing:
            (_copy_aside if resume else os.replace)(out / e, backup / e)
    except BaseException:
        with contextlib.suppress(OSError):
            if backup.exists():
                for e in os.listdir(backup):
                    if not (out / e).exists():
                        os.replace(backup / e, out / e)
                shutil.rmtree(backup)
        lock.release()
        if top is not None:
            shutil.rmtree(top, ignore_errors=True)
        raise
    try:
        yield out
    except BaseException:
        if top is not None:
            lock.release()
            shutil.rmtree(top, ignore_errors=True)
        else:
            for e in RUN_ENTRIES:
                _remove(out / e)
            for e in os.listdir(backup):
                os.replace(backup / e, out / e)
            shutil.rmtree(backup)
            lock.release()
        raise
    else:
        shutil.rmtree(backup, ignore_errors=True)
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
