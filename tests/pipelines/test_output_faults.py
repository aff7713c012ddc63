"""Faults of the outputs, run for real: a disk that fills (a small tmpfs mounted for the test), a run
folder removed while the run writes to it, a quota or a read-only file system at the moment of writing.

Every output goes through :mod:`toolkit._atomic`, so for each case: exit 2, one ``error:`` line
naming the fault and the file, no traceback, no half-written file under any name, no ``*.tmp`` left,
nothing outside the output changed, and what was kept (the last checkpoint) loadable and whole.
The tmpfs cases skip where the machine cannot mount (not root, no CAP_SYS_ADMIN).
"""

from __future__ import annotations

import contextlib
import csv
import errno
import os
import shutil
import subprocess
import sys
import time
from pathlib import Path

import imageio.v3 as iio
import pytest
import torch

from toolkit import _atomic
from toolkit._atomic import WriteError, append_row, atomic_path, write_failure
from toolkit.cli import main
from toolkit.pipelines.train_log import METRICS_COLUMNS

from hostile_fixtures import snapshot
from pipeline_fixtures import ROOT, TINY_MODEL, tiny_dataset

TINY = [*TINY_MODEL, "--quiet"]
PAGE = os.sysconf("SC_PAGE_SIZE")  # a tmpfs of one page holds almost nothing


def files_under(folder: Path) -> list:
    return sorted(p for p in folder.rglob("*") if p.is_file())


def toolkit(*args, cwd: Path, timeout: float = 300) -> subprocess.CompletedProcess:
    env = dict(os.environ, PYTHONPATH=str(ROOT), MPLBACKEND="Agg", OMP_NUM_THREADS="1")
    return subprocess.run([sys.executable, "-m", "toolkit", *map(str, args)], capture_output=True, text=True,
                          timeout=timeout, env=env, cwd=cwd)


def one_error_line(stderr: str) -> str:
    """The one line a failed command prints (nothing else on stderr: no traceback, no warning but VTK's
    own note, from its C++ logger, that the machine has no display)."""
    lines = [line for line in stderr.splitlines() if line.strip() and "WARN| bad X server connection" not in line]
    assert len(lines) == 1 and lines[0].startswith("error: "), stderr
    assert "Traceback" not in stderr and "Exception ignored" not in stderr, stderr
    return lines[0]


@contextlib.contextmanager
def tmpfs(folder: Path, size: int):
    """A tmpfs of ``size`` bytes mounted on ``folder`` (made here) for the block; skips where mounting is refused."""
    folder.mkdir(parents=True, exist_ok=True)
    r = subprocess.run(["mount", "-t", "tmpfs", "-o", f"size={size}", "tmpfs", str(folder)], capture_output=True, text=True)
    if r.returncode != 0:
        pytest.skip(f"cannot mount a tmpfs here (needs root or CAP_SYS_ADMIN): {r.stderr.strip() or r.returncode}")
    try:
        yield folder
    finally:
        subprocess.run(["umount", "-l", str(folder)], capture_output=True)


@pytest.fixture(scope="module")
def D(tmp_path_factory):
    """A tiny dataset and a reference run on it (20 steps, checkpoints and val renders at 10 and 20)."""
    d = tmp_path_factory.mktemp("outputs")
    tiny_dataset(d)
    assert main([str(a) for a in ["train", d / "tiny.npz", "--out", d / "run", "--steps", "20", "--val-every", "10",
                                  *TINY]]) == 0
    return d


@pytest.fixture
def work(D, tmp_path):
    """A fresh working folder for the subprocess, and the fixture folder's state to compare with after."""
    cwd = tmp_path / "cwd"
    cwd.mkdir()
    before = snapshot(D)
    yield cwd
    assert snapshot(D) == before, "the fixture folder changed"
    assert list(cwd.iterdir()) == [], "a file was written outside the output"


