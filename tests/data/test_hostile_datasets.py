"""Hostile datasets and work too large for the machine: refused before anything is allocated.

A table of command lines in the form of ``tests/pipelines/test_hostile_input.py`` (exit 2, one
``error:`` line holding the words, no traceback, nothing on stdout, the fixture folder byte-identical,
nothing created), some under a pretended amount of free memory; then the behaviours behind the rows:
the crafted zip bomb refused without the process's memory growing, unknown keys warned, the
estimates against what the models really allocate, and sane work accepted on the real numbers.
"""

from __future__ import annotations

import io
import subprocess
import sys
import zipfile
from pathlib import Path

import numpy as np
import pytest
from numpy.lib import format as npy_format

from toolkit import memory
from toolkit.cameras import orbit_poses
from toolkit.data import load_npz
from toolkit.data.npz_headers import npz_members
from toolkit.errors import ToolkitError
from toolkit.models import build_model, model_config

from hostile_fixtures import TINY, assert_refused, good_dataset_and_run, run_cli

BOMB_SHAPE = (600, 256, 256, 3)


def _base(n=2):
    return {"images_train": np.zeros((n, 4, 4, 3), np.uint8), "c2ws_train": orbit_poses(n, 4.0).numpy(),
            "focal": np.float32(5.0)}


def _member(z: zipfile.ZipFile, key: str, header: dict, data: bytes) -> None:
    buf = io.BytesIO()
    npy_format.write_array_header_1_0(buf, header)
    z.writestr(f"{key}.npy", buf.getvalue() + data)


def _declared(path: Path, shape, compression=zipfile.ZIP_DEFLATED, data: bytes = b"\0" * 1000) -> Path:
    """An npz whose images_train header declares ``shape`` but holds ``data``."""
    with zipfile.ZipFile(path, "w", compression) as z:
        _member(z, "images_train", {"descr": "|u1", "fortran_order": False, "shape": tuple(shape)}, data)
        for key, value in _base().items():
            if key != "images_train":
                buf = io.BytesIO()
                np.save(buf, value)
                z.writestr(f"{key}.npy", buf.getvalue())
    return path


@pytest.fixture(scope="module")
def F(tmp_path_factory):
    """The fixture folder: a good dataset and a run trained on it, and the hostile datasets."""
    f = tmp_path_factory.mktemp("datasets")
    good_dataset_and_run(f)
    base = _base(BOMB_SHAPE[0])
    np.savez_compressed(f / "bomb.npz", **dict(base, images_train=np.zeros(BOMB_SHAPE, np.uint8)))
    _declared(f / "huge.npz", (1_000_000, 1000, 1000, 3))  # 3e12 elements in a file of a few hundred bytes
    _declared(f / "truncated.npz", (100, 64, 64, 3), zipfile.ZIP_STORED, b"\7" * 5000)
    np.savez(f / "plain.npz", **dict(_base(20), images_train=np.full((20, 128, 128, 3), 9, np.uint8)))
    b = _base()
    b["imgs_train"] = b.pop("images_train")
    np.savez(f / "imgs_train.npz", **b, images_val=np.zeros((1, 4, 4, 3), np.uint8), c2ws_val=orbit_poses(1, 4.0).numpy())
    np.savez(f / "Focal.npz", **{("Focal" if k == "focal" else k): v for k, v in _base().items()})
    np.savez(f / "imgs_val.npz", **_base(), imgs_val=np.zeros((1, 4, 4, 3), np.uint8), c2ws_val=orbit_poses(1, 4.0).numpy(),
             notes=np.zeros(3))
    return f


def pretend_available(monkeypatch, nbytes):
    """Every memory check sees ``nbytes`` free."""
    monkeypatch.setattr(memory, "available_bytes", lambda device=None, **kwargs: nbytes)


