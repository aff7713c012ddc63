"""Hostile input: every bad argument or file gets one clear line, nothing is lost, nothing escapes.

A table of bad command lines drives every command in-process (``toolkit.cli.main``); for each row:
exit 2, exactly one ``error:`` line on stderr naming the problem, no traceback, nothing created in a
fresh working folder, and the fixture folder (datasets, photos, a trained run) byte-for-byte as it was.
Then the behaviours behind the rows: images of every dtype, the run folder (resume / overwrite /
lock / a failed run undone), file permissions, eval's stdout, and a property test of the numbers.
"""

from __future__ import annotations

import argparse
import contextlib
import io
import json
import math
import os
import shutil
import signal
import subprocess
import sys
import time
import zipfile
from pathlib import Path

import imageio.v3 as iio
import numpy as np
import pytest
import torch
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from toolkit import arguments
from toolkit._atomic import current_umask
from toolkit.cameras import orbit_poses
from toolkit.checkpoints import save_checkpoint
from toolkit.cli import build_parser, main
from toolkit.data import load_blender, load_npz, save_npz
from toolkit.data.demo_scene import make_demo_dataset

from hostile_fixtures import TINY, assert_refused, good_dataset_and_run, run_cli, snapshot
from pipeline_fixtures import ROOT

POSE = [[1, 0, 0, 0], [0, 1, 0, 0], [0, 0, 1, 4], [0, 0, 0, 1]]


# ------------------------------------------------------------------------------------- fixtures
def _blender(folder: Path, frames, angle=0.69, image=None, name="r_0.png") -> Path:
    (folder / "train").mkdir(parents=True, exist_ok=True)
    iio.imwrite(folder / "train" / name, np.full((4, 4, 4), 200, np.uint8) if image is None else image)
    (folder / "transforms_train.json").write_text(json.dumps({"camera_angle_x": angle, "frames": frames}))
    return folder


def _frame(path="./train/r_0.png", matrix=POSE):
    return {"file_path": path, "transform_matrix": matrix}


def _npz(path: Path, **arrays) -> Path:
    base = {"images_train": np.zeros((2, 4, 4, 3), np.uint8), "c2ws_train": orbit_poses(2, 4.0).numpy(),
            "focal": np.float32(5.0)}
    base.update(arrays)
    np.savez(path, **{k: v for k, v in base.items() if v is not None})
    return path


def _camera(path: Path, K, dist=(0, 0, 0, 0, 0), size=(64, 48)) -> Path:
    path.write_text(json.dumps({"K": K, "dist": list(dist), "image_size": list(size)}))
    return path


