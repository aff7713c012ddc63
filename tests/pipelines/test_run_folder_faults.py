"""Faults of the run folder (toolkit/pipelines/run_folder.py, run_journal.py): crashes, a full disk,
SIGKILL at the worst moments, and hostile folders. Each case is a row: its exit status or exception,
one error line without a traceback, nothing outside the run changed, fixtures byte-identical where
they should be. The kill cases run ``toolkit train`` for real and kill it with SIGKILL.
"""

from __future__ import annotations

import errno
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import torch

from toolkit.cli import main

from hostile_fixtures import run_cli, snapshot
from pipeline_fixtures import ROOT, TINY_MODEL, tiny_dataset

TINY = [*TINY_MODEL, "--quiet"]


def step_of(path: Path) -> int:
    return torch.load(path, weights_only=True)["step"]


@pytest.fixture(scope="module")
def D(tmp_path_factory):
    """A tiny dataset and a run of 20 steps on it (checkpoints at 10 and 20)."""
    d = tmp_path_factory.mktemp("faults")
    tiny_dataset(d)
    assert main([str(a) for a in ["train", d / "tiny.npz", "--out", d / "run", "--steps", "20", "--val-every", "10", *TINY]]) == 0
    return d


def copy_run(D, tmp_path) -> Path:
    out = tmp_path / "run"
    shutil.copytree(D / "run", out, copy_function=shutil.copy2)
    return out


def fail_at(monkeypatch, target, name, nth, error):
    """Make ``target.name`` raise ``error`` at its ``nth`` call (the calls before go through)."""
    original, calls = getattr(target, name), []

    def wrapper(*a, **k):
        calls.append(1)
        if len(calls) == nth:
            raise error
        return original(*a, **k)

    monkeypatch.setattr(target, name, wrapper)


def crash_at_step(monkeypatch, step):
    import toolkit.pipelines.train_nerf as tn

    original = tn.train_step

    def wrapper(state, *a, **k):
        result = original(state, *a, **k)
        if state.step == step:
            raise RuntimeError("CUDA error: an illegal memory access was encountered")
        return result

    monkeypatch.setattr(tn, "train_step", wrapper)


# ------------------------------------------------------------------------------ 1-2: crashes and a full disk
def test_1_fresh_run_crashing_after_its_checkpoint_keeps_it(D, tmp_path, monkeypatch, capsys):
    crash_at_step(monkeypatch, 65)
    out = tmp_path / "new" / "run"
    rc, _, err = run_cli(["train", D / "tiny.npz", "--out", out, "--steps", "200", "--val-every", "20", *TINY], capsys)
    assert rc == 2 and len(err) == 1 and "Traceback" not in err[0], err
    assert f"the run in {out} failed at step 65 (RuntimeError: CUDA error" in err[0], err
    assert err[0].endswith("the checkpoint of step 60 is kept; continue with --resume"), err
    assert step_of(out / "checkpoint.pt") == 60
    assert sorted(os.listdir(out)) == ["checkpoint.pt", "metrics.csv", "val"]
    monkeypatch.undo()
    rc, _, err = run_cli(["train", D / "tiny.npz", "--out", out, "--steps", "70", "--val-every", "20", "--resume", *TINY], capsys)
    assert rc == 0 and step_of(out / "checkpoint.pt") == 70, err


def test_1_fresh_run_crashing_before_its_checkpoint_leaves_nothing(D, tmp_path, monkeypatch, capsys):
    crash_at_step(monkeypatch, 5)
    out = tmp_path / "new" / "run"
    with pytest.raises(RuntimeError, match="illegal memory access"):
        run_cli(["train", D / "tiny.npz", "--out", out, "--steps", "200", "--val-every", "20", *TINY], capsys)
    assert list(tmp_path.iterdir()) == []  # the folders the run created are gone


def test_2_resumed_run_whose_disk_fills_keeps_its_checkpoints(D, tmp_path, monkeypatch, capsys):
    import toolkit.pipelines.train_state as ts

    out = copy_run(D, tmp_path)
    full = OSError(errno.ENOSPC, "No space left on device")
    fail_at(monkeypatch, ts, "save_checkpoint", 2, full)  # step 40 is written, step 60 finds the disk full
    rc, _, err = run_cli(["train", D / "tiny.npz", "--out", out, "--steps", "80", "--val-every", "20", "--resume", *TINY],
                      capsys)
    assert rc == 2 and len(err) == 1, err
    assert err[0] == "error: no space left on device writing an output (the checkpoint of step 40 is kept): free space " \
                     "and continue with --resume", err
    assert step_of(out / "checkpoint.pt") == 40
    assert sorted(os.listdir(out)) == ["checkpoint.pt", "metrics.csv", "psnr.png", "val"]  # no .previous-run, no temp