MB = 1_000_000
# (id, argv with {F} the fixture folder and {T} a fresh folder, the memory pretended free (None: the
# machine's own), words the error line must hold)
CASES = [
    ("npz-zip-bomb", ["train", "{F}/bomb.npz", "--out", "{T}/o", *TINY], None,
     ["bomb.npz", "images_train of shape (600, 256, 256, 3) uint8", "inflate", "zip bomb"]),
    ("npz-declares-3e12-elements", ["train", "{F}/huge.npz", "--out", "{T}/o", *TINY], None,
     ["huge.npz", "images_train of shape (1000000, 1000, 1000, 3) uint8", "GB of memory", "available"]),
    ("npz-larger-than-memory", ["train", "{F}/plain.npz", "--out", "{T}/o", *TINY], 2 * MB,
     ["plain.npz", "images_train of shape (20, 128, 128, 3) uint8", "MB of memory", "(2 MB available)"]),
    ("npz-truncated-member", ["train", "{F}/truncated.npz", "--out", "{T}/o", *TINY], None,
     ["truncated.npz", "images_train of shape (100, 64, 64, 3) uint8", "declares", "holds 5 KB", "truncated"]),
    ("npz-misspelt-images-train", ["train", "{F}/imgs_train.npz", "--out", "{T}/o", *TINY], None,
     ["lacks 'images_train' but holds 'imgs_train'", "did you mean 'images_train'?"]),
    ("npz-misspelt-focal", ["train", "{F}/Focal.npz", "--out", "{T}/o", *TINY], None,
     ["lacks 'focal' but holds 'Focal'"]),
    ("train-fast-resolution-512-small-memory",
     ["train", "{F}/good.npz", "--out", "{T}/o", "--model", "fast", "--quiet", "--set", "resolution=512"], 100 * MB,
     ["training the fast model", "GB of memory", "(100 MB available)"]),
    ("train-vanilla-huge-width", ["train", "{F}/good.npz", "--out", "{T}/o", "--set", "width=10000000", *TINY[2:]], None,
     ["training the vanilla model", "GB of memory", "available"]),
    ("train-resume-small-memory", ["train", "{F}/good.npz", "--out", "{F}/run", "--resume", "--steps", "4", *TINY], 1 * MB,
     ["training the vanilla model", "MB of memory", "(1 MB available)"]),
    ("render-scale-small-memory", ["render", "{F}/run/checkpoint.pt", "--out", "{T}/r", "--scale", "16", "--quiet"], 4 * MB,
     ["rendering 60 frames of 128x128 (rgb, chunk 8192)", "MB of memory", "(4 MB available)"]),
]


@pytest.mark.parametrize("argv, available, words", [pytest.param(a, m, w, id=i) for i, a, m, w in CASES])
def test_hostile_dataset_or_work_gets_one_line_and_changes_nothing(F, tmp_path, monkeypatch, capsys, argv, available, words):
    if available is not None:
        pretend_available(monkeypatch, available)
    assert_refused(F, argv, words, tmp_path, monkeypatch, capsys, "{F}")


RSS_PROBE = """
import resource, sys
from toolkit.data import load_npz
from toolkit.errors import ToolkitError
before = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
try:
    load_npz(sys.argv[1])
    print("loaded")
except ToolkitError as e:
    print("refused:", e)
print(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss - before)
"""


def test_the_zip_bomb_is_refused_before_the_memory_it_declares_is_touched(F):
    declared = sum(m.nbytes for m in npz_members(F / "bomb.npz").values())
    res = subprocess.run([sys.executable, "-c", RSS_PROBE, str(F / "bomb.npz")], capture_output=True, text=True,
                         cwd=Path(__file__).resolve().parents[2], timeout=120)
    assert res.returncode == 0, res.stderr
    verdict, grown_kb = res.stdout.strip().splitlines()
    assert verdict.startswith("refused:") and "zip bomb" in verdict, verdict
    assert int(grown_kb) * 1024 < declared / 10, f"peak RSS grew {grown_kb} kB reading a file that declares {declared} bytes"


def test_unknown_keys_are_warned_with_the_key_they_nearly_spell(F, capsys):
    ds = load_npz(F / "imgs_val.npz")
    err = capsys.readouterr().err.splitlines()
    assert err == [f"warning: {F / 'imgs_val.npz'}: unknown key 'imgs_val' ignored (did you mean 'images_val'?)",
                   f"warning: {F / 'imgs_val.npz'}: unknown key 'notes' ignored"]
    assert ds.val is not None and ds.val.images is None  # the misspelt images never reach the val split
    load_npz(F / "good.npz")
    assert capsys.readouterr().err == ""


def test_a_warning_is_one_stderr_line_of_a_run_that_trains(F, tmp_path, capsys):
    rc, out, err = run_cli(["train", F / "imgs_val.npz", "--out", tmp_path / "o", "--steps", "1", *TINY], capsys)
    assert rc == 0 and (tmp_path / "o" / "checkpoint.pt").is_file()
    assert err == [f"warning: {F / 'imgs_val.npz'}: unknown key 'imgs_val' ignored (did you mean 'images_val'?)",
                   f"warning: {F / 'imgs_val.npz'}: unknown key 'notes' ignored"]