@pytest.fixture(scope="module")
def F(tmp_path_factory):
    """The fixture folder: good and bad datasets, photos, cameras, checkpoints and one trained run."""
    f = tmp_path_factory.mktemp("fixtures")
    good_dataset_and_run(f)
    make_demo_dataset(f / "other.npz", size=8, n_train=4, n_val=1, n_test=2, seed=5)
    # datasets
    _npz(f / "zero_train.npz", images_train=np.zeros((0, 4, 4, 3), np.uint8), c2ws_train=np.zeros((0, 4, 4), np.float32))
    _npz(f / "negative.npz", images_train=np.full((2, 4, 4, 3), -0.5, np.float32))
    _npz(f / "float255.npz", images_train=np.full((2, 4, 4, 3), 200.0, np.float32))
    _npz(f / "focal_empty.npz", focal=np.zeros(0, np.float32))
    _npz(f / "focal_string.npz", focal=np.array("five"))
    _npz(f / "near_pair.npz", near=np.array([2.0, 3.0]))
    _npz(f / "K_zero.npz", K=np.zeros((3, 3)))
    _npz(f / "c2w_string.npz", c2ws_train=np.array([["a"] * 4] * 4 * 2).reshape(2, 4, 4))
    _npz(f / "noval.npz", c2ws_val=np.zeros((0, 4, 4), np.float32), images_val=np.zeros((0, 4, 4, 3), np.uint8))
    (f / "text.npz").write_text("images_train = 1, 2, 3\n")
    with zipfile.ZipFile(f / "object.npz", "w") as z:  # an object array, as np.savez writes it with pickling allowed
        buf = io.BytesIO()
        np.save(buf, np.array([{"a": 1}, None], dtype=object), allow_pickle=True)
        z.writestr("images_train.npy", buf.getvalue())
        for key, value in (("c2ws_train", orbit_poses(2, 4.0).numpy()), ("focal", np.float32(5.0))):
            buf = io.BytesIO()
            np.save(buf, value)
            z.writestr(f"{key}.npy", buf.getvalue())
    good = (f / "good.npz").read_bytes()
    with zipfile.ZipFile(f / "good.npz") as z:
        info = z.getinfo("images_train.npy")
    crc = bytearray(good)
    at = info.header_offset + 30 + len(info.filename) + len(info.extra) + info.compress_size // 2
    crc[at] ^= 0xFF
    (f / "crc.npz").write_bytes(bytes(crc))
    # Blender folders
    (f / "outside_secret.png").write_bytes((f / "run" / "psnr.png").read_bytes())
    _blender(f / "bl" / "escape", [_frame("../../outside_secret.png")])
    _blender(f / "bl" / "absolute", [_frame("/etc/passwd")])
    _blender(f / "bl" / "absolute_missing", [_frame("/no/such/file.png")])
    _blender(f / "bl" / "no_file_path", [{"transform_matrix": POSE}])
    _blender(f / "bl" / "symlink", [_frame("./train/link.png")])
    (f / "bl" / "symlink" / "train" / "link.png").symlink_to(f / "outside_secret.png")
    _blender(f / "bl" / "nul_byte", [_frame("./train/r_0.png\u0000.png")])
    _blender(f / "bl" / "frames_dict", {"0": _frame()})
    _blender(f / "bl" / "angle_zero", [_frame()], angle=0.0)
    _blender(f / "bl" / "angle_pi", [_frame()], angle=3.14159)
    _blender(f / "bl" / "angle_string", [_frame()], angle="wide")
    _blender(f / "bl" / "matrix_string", [_frame(matrix="identity")])
    _blender(f / "bl" / "gray_alpha", [_frame()], image=np.zeros((4, 4, 2), np.uint8))
    # photos and cameras
    (f / "photos").mkdir()
    iio.imwrite(f / "photos" / "IMG_4429.jpg", np.full((16, 16, 3), 128, np.uint8))
    _camera(f / "cam_good.json", [[50, 0, 32], [0, 50, 24], [0, 0, 1]])
    _camera(f / "cam_zero.json", [[0, 0, 0], [0, 0, 0], [0, 0, 0]])
    _camera(f / "cam_nan.json", [[float("nan"), 0, 32], [0, 50, 24], [0, 0, 1]])
    _camera(f / "cam_negative.json", [[-50, 0, 32], [0, -50, 24], [0, 0, 1]])
    _camera(f / "cam_pp_outside.json", [[50, 0, 320], [0, 50, 24], [0, 0, 1]])
    _camera(f / "cam_dist_nan.json", [[50, 0, 32], [0, 50, 24], [0, 0, 1]], dist=(0, float("nan"), 0, 0, 0))
    # checkpoints
    (f / "ckpt").mkdir()
    (f / "ckpt" / "corrupt.pt").write_bytes(os.urandom(64))
    (f / "ckpt" / "empty.pt").write_bytes(b"")
    torch.save(torch.nn.Linear(2, 2), f / "ckpt" / "pickle.pt")
    ck = torch.load(f / "run" / "checkpoint.pt", weights_only=True)
    save_checkpoint(f / "ckpt" / "no_model.pt", {k: v for k, v in ck.items() if k not in ("model", "format", "version")})
    save_checkpoint(f / "ckpt" / "no_scene_K.pt", dict(ck, scene={k: v for k, v in ck["scene"].items() if k != "K"}))
    iio.imwrite(f / "gray16.png", np.full((4, 4), 40000, np.uint16))
    (f / "demo_prev" / "train").mkdir(parents=True)
    (f / "demo_prev" / "train" / "metrics.csv").write_text("step\n")
    return f