def test_2_resumed_run_whose_disk_fills_at_its_first_checkpoint_leaves_the_folder_as_it_was(D, tmp_path, monkeypatch,
                                                                                            capsys):
    import toolkit.pipelines.train_state as ts

    out = copy_run(D, tmp_path)
    before, outside = snapshot(out), snapshot(D)
    fail_at(monkeypatch, ts, "save_checkpoint", 1, OSError(errno.ENOSPC, "No space left on device"))
    for flag in ("--resume", "--overwrite"):
        rc, _, err = run_cli(["train", D / "tiny.npz", "--out", out, "--steps", "80", "--val-every", "20", flag, *TINY], capsys)
        assert rc == 2 and err == ["error: no space left on device writing an output: free space and run again"], err
        assert snapshot(out) == before, flag
        monkeypatch.undo()
        fail_at(monkeypatch, ts, "save_checkpoint", 1, OSError(errno.ENOSPC, "No space left on device"))
    assert snapshot(D) == outside


# ------------------------------------------------------------------------------ 3-4: recovery after a kill (in-process)
def test_3_leftover_previous_run_comes_back_before_the_resume_check(D, tmp_path, capsys):
    out = copy_run(D, tmp_path)
    before = snapshot(out)
    (out / ".previous-run").mkdir()  # what SIGKILL leaves after --overwrite set the old run aside and began anew
    for e in ("checkpoint.pt", "metrics.csv", "psnr.png", "val"):
        os.replace(out / e, out / ".previous-run" / e)
    (out / "metrics.csv").write_text("step,seconds\n1,0.1\n")
    (out / "val").mkdir()
    rc, _, err = run_cli(["train", D / "tiny.npz", "--out", out, "--steps", "1", *TINY], capsys)
    assert rc == 2 and len(err) == 1 and "already holds a run" in err[0], err
    assert snapshot(out) == before  # the old run came back whole, the killed one's files went
    rc, _, err = run_cli(["train", D / "tiny.npz", "--out", out, "--steps", "22", "--val-every", "10", "--resume", *TINY],
                      capsys)
    assert rc == 0 and step_of(out / "checkpoint.pt") == 22, err


def test_3_leftover_previous_run_beside_a_newer_checkpoint_is_discarded(D, tmp_path, capsys):
    out = copy_run(D, tmp_path)
    (out / ".previous-run").mkdir()
    for e in ("metrics.csv", "psnr.png"):  # killed while deleting it after the new run's first checkpoint
        shutil.copy2(out / e, out / ".previous-run" / e)
    (out / ".previous-run" / "metrics.csv").write_text("step\nold\n")
    new = snapshot(out)
    rc, _, err = run_cli(["train", D / "tiny.npz", "--out", out, "--steps", "1", *TINY], capsys)
    assert rc == 2 and "already holds a run" in err[0], err
    assert snapshot(out) == {k: v for k, v in new.items() if not k.startswith(".previous-run")}


def test_3_half_set_aside_run_is_merged_back(D, tmp_path, capsys):
    out = copy_run(D, tmp_path)
    before = snapshot(out)
    (out / ".previous-run.partial").mkdir()  # SIGKILL while --overwrite moved the old run aside
    os.replace(out / "checkpoint.pt", out / ".previous-run.partial" / "checkpoint.pt")
    shutil.copy2(out / "metrics.csv", out / ".previous-run.partial" / "metrics.csv")  # and --resume copied it
    rc, _, err = run_cli(["train", D / "tiny.npz", "--out", out, "--steps", "1", *TINY], capsys)
    assert rc == 2 and "already holds a run" in err[0], err
    assert snapshot(out) == before


def test_4_stale_temp_files_are_swept(D, tmp_path, capsys):
    out = copy_run(D, tmp_path)
    (out / "checkpoint.ptk2j4_9zq.tmp").write_bytes(os.urandom(4096))
    (out / "metrics.csvabcdefgh.tmp").write_text("step\n")
    (out / "notes.tmp").write_text("mine")  # not a name atomic_path makes: left alone
    rc, _, err = run_cli(["train", D / "tiny.npz", "--out", out, "--steps", "21", "--val-every", "10", "--resume", *TINY],
                      capsys)
    assert rc == 0, err
    assert sorted(os.listdir(out)) == ["checkpoint.pt", "metrics.csv", "notes.tmp", "psnr.png", "val"]


