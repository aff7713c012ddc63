"""The hostile-input tables' shared checks: a fixture folder's snapshot, the CLI run in-process, and the
rule every table row asserts (exit 2, one ``error:`` line holding the row's words, no traceback, empty
stdout, the fixture folder byte-for-byte as it was, nothing created in a fresh working folder)."""

from __future__ import annotations

import hashlib
import os
from pathlib import Path

from toolkit.cli import main
from toolkit.data.demo_scene import make_demo_dataset

TINY = ["--set", "width=16", "depth=2", "num_samples=8", "batch_rays=64", "--quiet"]  # a model trained in seconds


def snapshot(folder: Path) -> dict:
    """Every entry under ``folder``, links not followed: a file's hash and stat, a link's target, a folder."""
    out = {}
    for dirpath, dirnames, filenames in os.walk(folder):
        for name in sorted(dirnames + filenames):
            p = Path(dirpath) / name
            st = p.lstat()
            rel = str(p.relative_to(folder))
            if p.is_symlink():
                out[rel] = ("link", os.readlink(p))
            elif p.is_file():
                out[rel] = (hashlib.sha256(p.read_bytes()).hexdigest(), st.st_size, st.st_mtime_ns, st.st_mode)
            else:
                out[rel + "/"] = ("dir", st.st_mode)
    return out


def run_cli(argv, capsys):
    """``toolkit.cli.main(argv)`` in-process: ``(exit status, stdout, stderr lines)``."""
    capsys.readouterr()
    rc = main([str(a) for a in argv])
    cap = capsys.readouterr()
    return rc, cap.out, [line for line in cap.err.splitlines() if line.strip()]


def assert_refused(fixtures: Path, argv, words, tmp_path: Path, monkeypatch, capsys, mark: str = "{F}") -> str:
    """Run the row ``argv`` (``mark`` standing for ``fixtures``, ``{T}`` for a fresh working folder)
    and assert the table's rule; returns the error line."""
    fresh = tmp_path / "fresh"
    fresh.mkdir()
    monkeypatch.chdir(fresh)
    before = snapshot(fixtures)
    rc, out, err = run_cli([str(a).replace(mark, str(fixtures)).replace("{T}", str(fresh)) for a in argv], capsys)
    assert rc == 2, (rc, out, err)
    assert len(err) == 1 and err[0].startswith("error: "), err
    assert "Traceback" not in err[0]
    for w in words:
        assert w in err[0], (w, err[0])
    assert out == ""
    assert snapshot(fixtures) == before, "the fixture folder changed"
    assert list(fresh.iterdir()) == [], "a failed command left files behind"
    return err[0]


def good_dataset_and_run(folder: Path) -> None:
    """``folder/good.npz`` (a tiny demo scene) and ``folder/run`` (two steps of a :data:`TINY` model on it)."""
    make_demo_dataset(folder / "good.npz", size=8, n_train=3, n_val=1, n_test=2)
    assert main(["train", str(folder / "good.npz"), "--out", str(folder / "run"), "--steps", "2", "--val-every", "2",
                 *TINY]) == 0