# ------------------------------------------------------------------------------------- the table
# (id, argv with {F} the fixture folder and {T} a fresh folder, words the error line must hold)
CASES = [
    # 1. dataset paths stay inside the dataset folder
    ("blender-escape", ["train", "{F}/bl/escape", "--out", "{T}/o", *TINY], ["frame 0", "leaves the dataset folder"]),
    ("blender-absolute", ["train", "{F}/bl/absolute", "--out", "{T}/o", *TINY], ["frame 0", "'/etc/passwd' leaves the dataset folder"]),
    ("blender-absolute-missing", ["train", "{F}/bl/absolute_missing", "--out", "{T}/o", *TINY], ["frame 0", "leaves the dataset folder"]),
    # 2. an output is never an input
    ("calibrate-out-is-photo", ["calibrate", "{F}/photos", "--tag-size", "0.06", "--out", "{F}/photos/IMG_4429.jpg"], ["--out", "must end in .json"]),
    ("calibrate-out-is-folder", ["calibrate", "{F}/photos", "--tag-size", "0.06", "--out", "{F}/photos"], ["--out", ".json"]),
    ("calibrate-out-is-board", ["calibrate", "{F}/photos", "--board", "{F}/cam_good.json", "--out", "{F}/cam_good.json"], ["is one of the inputs"]),
    ("capture-out-is-photo", ["capture", "{F}/photos", "--camera", "{F}/cam_good.json", "--tag-size", "0.06", "--out", "{F}/photos/IMG_4429.jpg"], ["--out", "must end in .npz"]),
    ("capture-report-is-camera", ["capture", "{F}/photos", "--camera", "{F}/cam_good.json", "--tag-size", "0.06", "--out", "{T}/d.npz", "--report", "{F}/cam_good.json"], ["--report", "is one of the inputs"]),
    ("capture-no-tag-size", ["capture", "{F}/photos", "--camera", "{F}/cam_good.json", "--out", "{T}/d.npz"], ["--tag-size", "--board", "--poses sfm"]),
    ("capture-report-is-out", ["capture", "{F}/photos", "--camera", "{F}/cam_good.json", "--tag-size", "0.06", "--out", "{T}/d.npz", "--report", "{T}/d.npz"], ["--report", "must end in .json"]),
    ("show-out-is-dataset", ["show", "{F}/good.npz", "--out", "{F}/good.npz"], ["--out", "must end in .png"]),
    ("train-out-is-blender-folder", ["train", "{F}/bl/gray_alpha", "--out", "{F}/bl/gray_alpha", *TINY], ["is one of the inputs"]),
    # 3. a failed run does not destroy the last good one
    ("train-zero-images", ["train", "{F}/zero_train.npz", "--out", "{T}/o", *TINY], ["images_train holds no images"]),
    ("train-zero-images-into-run", ["train", "{F}/zero_train.npz", "--out", "{F}/run", "--overwrite", *TINY], ["images_train holds no images"]),
    ("train-into-run-without-resume", ["train", "{F}/good.npz", "--out", "{F}/run", "--steps", "1", *TINY], ["already holds a run", "--resume", "--overwrite"]),
    ("train-resume-and-overwrite", ["train", "{F}/good.npz", "--out", "{F}/run", "--resume", "--overwrite", *TINY], ["exclude each other"]),
    ("train-resume-nothing", ["train", "{F}/good.npz", "--out", "{T}/new", "--resume", "--steps", "1", *TINY], ["nothing to resume"]),
    # 5. empty --out
    ("train-out-empty", ["train", "{F}/good.npz", "--out", "", *TINY], ["--out", "empty path"]),
    ("render-out-empty", ["render", "{F}/run/checkpoint.pt", "--out", " "], ["--out", "empty path"]),
    ("fit-image-out-empty", ["fit-image", "{F}/gray16.png", "--out", ""], ["--out", "empty path"]),
    ("calibrate-out-empty", ["calibrate", "{F}/photos", "--tag-size", "0.06", "--out", ""], ["--out", "empty path"]),
    # 6. silently wrong images
    ("npz-negative-floats", ["train", "{F}/negative.npz", "--out", "{T}/o", *TINY], ["images_train", "must lie in [0, 1]"]),
    ("npz-float-0-255", ["train", "{F}/float255.npz", "--out", "{T}/o", *TINY], ["images_train", "must lie in [0, 1]"]),
    # 7. misleading messages
    ("camera-K-zero", ["capture", "{F}/photos", "--camera", "{F}/cam_zero.json", "--tag-size", "0.06", "--out", "{T}/d.npz"], ["cam_zero.json", "focal lengths fx, fy must be positive"]),
    ("camera-K-nan", ["capture", "{F}/photos", "--camera", "{F}/cam_nan.json", "--tag-size", "0.06", "--out", "{T}/d.npz"], ["cam_nan.json", "NaN"]),
    ("camera-K-negative", ["capture", "{F}/photos", "--camera", "{F}/cam_negative.json", "--tag-size", "0.06", "--out", "{T}/d.npz"], ["focal lengths fx, fy must be positive"]),
    ("camera-pp-outside", ["capture", "{F}/photos", "--camera", "{F}/cam_pp_outside.json", "--tag-size", "0.06", "--out", "{T}/d.npz"], ["principal point", "outside the 64x48 image"]),
    ("camera-dist-nan", ["capture", "{F}/photos", "--camera", "{F}/cam_dist_nan.json", "--tag-size", "0.06", "--out", "{T}/d.npz"], ["dist holds NaN"]),
    ("checkpoint-corrupt", ["eval", "{F}/ckpt/corrupt.pt", "--data", "{F}/good.npz"], ["corrupt.pt", "corrupt or not a PyTorch checkpoint"]),
    ("checkpoint-empty", ["render", "{F}/ckpt/empty.pt", "--out", "{T}/r"], ["empty.pt", "corrupt or not a PyTorch checkpoint"]),
    ("checkpoint-pickle", ["eval", "{F}/ckpt/pickle.pt", "--data", "{F}/good.npz"], ["pickled Python objects", "will not unpickle"]),
    ("npz-is-text", ["train", "{F}/text.npz", "--out", "{T}/o", *TINY], ["text.npz", "not an .npz file"]),
    # 8. numeric arguments
    ("train-steps-negative", ["train", "{F}/good.npz", "--out", "{T}/o", "--steps", "-1", *TINY], ["argument --steps: must be a non-negative integer, got -1"]),
    ("train-val-every-0", ["train", "{F}/good.npz", "--out", "{T}/o", "--val-every", "0", *TINY], ["argument --val-every: must be a positive integer, got 0"]),
    ("train-log-every-0", ["train", "{F}/good.npz", "--out", "{T}/o", "--log-every", "0", *TINY], ["argument --log-every"]),
    ("train-minutes-negative", ["train", "{F}/good.npz", "--out", "{T}/o", "--minutes", "-1", *TINY], ["argument --minutes: must be a positive number"]),
    ("train-val-views-negative", ["train", "{F}/good.npz", "--out", "{T}/o", "--val-views", "-5", *TINY], ["argument --val-views"]),
    ("train-lr-negative", ["train", "{F}/good.npz", "--out", "{T}/o", "--lr", "-1", *TINY], ["argument --lr: must be a positive number"]),
    ("train-lr-nan", ["train", "{F}/good.npz", "--out", "{T}/o", "--lr", "nan", *TINY], ["argument --lr"]),
    ("train-steps-word", ["train", "{F}/good.npz", "--out", "{T}/o", "--steps", "ten", *TINY], ["argument --steps", "'ten'"]),
    ("train-set-width-negative", ["train", "{F}/good.npz", "--out", "{T}/o", "--set", "width=-1", *TINY[2:]], ["--set width must be an integer >= 1, got -1"]),
    ("train-set-batch-rays-0", ["train", "{F}/good.npz", "--out", "{T}/o", "--set", "batch_rays=0", *TINY[1:4], "--quiet"], ["--set batch_rays"]),
    ("train-set-num-samples-0", ["train", "{F}/good.npz", "--out", "{T}/o", "--set", "num_samples=0", *TINY[1:3], *TINY[4:]], ["--set num_samples"]),
    ("train-set-lr-string", ["train", "{F}/good.npz", "--out", "{T}/o", *TINY, "--set", "lr=fast"], ["--set lr"]),
    ("train-set-unknown", ["train", "{F}/good.npz", "--out", "{T}/o", *TINY, "--set", "wdith=16"], ["unknown settings", "wdith"]),
    ("train-background-out-of-range", ["train", "{F}/good.npz", "--out", "{T}/o", "--background", "5,-3,2", *TINY], ["argument --background", "in [0, 1]"]),
    ("train-checkpoint-minutes-0", ["train", "{F}/good.npz", "--out", "{T}/o", "--checkpoint-minutes", "0", *TINY], ["argument --checkpoint-minutes"]),
    ("train-near-far", ["train", "{F}/good.npz", "--out", "{T}/o", "--near", "5", "--far", "3", *TINY], ["near < far"]),
    ("train-missing-out", ["train", "{F}/good.npz"], ["the following arguments are required: --out"]),
    ("train-unknown-flag", ["train", "{F}/good.npz", "--out", "{T}/o", "--stpes", "3"], ["unrecognized arguments: --stpes"]),
    ("eval-chunk-0", ["eval", "{F}/run/checkpoint.pt", "--chunk", "0"], ["argument --chunk"]),
    ("render-chunk-0", ["render", "{F}/run/checkpoint.pt", "--out", "{T}/r", "--chunk", "0"], ["argument --chunk"]),
    ("render-frames-0", ["render", "{F}/run/checkpoint.pt", "--out", "{T}/r", "--frames", "0"], ["argument --frames"]),
    ("render-fps-0", ["render", "{F}/run/checkpoint.pt", "--out", "{T}/r", "--fps", "0"], ["argument --fps"]),
    ("render-scale-0", ["render", "{F}/run/checkpoint.pt", "--out", "{T}/r", "--scale", "0"], ["argument --scale"]),
    ("render-scale-huge", ["render", "{F}/run/checkpoint.pt", "--out", "{T}/r", "--scale", "1e6"], ["argument --scale"]),
    ("render-max-frames-negative", ["render", "{F}/run/checkpoint.pt", "--out", "{T}/r", "--max-frames", "-1"], ["argument --max-frames"]),
    ("render-outputs-bad", ["render", "{F}/run/checkpoint.pt", "--out", "{T}/r", "--outputs", "normals"], ["--outputs"]),
    ("fit-image-layers-0", ["fit-image", "{F}/gray16.png", "--out", "{T}/f", "--layers", "0"], ["argument --layers"]),
    ("fit-image-lr-nan", ["fit-image", "{F}/gray16.png", "--out", "{T}/f", "--lr", "nan"], ["argument --lr"]),
    ("fit-image-snapshots-bad", ["fit-image", "{F}/gray16.png", "--out", "{T}/f", "--snapshots", "1,x"], ["argument --snapshots"]),
    ("fit-image-sweep-bad", ["fit-image", "{F}/gray16.png", "--out", "{T}/f", "--sweep", "width=0,8"], ["--sweep width"]),
    ("demo-size-0", ["demo", "--out", "{T}/d", "--size", "0"], ["argument --size"]),
    ("demo-frames-0", ["demo", "--out", "{T}/d", "--frames", "0"], ["argument --frames"]),
    ("demo-into-demo", ["demo", "--out", "{F}/demo_prev", "--steps", "1"], ["already holds a demo", "--overwrite"]),
    ("demo-model-unknown", ["demo", "--out", "{T}/d", "--model", "nope"], ["unknown model 'nope'; choose from fast, hierarchical, small, vanilla"]),
    ("show-window-0", ["show", "{F}/good.npz", "--out", "{T}/v.png", "--window", "0,0"], ["argument --window"]),
    ("show-rays-negative", ["show", "{F}/good.npz", "--out", "{T}/v.png", "--rays", "-1"], ["argument --rays"]),
    ("capture-val-fraction-1", ["capture", "{F}/photos", "--camera", "{F}/cam_good.json", "--tag-size", "0.06", "--out", "{T}/d.npz", "--val-fraction", "1"], ["argument --val-fraction"]),
    ("capture-center-bad", ["capture", "{F}/photos", "--camera", "{F}/cam_good.json", "--tag-size", "0.06", "--out", "{T}/d.npz", "--center", "0,0"], ["argument --center"]),
    ("calibrate-tag-size-0", ["calibrate", "{F}/photos", "--tag-size", "0", "--out", "{T}/c.json"], ["argument --tag-size"]),
    # 9. output places checked before the work
    ("train-out-is-file", ["train", "{F}/good.npz", "--out", "{F}/good.npz", *TINY], ["--out", "is a file"]),
    ("render-out-is-file", ["render", "{F}/run/checkpoint.pt", "--out", "{F}/good.npz"], ["--out", "is a file"]),
    ("fit-image-out-is-file", ["fit-image", "{F}/gray16.png", "--out", "{F}/gray16.png"], ["--out", "is a file"]),
    ("demo-out-is-file", ["demo", "--out", "{F}/good.npz", "--steps", "1"], ["--out", "is a file"]),
    ("calibrate-out-under-file", ["calibrate", "{F}/photos", "--tag-size", "0.06", "--out", "{F}/good.npz/camera.json"], ["is a file, not a folder"]),
    ("capture-report-under-file", ["capture", "{F}/photos", "--camera", "{F}/cam_good.json", "--tag-size", "0.06", "--out", "{T}/d.npz", "--report", "{F}/good.npz/r.json"], ["--report", "is a file, not a folder"]),
    ("train-out-under-file", ["train", "{F}/good.npz", "--out", "{F}/good.npz/run", *TINY], ["is a file, not a folder"]),
    # 10. files that used to give tracebacks
    ("npz-crc-corrupt", ["train", "{F}/crc.npz", "--out", "{T}/o", *TINY], ["crc.npz", "images_train", "corrupt"]),
    ("npz-object-array", ["train", "{F}/object.npz", "--out", "{T}/o", *TINY], ["object array"]),
    ("npz-focal-empty", ["train", "{F}/focal_empty.npz", "--out", "{T}/o", *TINY], ["focal must be one finite number"]),
    ("npz-focal-string", ["train", "{F}/focal_string.npz", "--out", "{T}/o", *TINY], ["focal must be one finite number"]),
    ("npz-near-pair", ["train", "{F}/near_pair.npz", "--out", "{T}/o", *TINY], ["near must be one finite number", "(2,)"]),
    ("npz-K-zero", ["train", "{F}/K_zero.npz", "--out", "{T}/o", *TINY], ["K", "focal lengths"]),
    ("npz-c2w-string", ["train", "{F}/c2w_string.npz", "--out", "{T}/o", *TINY], ["c2ws_train must be numbers"]),
    ("blender-angle-zero", ["train", "{F}/bl/angle_zero", "--out", "{T}/o", *TINY], ["camera_angle_x must be a field of view"]),
    ("blender-angle-pi", ["train", "{F}/bl/angle_pi", "--out", "{T}/o", *TINY], ["camera_angle_x must be a field of view"]),
    ("blender-angle-string", ["train", "{F}/bl/angle_string", "--out", "{T}/o", *TINY], ["camera_angle_x must be a number"]),
    ("blender-no-file-path", ["train", "{F}/bl/no_file_path", "--out", "{T}/o", *TINY], ["frame 0 has no file_path"]),
    ("blender-symlink-out", ["train", "{F}/bl/symlink", "--out", "{T}/o", *TINY], ["frame 0", "leaves the dataset folder"]),
    ("blender-nul-byte", ["train", "{F}/bl/nul_byte", "--out", "{T}/o", *TINY], ["frame 0", "leaves the dataset folder"]),
    ("blender-frames-not-list", ["train", "{F}/bl/frames_dict", "--out", "{T}/o", *TINY], ["'frames' must be a list"]),
    ("blender-matrix-string", ["train", "{F}/bl/matrix_string", "--out", "{T}/o", *TINY], ["frame 0 transform_matrix must be a 4x4 matrix"]),
    ("checkpoint-no-model-render", ["render", "{F}/ckpt/no_model.pt", "--out", "{T}/r"], ["not a NeRF training checkpoint", "'model'"]),
    ("checkpoint-no-model-eval", ["eval", "{F}/ckpt/no_model.pt", "--data", "{F}/good.npz"], ["'model'"]),
    ("checkpoint-scene-no-K", ["render", "{F}/ckpt/no_scene_K.pt", "--out", "{T}/r"], ["scene lacks 'K'"]),
    ("eval-empty-val", ["eval", "{F}/run/checkpoint.pt", "--data", "{F}/noval.npz"], ["no 'val' split"]),
    # 11. resume questions what it is given
    ("resume-new-width", ["train", "{F}/good.npz", "--out", "{F}/run", "--resume", "--steps", "4", "--set", "width=64", *TINY[2:]], ["width=64 differs", "width=16", "--overwrite"]),
    ("resume-other-dataset", ["train", "{F}/other.npz", "--out", "{F}/run", "--resume", "--steps", "4", *TINY], ["cannot resume", "other.npz", "--overwrite"]),
]