# ------------------------------------------------------------------------------ 5-6: hostile folders
def _link_previous_run(out, victim):
    os.symlink(victim, out / ".previous-run")


def _link_inside_previous_run(out, victim):
    (out / ".previous-run").mkdir()
    os.symlink(victim, out / ".previous-run" / "val")


def _stranger_in_previous_run(out, victim):
    (out / ".previous-run").mkdir()
    (out / ".previous-run" / "notes.txt").write_text("x")


def _link(name, to_file=True):
    def make(out, victim):
        target = victim / "secret.txt" if to_file else victim
        if os.path.lexists(out / name):
            shutil.rmtree(out / name) if (out / name).is_dir() else (out / name).unlink()
        os.symlink(target, out / name)
    return make


def _val_file_link(out, victim):
    os.symlink(victim / "secret.txt", out / "val" / "step_000030.png")


def _val_is_a_file(out, victim):
    shutil.rmtree(out / "val")
    (out / "val").write_text("not a folder")


def _checkpoint_is_a_folder(out, victim):
    (out / "checkpoint.pt").unlink()
    (out / "checkpoint.pt").mkdir()


def _lock_fifo(out, victim):
    os.mkfifo(out / ".lock")


def _metrics_hard_link(out, victim):
    (out / "metrics.csv").unlink()
    os.link(victim / "secret.txt", out / "metrics.csv")


def _temp_link(out, victim):
    os.symlink(victim / "secret.txt", out / "checkpoint.pt01234567.tmp")


HOSTILE = [
    ("previous-run-link", _link_previous_run, ".previous-run is a symbolic link"),
    ("previous-run-val-link", _link_inside_previous_run, ".previous-run/val is a symbolic link"),
    ("previous-run-stranger", _stranger_in_previous_run, ".previous-run/notes.txt is not a file a run writes"),
    ("lock-link", _link(".lock"), ".lock is a symbolic link"),
    ("lock-fifo", _lock_fifo, ".lock is not a regular file"),
    ("psnr-link", _link("psnr.png"), "psnr.png is a symbolic link"),
    ("val-link", _link("val", to_file=False), "val is a symbolic link"),
    ("val-png-link", _val_file_link, "val/step_000030.png is a symbolic link"),
    ("metrics-link", _link("metrics.csv"), "metrics.csv is a symbolic link"),
    ("checkpoint-link", _link("checkpoint.pt"), "checkpoint.pt is a symbolic link"),
    ("temp-link", _temp_link, "checkpoint.pt01234567.tmp is a symbolic link"),
    ("val-is-a-file", _val_is_a_file, "val is not a folder"),
    ("checkpoint-is-a-folder", _checkpoint_is_a_folder, "checkpoint.pt is not a regular file"),
    ("metrics-hard-link", _metrics_hard_link, "metrics.csv has 1 other hard link(s)"),
]


@pytest.mark.parametrize("flag", ["--overwrite", "--resume", None])
@pytest.mark.parametrize("make, words", [pytest.param(m, w, id=i) for i, m, w in HOSTILE])
def test_5_6_hostile_entries_are_refused_before_anything_is_touched(D, tmp_path, capsys, make, words, flag):
    victim = tmp_path / "victim"  # what lies outside the run folder
    (victim / "inner").mkdir(parents=True)
    (victim / "secret.txt").write_text("do not touch\n")
    (victim / "inner" / "data.bin").write_bytes(os.urandom(64))
    out = copy_run(D, tmp_path)
    make(out, victim)
    before, outside, fixtures = snapshot(out), snapshot(victim), snapshot(D)
    argv = ["train", D / "tiny.npz", "--out", out, "--steps", "40", "--val-every", "10", *TINY] + ([flag] if flag else [])
    rc, _, err = run_cli(argv, capsys)
    assert rc == 2 and len(err) == 1 and err[0].startswith("error: ") and "Traceback" not in err[0], err
    assert f"{out}/{words}" in err[0] and "give another --out" in err[0], err
    assert snapshot(out) == before, "the run folder changed"
    assert snapshot(victim) == outside, "a file outside the run changed"
    assert snapshot(D) == fixtures


