"""Bad input to the commands: a one-line error, a non-zero exit, nothing half-written."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from pipeline_fixtures import TINY_MODEL, run_toolkit, tiny_dataset


def assert_one_line_error(proc, *words):
    assert proc.returncode == 2, proc.stderr
    lines = [l for l in proc.stderr.strip().splitlines() if l.strip()]
    assert len(lines) == 1 and lines[0].startswith("error: "), proc.stderr
    for w in words:
        assert w in lines[0], (w, lines[0])


@pytest.fixture(scope="module")
def data(tmp_path_factory):
    return tiny_dataset(tmp_path_factory.mktemp("d"))


def test_missing_file(tmp_path):
    out = tmp_path / "out"
    assert_one_line_error(run_toolkit("train", tmp_path / "nope.npz", "--out", out, check_rc=None), "no such file")
    assert not out.exists()


def test_npz_without_keys(tmp_path):
    np.savez(tmp_path / "bad.npz", images_train=np.zeros((2, 4, 4, 3), np.uint8))
    out = tmp_path / "out"
    assert_one_line_error(run_toolkit("train", tmp_path / "bad.npz", "--out", out, check_rc=None), "lacks the keys", "c2ws_train")
    assert not out.exists()


def test_images_and_poses_of_different_counts(tmp_path):
    np.savez(tmp_path / "bad.npz", images_train=np.zeros((3, 4, 4, 3), np.uint8), c2ws_train=np.tile(np.eye(4), (2, 1, 1)),
             focal=np.float32(4.0))
    assert_one_line_error(run_toolkit("train", tmp_path / "bad.npz", "--out", tmp_path / "o", check_rc=None), "3 images", "2 poses")


def test_non_rigid_pose(tmp_path):
    c2w = np.tile(np.eye(4), (2, 1, 1))
    c2w[1, :3, :3] *= 2.0
    np.savez(tmp_path / "bad.npz", images_train=np.zeros((2, 4, 4, 3), np.uint8), c2ws_train=c2w, focal=np.float32(4.0))
    assert_one_line_error(run_toolkit("train", tmp_path / "bad.npz", "--out", tmp_path / "o", check_rc=None), "rigid")


def test_corrupt_image_in_blender_folder(tmp_path):
    folder = tmp_path / "scene"
    (folder / "train").mkdir(parents=True)
    (folder / "train" / "r_0.png").write_bytes(b"not a png at all")
    (folder / "transforms_train.json").write_text(json.dumps(
        {"camera_angle_x": 0.7, "frames": [{"file_path": "./train/r_0", "transform_matrix": np.eye(4).tolist()}]}))
    assert_one_line_error(run_toolkit("train", folder, "--out", tmp_path / "o", check_rc=None), "cannot read image", "r_0.png")


def test_checkpoint_from_another_model(tmp_path, data):
    out = tmp_path / "run"
    run_toolkit("train", data, "--out", out, "--steps", 5, "--val-every", 5, *TINY_MODEL, "--quiet")
    before = (out / "metrics.csv").read_text()
    proc = run_toolkit("train", data, "--out", out, "--model", "hierarchical", "--steps", 10, *TINY_MODEL, "--resume", check_rc=None)
    assert_one_line_error(proc, "vanilla", "hierarchical")
    assert (out / "metrics.csv").read_text() == before  # nothing overwritten
    # weights that do not fit the config they claim
    ckpt = torch.load(out / "checkpoint.pt", weights_only=True)
    ckpt["config"]["width"] = 32
    torch.save(ckpt, tmp_path / "mismatch.pt")
    assert_one_line_error(run_toolkit("eval", tmp_path / "mismatch.pt", "--data", data, check_rc=None), "its weights do not fit its model")
    # a file that is not a toolkit checkpoint at all
    torch.save({"weights": torch.zeros(3)}, tmp_path / "other.pt")
    assert_one_line_error(run_toolkit("render", tmp_path / "other.pt", "--out", tmp_path / "r", check_rc=None), "not a toolkit checkpoint")
    assert not (tmp_path / "r").exists()


def test_bad_flags(tmp_path, data):
    assert_one_line_error(run_toolkit("train", data, "--out", tmp_path / "o", "--model", "nope", check_rc=None), "unknown model")
    assert_one_line_error(run_toolkit("fit-image", tmp_path / "missing.png", "--out", tmp_path / "f", check_rc=None), "no such image")