@pytest.mark.parametrize("argv, words", [pytest.param(a, w, id=i) for i, a, w in CASES])
def test_bad_input_gets_one_line_and_changes_nothing(F, tmp_path, monkeypatch, capsys, argv, words):
    assert_refused(F, argv, words, tmp_path, monkeypatch, capsys, "{F}")


def test_escaping_paths_get_the_same_message_whatever_the_target(F, capsys):
    msgs = []
    for name, target in (("absolute", "/etc/passwd"), ("absolute_missing", "/no/such/file.png")):
        rc, _, err = run_cli(["train", F / "bl" / name, "--out", F / "never", *TINY], capsys)
        assert rc == 2
        msgs.append(err[0].replace(name, "X").replace(target, "T"))
    assert msgs[0] == msgs[1]
    assert not (F / "never").exists()


@pytest.mark.skipif(os.geteuid() == 0, reason="root writes into read-only folders")
def test_read_only_output_folder(F, tmp_path, capsys):
    ro = tmp_path / "ro"
    ro.mkdir()
    ro.chmod(0o555)
    try:
        rc, _, err = run_cli(["train", F / "good.npz", "--out", ro / "run", *TINY], capsys)
        assert rc == 2 and "not writable" in err[0]
        rc, _, err = run_cli(["calibrate", F / "photos", "--tag-size", "0.06", "--out", ro / "c.json"], capsys)
        assert rc == 2 and "not writable" in err[0]
    finally:
        ro.chmod(0o755)