# ------------------------------------------------------------------------------------- a disk that fills: train
def test_train_on_a_disk_that_fills_keeps_the_last_checkpoint(D, tmp_path, work):
    ckpt = (D / "run" / "checkpoint.pt").stat().st_size
    small = sum(p.stat().st_size for p in files_under(D / "run") if p.name != "checkpoint.pt")
    assert small < ckpt // 2  # the reports fit beside one checkpoint; a second checkpoint (its temp file) does not
    with tmpfs(tmp_path / "disk", ckpt + ckpt // 2) as disk:
        out = disk / "run"
        r = toolkit("train", D / "tiny.npz", "--out", out, "--steps", "40", "--val-every", "10", *TINY, cwd=work)
        assert r.returncode == 2, r.stderr
        line = one_error_line(r.stderr)
        assert line == (f"error: no space left on device writing {out}/checkpoint.pt (the checkpoint of step 10 is kept): "
                        "free space and continue with --resume"), line
        kept = torch.load(out / "checkpoint.pt", weights_only=True)
        assert kept["step"] == 10 and kept["history"][-1]["step"] == 10
        assert [p.name for p in disk.rglob("*.tmp*")] == []
        assert sorted(os.listdir(out)) == ["checkpoint.pt", "metrics.csv", "val"]  # no lock, no previous run
        with open(out / "metrics.csv", newline="") as fh:
            rows = list(csv.reader(fh))
        assert tuple(rows[0]) == METRICS_COLUMNS and all(len(row) == len(METRICS_COLUMNS) for row in rows)
        assert r.stdout == ""


def test_train_whose_first_checkpoint_does_not_fit_leaves_nothing(D, tmp_path, work):
    ckpt = (D / "run" / "checkpoint.pt").stat().st_size
    with tmpfs(tmp_path / "disk", ckpt // 2) as disk:
        out = disk / "run"
        r = toolkit("train", D / "tiny.npz", "--out", out, "--steps", "40", "--val-every", "10", *TINY, cwd=work)
        assert r.returncode == 2, r.stderr
        line = one_error_line(r.stderr)
        assert line == f"error: no space left on device writing {out}/checkpoint.pt: free space and run again", line
        assert os.listdir(disk) == []  # the folder the run made is gone with it


# ------------------------------------------------------------------------------------- a disk that fills: render, export
def test_render_to_a_full_disk_stops_at_the_frame_that_does_not_fit(D, tmp_path, work):
    with tmpfs(tmp_path / "disk", PAGE) as disk:
        out = disk / "r"
        r = toolkit("render", D / "run" / "checkpoint.pt", "--out", out, "--frames", "30", "--quiet", cwd=work)
        assert r.returncode == 2, r.stderr
        line = one_error_line(r.stderr)
        assert line.startswith(f"error: no space left on device writing {out}/") and line.endswith(": free space and run again")
        written = files_under(disk)
        assert all(p.suffix in (".png", ".gif") for p in written), written
        for p in written:  # each file there is whole
            assert iio.imread(p).size > 0, p
        failed = Path(line.split(" writing ", 1)[1].split(": free space", 1)[0])
        assert not failed.exists()


EXPORTS = [
    ("mesh-ply", ["mesh", "{ckpt}", "--out", "{out}/m.ply", "--resolution", "32", "--level", "0.01"]),
    ("mesh-obj", ["mesh", "{ckpt}", "--out", "{out}/m.obj", "--resolution", "32", "--level", "0.01"]),
    ("mesh-stl", ["mesh", "{ckpt}", "--out", "{out}/m.stl", "--resolution", "32", "--level", "0.01"]),
    ("mesh-glb", ["mesh", "{ckpt}", "--out", "{out}/m.glb", "--resolution", "32", "--level", "0.01"]),
    ("cameras-ply", ["cameras", "{data}", "--out", "{out}/c.ply"]),
]


@pytest.mark.parametrize("argv", [pytest.param(a, id=i) for i, a in EXPORTS])
def test_export_to_a_full_disk_leaves_no_partial_file(D, tmp_path, work, argv):
    with tmpfs(tmp_path / "disk", PAGE) as disk:
        argv = [a.format(ckpt=D / "run" / "checkpoint.pt", data=D / "tiny.npz", out=disk) for a in argv]
        r = toolkit("export", *argv, cwd=work)
        assert r.returncode == 2, r.stderr
        line = one_error_line(r.stderr)
        assert line == f"error: no space left on device writing {argv[3]}: free space and run again", line
        assert os.listdir(disk) == []


# ------------------------------------------------------------------------------------- a run folder removed mid-run
@pytest.mark.parametrize("flags", [pytest.param(["--val-every", "100000", "--log-every", "100000"], id="checkpoints-only"),
                                   pytest.param(["--val-every", "2", "--log-every", "1"], id="validating")])
def test_run_folder_removed_mid_run_is_one_line_and_not_made_again(D, tmp_path, work, flags):
    out = tmp_path / "parent" / "run"
    env = dict(os.environ, PYTHONPATH=str(ROOT), MPLBACKEND="Agg", OMP_NUM_THREADS="1")
    proc = subprocess.Popen([sys.executable, "-m", "toolkit", "train", str(D / "tiny.npz"), "--out", str(out), "--steps",
                             "100000", "--checkpoint-every", "2", *flags, *TINY], cwd=work, env=env,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        deadline = time.time() + 120
        while not ((out / "metrics.csv").exists() and (out / "checkpoint.pt").exists()):
            assert proc.poll() is None and time.time() < deadline, "the run ended before it wrote its checkpoint"
            time.sleep(0.01)
        for _ in range(100):  # the run may add a file while the tree is removed: again until it is gone
            shutil.rmtree(out, ignore_errors=True)
            if not out.exists():
                break
        stdout, stderr = proc.communicate(timeout=300)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    assert proc.returncode == 2, stderr
    line = one_error_line(stderr)
    assert line.startswith(f"error: the run folder {out} was removed while the run wrote to it"), line
    assert stdout == "" and not out.exists() and os.listdir(out.parent) == []


# ------------------------------------------------------------------------------------- appended logs: whole rows
def test_a_row_the_disk_takes_only_in_part_is_taken_back(tmp_path):
    with tmpfs(tmp_path / "disk", 4 * PAGE) as disk:
        log = disk / "metrics.csv"
        append_row(log, {"step": 1}, METRICS_COLUMNS)
        with open(log, "a") as fh:  # the log ends a few bytes before a page boundary
            fh.write("#" * (PAGE - log.stat().st_size - 4) + "\r\n")
        fd = os.open(disk / "filler", os.O_WRONLY | os.O_CREAT)  # and the disk is full beyond it
        try:
            with contextlib.suppress(OSError):
                while os.write(fd, b"\0" * PAGE):
                    pass
        finally:
            os.close(fd)
        before = log.read_bytes()
        with pytest.raises(WriteError) as caught:
            append_row(log, {"step": 2, "loss": 0.123456789, "seconds": 12.5}, METRICS_COLUMNS)
        assert caught.value.errno == errno.ENOSPC and caught.value.filename == str(log)
        assert log.read_bytes() == before  # the part that fitted is gone again


def test_appending_to_a_removed_folder_does_not_make_it_again(tmp_path):
    with pytest.raises(WriteError) as caught:
        append_row(tmp_path / "gone" / "metrics.csv", {"step": 1}, METRICS_COLUMNS)
    assert write_failure(caught.value)[0].startswith(f"the folder {tmp_path / 'gone'} was removed")
    with pytest.raises(WriteError):
        with atomic_path(tmp_path / "gone" / "checkpoint.pt", parents=False):
            pass
    assert os.listdir(tmp_path) == []


def test_append_row_writes_the_header_into_a_new_file_and_one_write_a_row(tmp_path, monkeypatch):
    writes = []
    real_write = os.write
    monkeypatch.setattr(_atomic.os, "write", lambda fd, data: writes.append(data) or real_write(fd, data))
    log = tmp_path / "cameras.csv"
    append_row(log, {"step": 1, "loss": 0.5}, ("step", "loss"))
    append_row(log, {"step": 2}, ("step", "loss"))
    assert writes == [b"step,loss\r\n1,0.5\r\n", b"2,\r\n"]
    assert log.read_bytes() == b"".join(writes)


# ------------------------------------------------------------------------------------- a quota, a read-only disk
@pytest.mark.parametrize("code, words", [(errno.EDQUOT, "disk quota exceeded writing"),
                                         (errno.EROFS, "the file system is read-only")])
def test_quota_and_read_only_at_the_moment_of_writing_are_one_line(D, tmp_path, monkeypatch, capsys, code, words):
    def refuse(fd):  # where a network file system reports them: when the data reaches the disk
        raise OSError(code, os.strerror(code))

    monkeypatch.setattr(_atomic.os, "fsync", refuse)
    out = tmp_path / "c.ply"
    capsys.readouterr()
    rc = main(["export", "cameras", str(D / "tiny.npz"), "--out", str(out)])
    err = [line for line in capsys.readouterr().err.splitlines() if line.strip()]
    assert rc == 2 and len(err) == 1 and err[0].startswith("error: "), err
    assert words in err[0] and str(out) in err[0], err
    assert os.listdir(tmp_path) == []


def test_other_errors_are_not_called_disk_faults(tmp_path):
    assert write_failure(ValueError("bad")) is None
    assert write_failure(FileNotFoundError(errno.ENOENT, "No such file", str(tmp_path / "in.npz"))) is None
    assert write_failure(PermissionError(errno.EACCES, "Permission denied", "x")) is None
