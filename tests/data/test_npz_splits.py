"""An .npz dataset loads whatever splits it has; a job asks for the split it needs."""

from __future__ import annotations

import json

import numpy as np
import pytest

from toolkit.cli import main
from toolkit.data import load_npz, save_npz
from toolkit.data.demo_scene import make_demo_dataset
from toolkit.errors import ToolkitError
from toolkit.pipelines.train_nerf import train_nerf

TINY = {"model": "vanilla", "width": 8, "depth": 2, "skips": [], "num_samples": 4, "batch_rays": 32}


def test_a_test_only_file_loads_and_refuses_training(tmp_path):
    path = tmp_path / "held_out.npz"
    np.savez(path, images_test=np.zeros((2, 6, 5, 3), np.uint8), c2ws_test=np.tile(np.eye(4, dtype=np.float32), (2, 1, 1)),
             focal=np.float32(4.0))
    ds = load_npz(path)
    assert ds.train is None and ds.val is None and len(ds.test) == 2 and ds.image_size == (6, 5)
    with pytest.raises(ToolkitError, match="no 'train' split"):
        ds.split("train")


def test_eval_scores_a_held_out_test_file(tmp_path, capsys):
    data = make_demo_dataset(tmp_path / "scene.npz", size=12, n_train=4, n_val=2, n_test=2, seed=3)
    ds = load_npz(data)
    train_nerf(ds, TINY, tmp_path / "run", steps=3, progress=False)
    held_out = tmp_path / "held_out.npz"
    with np.load(data) as z:  # the val views, stored as a file that has a test split and nothing else
        np.savez(held_out, images_test=z["images_val"], c2ws_test=z["c2ws_val"], focal=z["focal"])
    ckpt = str(tmp_path / "run" / "checkpoint.pt")
    assert main(["eval", ckpt, "--data", str(held_out), "--split", "test"]) == 0
    on_test = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert main(["eval", ckpt, "--data", str(data), "--split", "val"]) == 0
    on_val = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert on_test["num_images"] == 2 and on_test["psnr"] == pytest.approx(on_val["psnr"], abs=1e-9)


def test_a_file_without_images_or_focal_is_refused(tmp_path):
    poses = np.tile(np.eye(4, dtype=np.float32), (2, 1, 1))
    np.savez(tmp_path / "poses.npz", c2ws_test=poses, focal=np.float32(4.0))
    with pytest.raises(ToolkitError, match="no images"):
        load_npz(tmp_path / "poses.npz")
    np.savez(tmp_path / "nofocal.npz", images_train=np.zeros((2, 4, 4, 3), np.uint8), c2ws_train=poses)
    with pytest.raises(ToolkitError, match=r"lacks the keys \[.focal.\]"):
        load_npz(tmp_path / "nofocal.npz")


def test_scene_box_roundtrip(tmp_path):
    p = save_npz(tmp_path / "s.npz", np.zeros((2, 4, 4, 3), np.uint8), np.tile(np.eye(4), (2, 1, 1)), 4.0,
                 aabb=[-0.1, -0.2, 0.0, 0.1, 0.2, 0.15])
    assert load_npz(p).aabb == pytest.approx((-0.1, -0.2, 0.0, 0.1, 0.2, 0.15))
    bad = dict(np.load(p))
    bad["aabb"] = np.array([0, 0, 0, 0, 0, 0], np.float32)
    np.savez(tmp_path / "bad.npz", **bad)
    with pytest.raises(ToolkitError, match="aabb"):
        load_npz(tmp_path / "bad.npz")