def test_output_checks_refuse_a_folder_that_cannot_be_written(tmp_path, monkeypatch):
    monkeypatch.setattr(arguments.os, "access", lambda *a, **k: False)  # as a read-only folder answers
    with pytest.raises(arguments.ToolkitError, match="not writable"):
        arguments.check_output_dir(tmp_path / "run")
    with pytest.raises(arguments.ToolkitError, match="not writable"):
        arguments.check_output_file(tmp_path / "c.json", (".json",))


# ------------------------------------------------------------------------------------- images of every dtype
def test_uint16_npz_images_are_scaled_by_their_range(tmp_path):
    p = _npz(tmp_path / "u16.npz", images_train=np.full((2, 4, 4, 3), 32768, np.uint16))
    img = load_npz(p).train.images
    assert img.dtype == torch.float32 and abs(float(img.max()) - 32768 / 65535) < 1e-6


def test_gray_and_gray_alpha_images(F, tmp_path):
    p = _npz(tmp_path / "gray.npz", images_train=np.full((2, 4, 4), 255, np.uint8))  # (N, H, W): gray
    assert load_npz(p).train.images.shape == (2, 4, 4, 3)
    ds = load_blender(F / "bl" / "gray_alpha", background=(0.0, 0.5, 1.0))  # transparent: the background
    assert torch.allclose(ds.train.images[0, 0, 0], torch.tensor([0.0, 0.5, 1.0]))