def test_headers_are_read_without_loading_the_arrays(F):
    m = npz_members(F / "huge.npz")["images_train"]
    assert m.shape == (1_000_000, 1000, 1000, 3) and m.nbytes == 3 * 10 ** 12 and m.compressed
    m = npz_members(F / "plain.npz")["images_train"]
    assert m.nbytes == 20 * 128 * 128 * 3 and not m.compressed and m.size == m.header + m.nbytes


def test_available_memory_falls_back_to_sysconf_without_meminfo(tmp_path):
    fallback = memory.available_bytes(meminfo=str(tmp_path / "no_meminfo"))
    assert 0 < fallback <= memory.os.sysconf("SC_PHYS_PAGES") * memory.os.sysconf("SC_PAGE_SIZE")
    assert memory.available_bytes() > 0


@pytest.mark.parametrize("cfg", [
    {"model": "vanilla", "width": 32, "depth": 3, "skips": [1]},
    {"model": "hierarchical", "width": 16, "depth": 2, "skips": [], "background_model": "room"},
    {"model": "fast", "resolution": 24, "coarse_resolution": 0, "occupancy_resolution": 8},
], ids=["vanilla", "hierarchical-room", "fast"])
def test_the_counted_model_is_the_model_built(cfg):
    model = build_model(cfg)
    params = sum(p.numel() * p.element_size() for p in model.parameters())
    buffers = sum(b.numel() * b.element_size() for b in model.buffers())
    assert memory.model_bytes(cfg) == (params, buffers)
    assert memory.training_bytes(cfg) == 4 * params + buffers


def test_a_coarse_start_is_counted_at_its_final_resolution():
    coarse = {"model": "fast", "resolution": 32, "coarse_resolution": 16, "occupancy_resolution": 8}
    assert memory.model_bytes(coarse) == memory.model_bytes(dict(coarse, coarse_resolution=0))
    assert memory.model_bytes(coarse)[0] > memory.model_bytes(dict(coarse, resolution=16))[0]


def test_render_estimate_grows_with_frames_scale_and_chunk():
    model = build_model({"model": "vanilla", "width": 16, "depth": 2, "skips": [], "num_samples": 8})
    base = memory.render_bytes(model, 10, 64, 64)
    assert memory.render_bytes(model, 20, 64, 64) > base
    assert memory.render_bytes(model, 10, 128, 128) > base
    assert memory.render_bytes(model, 10, 64, 64, chunk=256) < base
    assert memory.render_bytes(model, 10, 64, 64, ("rgb", "depth")) > base


def test_sane_work_is_accepted_on_the_real_numbers(F, tmp_path, capsys):
    for name in ("vanilla", "hierarchical", "fast"):  # the presets as shipped fit this machine
        memory.check_fits(name, memory.training_bytes(model_config(name)))
    rc, _, err = run_cli(["train", F / "good.npz", "--out", tmp_path / "fast", "--model", "fast", "--steps", "1", "--quiet"], capsys)
    assert rc == 0 and err == [] and (tmp_path / "fast" / "checkpoint.pt").is_file()
    rc, _, err = run_cli(["render", F / "run" / "checkpoint.pt", "--out", tmp_path / "r", "--max-frames", "2", "--quiet"], capsys)
    assert rc == 0 and err == [] and (tmp_path / "r" / "rgb" / "0001.png").is_file()


def test_check_fits_names_the_work_and_both_sizes():
    with pytest.raises(ToolkitError, match=r"^a render needs 8.6 GB of memory, more than this machine can spare \(1 GB available\)$"):
        memory.check_fits("a render", 8_600_000_000, available=10 ** 9)
    assert memory.check_fits("a render", 700_000_000, available=10 ** 9) == 700_000_000


def test_the_real_lego_file_passes_its_checks_without_a_warning(capsys):
    from conftest import LEGO_FILE, data_dir

    path = data_dir() / LEGO_FILE
    if not path.is_file():
        pytest.skip(f"real data {path} not found (set TOOLKIT_DATA to the folder holding {LEGO_FILE})")
    ds = load_npz(path)
    assert capsys.readouterr().err == "" and ds.train.images is not None and ds.val is not None