# ------------------------------------------------------------------------------ 3-4 for real: SIGKILL
def _start(*args) -> subprocess.Popen:
    env = dict(os.environ, PYTHONPATH=str(ROOT), MPLBACKEND="Agg", OMP_NUM_THREADS="1")
    return subprocess.Popen([sys.executable, "-m", "toolkit", *map(str, args)], env=env, cwd=ROOT,
                            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)


def _kill_when(proc, ready, timeout=120, poll=0.0005) -> bool:
    """SIGKILL ``proc`` as soon as ``ready()``; ``False`` if it ended first."""
    deadline = time.time() + timeout
    while time.time() < deadline:
        if ready():
            proc.send_signal(signal.SIGKILL)
            proc.wait(timeout=30)
            return True
        if proc.poll() is not None:
            return False
        time.sleep(poll)
    proc.kill()
    proc.wait(timeout=30)
    raise AssertionError("the run never reached the point to kill it at")


def _resume(D, out, steps, *extra):
    env = dict(os.environ, PYTHONPATH=str(ROOT), MPLBACKEND="Agg", OMP_NUM_THREADS="1")
    return subprocess.run([sys.executable, "-m", "toolkit", "train", str(D / "tiny.npz"), "--out", str(out), "--steps",
                           str(steps), "--val-every", "10", "--resume", *TINY, *extra], capture_output=True, text=True,
                          env=env, cwd=ROOT, timeout=300)


@pytest.mark.slow
def test_3_sigkill_during_overwrite_then_resume_continues_the_old_run(D, tmp_path):
    out = copy_run(D, tmp_path)
    old_rows = (out / "metrics.csv").read_text().splitlines()
    proc = _start("train", D / "tiny.npz", "--out", out, "--steps", "100000", "--val-every", "100000", "--overwrite", *TINY)
    # killed after the new run wrote metrics rows and before its first checkpoint
    assert _kill_when(proc, lambda: (out / ".previous-run").is_dir() and (out / "metrics.csv").is_file()
                      and len((out / "metrics.csv").read_text().splitlines()) >= 3 and not (out / "checkpoint.pt").exists())
    assert not (out / "checkpoint.pt").exists() and (out / ".previous-run" / "checkpoint.pt").is_file()
    r = _resume(D, out, 25)
    assert r.returncode == 0, r.stderr
    assert step_of(out / "checkpoint.pt") == 25
    rows = (out / "metrics.csv").read_text().splitlines()
    assert rows[:len(old_rows)] == old_rows  # the old run's metrics came back and were continued
    assert not (out / ".previous-run").exists()


@pytest.mark.slow
def test_3_sigkill_after_the_overwrites_first_checkpoint_resumes_the_new_run(D, tmp_path):
    out = copy_run(D, tmp_path)
    proc = _start("train", D / "tiny.npz", "--out", out, "--steps", "100000", "--val-every", "100000",
                  "--checkpoint-every", "3", "--overwrite", *TINY)
    moved = []  # the old checkpoint is set aside first; the one that appears after is the new run's

    def new_checkpoint():
        moved.extend([1] if not (out / "checkpoint.pt").exists() else [])
        return bool(moved) and (out / "checkpoint.pt").exists()

    assert _kill_when(proc, new_checkpoint)
    r = _resume(D, out, 7)
    assert r.returncode == 0, r.stderr
    ckpt = torch.load(out / "checkpoint.pt", weights_only=True)
    assert ckpt["step"] == 7 and 20 not in [row["step"] for row in ckpt["history"]]  # the new run, not the old
    assert not (out / ".previous-run").exists()


@pytest.mark.slow
def test_4_sigkill_during_a_checkpoint_write_leaves_no_temp_file(D, tmp_path):
    out = tmp_path / "run"
    # a wider model, a checkpoint every step: its write takes long enough to be caught in the act
    wide = ["--width", "256", "--depth", "6", "--checkpoint-every", "1"]

    def temps():
        return [n for n in os.listdir(out) if n.endswith(".tmp")] if out.is_dir() else []

    for attempt in range(8):
        proc = _start("train", D / "tiny.npz", "--out", out, "--steps", "100000", "--val-every", "100000", *TINY, *wide,
                      *(["--resume"] if (out / "checkpoint.pt").exists() else []))
        assert _kill_when(proc, lambda: (out / "checkpoint.pt").exists() and bool(temps()))
        if temps():
            break
    assert temps() and temps()[0].startswith("checkpoint.pt"), "no checkpoint write was caught"
    r = _resume(D, out, step_of(out / "checkpoint.pt") + 1, *wide)
    assert r.returncode == 0, r.stderr
    assert temps() == []