def test_16_bit_png_in_blender_folder_and_fit_image(tmp_path):
    import cv2

    folder = _blender(tmp_path / "b16", [_frame()])
    cv2.imwrite(str(folder / "train" / "r_0.png"), np.full((4, 4, 3), 16384, np.uint16))  # 16-bit RGB
    v = load_blender(folder).train.images
    assert abs(float(v.max()) - 16384 / 65535) < 1e-6
    from toolkit.pipelines.fit_image import load_image

    iio.imwrite(tmp_path / "g16.png", np.full((4, 4), 40000, np.uint16))
    img = load_image(tmp_path / "g16.png")
    assert img.shape == (4, 4, 3) and abs(float(img.mean()) - 40000 / 65535) < 1e-4  # not clipped to white


# ------------------------------------------------------------------------------------- the run folder
def _copy_run(F, tmp_path) -> Path:
    out = tmp_path / "run"
    shutil.copytree(F / "run", out, copy_function=shutil.copy2)
    return out


def test_overwrite_replaces_and_resume_continues(F, tmp_path, capsys):
    out = _copy_run(F, tmp_path)
    old = torch.load(out / "checkpoint.pt", weights_only=True)
    assert run_cli(["train", F / "good.npz", "--out", out, "--steps", "3", "--val-every", "3", "--resume", *TINY], capsys)[0] == 0
    assert torch.load(out / "checkpoint.pt", weights_only=True)["step"] == 3
    rc, _, _ = run_cli(["train", F / "good.npz", "--out", out, "--steps", "1", "--overwrite", *TINY], capsys)
    assert rc == 0
    new = torch.load(out / "checkpoint.pt", weights_only=True)
    assert new["step"] == 1 and old["step"] == 2
    assert sorted(p.name for p in out.iterdir()) == ["checkpoint.pt", "metrics.csv", "psnr.png", "val"]


def test_failed_run_keeps_the_checkpoint_it_wrote(F, tmp_path, monkeypatch, capsys):
    # was test_failed_run_leaves_the_folder_as_it_was: a failure after this run's checkpoint now keeps it
    # (a failure before it still leaves the folder as it was: tests/pipelines/test_run_folder_faults.py)
    import toolkit.pipelines.train_log as tn

    def boom(*a, **k):
        raise RuntimeError("disk on fire")

    monkeypatch.setattr(tn, "plot_curves", boom)  # fails after the steps ran and the checkpoint was written
    for flag in ("--overwrite", "--resume"):
        out = _copy_run(F, tmp_path / flag.strip("-"))
        rc, _, err = run_cli(["train", F / "good.npz", "--out", out, "--steps", "4", "--val-every", "2", flag, *TINY], capsys)
        assert rc == 2 and len(err) == 1 and "failed at step 4 (RuntimeError: disk on fire)" in err[0], (flag, err)
        assert "the checkpoint of step 4 is kept; continue with --resume" in err[0], err
        assert torch.load(out / "checkpoint.pt", weights_only=True)["step"] == 4, flag
        kept = ["checkpoint.pt", "metrics.csv"] + (["psnr.png"] if flag == "--resume" else []) + ["val"]  # resumed: its plot of step 2
        assert sorted(p.name for p in out.iterdir()) == kept, flag
    fresh = tmp_path / "fresh" / "run"
    rc, _, err = run_cli(["train", F / "good.npz", "--out", fresh, "--steps", "1", *TINY], capsys)
    assert rc == 2 and len(err) == 1 and "the checkpoint of step 1 is kept" in err[0], err
    assert sorted(p.name for p in fresh.iterdir()) == ["checkpoint.pt", "metrics.csv", "val"]  # the folder it created stays


def test_a_run_killed_before_it_wrote_anything_gives_the_previous_run_back(F, tmp_path, capsys):
    out = _copy_run(F, tmp_path)
    before = snapshot(out)
    (out / ".previous-run").mkdir()  # what a SIGKILL right after --overwrite moved the old run aside leaves
    for e in ("checkpoint.pt", "metrics.csv", "psnr.png", "val"):
        os.replace(out / e, out / ".previous-run" / e)
    rc, _, err = run_cli(["train", F / "good.npz", "--out", out, "--steps", "1", *TINY], capsys)
    assert rc == 2 and "already holds a run" in err[0]
    assert snapshot(out) == before


def test_second_run_into_the_same_folder_is_told_who_holds_it(F, tmp_path, capsys):
    out = tmp_path / "run"
    env = dict(os.environ, PYTHONPATH=str(ROOT), OMP_NUM_THREADS="1", MPLBACKEND="Agg")
    cmd = [sys.executable, "-m", "toolkit", "train", str(F / "good.npz"), "--out", str(out), "--steps", "1000000",
           "--val-every", "1000000", *TINY]
    proc = subprocess.Popen(cmd, env=env, cwd=tmp_path, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    try:
        deadline = time.time() + 60
        # until step 1 is done (its metrics row written): an interrupt inside a step saves the step before it
        while time.time() < deadline and not ((out / "metrics.csv").exists()
                                              and len((out / "metrics.csv").read_text().splitlines()) >= 2):
            assert proc.poll() is None, proc.stderr.read()
            time.sleep(0.1)
        assert (out / ".lock").read_text().strip() == str(proc.pid)
        rc, _, err = run_cli(["train", F / "good.npz", "--out", out, "--steps", "1", "--overwrite", *TINY], capsys)
        assert rc == 2 and len(err) == 1 and f"in use by another run (process {proc.pid}" in err[0], err
    finally:
        proc.send_signal(signal.SIGTERM)  # the run saves its checkpoint and ends
        proc.wait(timeout=60)
    assert proc.returncode == 130
    assert not (out / ".lock").exists()
    assert torch.load(out / "checkpoint.pt", weights_only=True)["step"] >= 1


def test_stale_lock_of_a_dead_process_is_taken_over(F, tmp_path, capsys):
    dead = subprocess.Popen([sys.executable, "-c", "pass"])
    dead.wait()
    out = tmp_path / "run"
    out.mkdir()
    (out / ".lock").write_text(f"{dead.pid}\n")
    rc, _, err = run_cli(["train", F / "good.npz", "--out", out, "--steps", "1", *TINY], capsys)
    assert rc == 0, err
    assert not (out / ".lock").exists() and (out / "checkpoint.pt").is_file()


# ------------------------------------------------------------------------------------- outputs
def test_files_get_the_umask_permissions(F):
    want = 0o666 & ~current_umask()
    for name in ("checkpoint.pt", "metrics.csv"):
        assert (F / "run" / name).stat().st_mode & 0o777 == want, name
    p = save_npz(F.parent / "perm.npz", np.zeros((1, 2, 2, 3), np.uint8), orbit_poses(1, 4.0).numpy(), 2.0)
    assert p.stat().st_mode & 0o777 == want


def test_eval_prints_only_json_on_stdout(F, tmp_path, capsys):
    make_demo_dataset(tmp_path / "big.npz", size=12, n_train=1, n_val=1, n_test=1)  # another resolution: a note
    rc, out, err = run_cli(["eval", F / "run" / "checkpoint.pt", "--data", tmp_path / "big.npz"], capsys)
    assert rc == 0
    assert json.loads(out)["num_images"] == 1
    assert len(err) == 1 and err[0].startswith("note: evaluating at 12x12")


# ------------------------------------------------------------------------------------- numbers, any numbers
TRAIN_NUMBERS = ["--steps", "--minutes", "--val-every", "--val-views", "--checkpoint-every", "--checkpoint-minutes",
                 "--near", "--far", "--width", "--depth", "--num-samples", "--num-fine-samples", "--batch-rays", "--lr",
                 "--lr-final", "--log-every", "--seed"]
RENDER_NUMBERS = ["--acc-thresh", "--frames", "--max-frames", "--scale", "--fps", "--chunk"]
numbers = st.one_of(st.integers(min_value=-10 ** 20, max_value=10 ** 20),
                    st.floats(allow_nan=True, allow_infinity=True), st.sampled_from(["", "1e3", "0x10", "nan", "-0"]))


def _parse(argv):
    err = io.StringIO()
    with contextlib.redirect_stderr(err):
        try:
            return build_parser().parse_args(argv), err.getvalue()
        except SystemExit as e:
            return e.code, err.getvalue()


def _ok(flag, v) -> bool:
    """The documented range of every numeric flag of train and render."""
    if flag in ("--minutes", "--checkpoint-minutes", "--far", "--lr", "--lr-final"):
        return isinstance(v, float) and math.isfinite(v) and v > 0
    if flag == "--near":
        return isinstance(v, float) and math.isfinite(v) and v >= 0
    if flag == "--acc-thresh":
        return 0 <= v <= 1
    if flag == "--scale":
        return 0 < v <= 16
    if flag == "--steps":
        return isinstance(v, int) and v >= 0
    if flag == "--seed":
        return isinstance(v, int) and 0 <= v < 2 ** 63
    return isinstance(v, int) and v >= 1


@settings(max_examples=25, deadline=None, database=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(command=st.sampled_from(["train", "render"]), data=st.data(), value=numbers)
def test_any_number_is_either_in_range_or_one_error_line(command, data, value):
    flag = data.draw(st.sampled_from(TRAIN_NUMBERS if command == "train" else RENDER_NUMBERS))
    head = ["train", "d.npz", "--out", "o"] if command == "train" else ["render", "c.pt", "--out", "o"]
    result, err = _parse(head + [flag, str(value)])
    if isinstance(result, argparse.Namespace):
        assert _ok(flag, getattr(result, flag[2:].replace("-", "_"))), (flag, value)
        assert err == ""
    else:
        assert result == 2
        lines = err.splitlines()
        assert len(lines) == 1 and lines[0].startswith(f"error: argument {flag}: must be "), lines


@settings(max_examples=4, deadline=None, database=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(steps=st.integers(0, 2), val_every=st.integers(1, 3), log_every=st.integers(1, 3), width=st.integers(1, 8),
       samples=st.integers(1, 4), rays=st.integers(1, 16), frames=st.integers(1, 2), scale=st.floats(0.1, 1.0),
       fps=st.integers(1, 100))
def test_small_valid_numbers_make_a_valid_run(F, tmp_path_factory, steps, val_every, log_every, width, samples, rays,
                                              frames, scale, fps):
    out = tmp_path_factory.mktemp("prop")
    argv = ["train", F / "good.npz", "--out", out / "run", "--steps", steps, "--val-every", val_every, "--log-every",
            log_every, "--set", f"width={width}", "depth=1", f"num_samples={samples}", f"batch_rays={rays}", "skips=[]",
            "--quiet"]
    assert main([str(a) for a in argv]) == 0
    assert torch.load(out / "run" / "checkpoint.pt", weights_only=True)["step"] == steps
    argv = ["render", out / "run" / "checkpoint.pt", "--out", out / "r", "--frames", frames, "--scale", scale, "--fps",
            fps, "--quiet"]
    assert main([str(a) for a in argv]) == 0
    assert len(list((out / "r" / "rgb").glob("*.png"))) == frames
