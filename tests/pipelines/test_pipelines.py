"""End-to-end tests of every pipeline command with tiny settings."""

from __future__ import annotations

import csv
import json

import imageio.v3 as iio
import numpy as np
import pytest
import torch

from pipeline_fixtures import TINY_MODEL, run_toolkit, tiny_dataset

pytestmark = pytest.mark.slow  # end-to-end runs of the commands


@pytest.fixture(scope="module")
def data(tmp_path_factory):
    return tiny_dataset(tmp_path_factory.mktemp("data"))


@pytest.fixture(scope="module")
def trained(tmp_path_factory, data):
    out = tmp_path_factory.mktemp("train")
    run_toolkit("train", data, "--out", out, "--model", "vanilla", "--steps", 30, "--val-every", 15, *TINY_MODEL, "--quiet")
    return out


def read_csv(path):
    with open(path) as fh:
        return list(csv.DictReader(fh))


def test_fit_image_writes_curves_and_rises(tmp_path):
    from skimage import data as skdata
    from skimage.transform import resize

    img = (resize(skdata.astronaut(), (32, 32), anti_aliasing=True) * 255).astype(np.uint8)
    iio.imwrite(tmp_path / "img.png", img)
    out = tmp_path / "fit"
    run_toolkit("fit-image", tmp_path / "img.png", "--out", out, "--steps", 150, "--width", 64, "--batch", 512,
                "--log-every", 10, "--snapshots", "1,50", "--quiet")
    rows = read_csv(out / "metrics.csv")
    assert list(rows[0]) == ["step", "seconds", "psnr", "loss"]
    psnrs = [float(r["psnr"]) for r in rows]
    losses = [float(r["loss"]) for r in rows]
    # the loss is the step's batch MSE: it falls, and at the end it is the image's MSE give or take
    # the batch's sampling (512 of 1024 pixels) and one Adam step
    assert losses[-1] < losses[0] / 3
    assert abs(-10 * np.log10(losses[-1]) - psnrs[-1]) < 1.5, (losses[-1], psnrs[-1])
    secs = [float(r["seconds"]) for r in rows]
    assert secs == sorted(secs) and secs[-1] > 0
    # measured: ~11 dB at step 1, ~22 dB at step 150 on this 32x32 crop
    assert psnrs[-1] > psnrs[0] + 5 and psnrs[-1] > 18
    for name in ("psnr.png", "final.png", "step_00001.png", "step_00050.png", "progress.png"):
        assert (out / name).is_file(), name


def test_fit_image_sweep_writes_table_and_figure(tmp_path):
    from skimage import data as skdata
    from skimage.transform import resize

    img = (resize(skdata.chelsea(), (16, 16), anti_aliasing=True) * 255).astype(np.uint8)
    iio.imwrite(tmp_path / "img.png", img)
    out = tmp_path / "sweep"
    proc = run_toolkit("fit-image", tmp_path / "img.png", "--out", out, "--steps", 20, "--batch", 128,
                       "--sweep", "width=16,32", "L=0,4", "--quiet")
    rows = read_csv(out / "sweep.csv")
    assert len(rows) == 4 and {r["width"] for r in rows} == {"16", "32"} and {r["L"] for r in rows} == {"0", "4"}
    assert (out / "sweep.png").is_file()
    assert "psnr" in proc.stdout


def test_train_metrics_checkpoint_and_renders(trained):
    rows = read_csv(trained / "metrics.csv")
    assert list(rows[0]) == ["step", "seconds", "loss", "train_psnr", "val_psnr", "lr", "rays"]
    val = [r for r in rows if r["val_psnr"]]
    assert [int(r["step"]) for r in val] == [15, 30]
    ckpt = torch.load(trained / "checkpoint.pt", weights_only=True)
    assert ckpt["step"] == 30 and ckpt["config"]["model"] == "vanilla" and ckpt["config"]["width"] == 16
    assert len(ckpt["history"]) == len(rows)
    assert (trained / "psnr.png").is_file() and (trained / "val" / "step_000030.png").is_file()
    assert not list(trained.glob("*.tmp"))


def test_training_raises_psnr(tmp_path, data):
    out = tmp_path / "t"
    run_toolkit("train", data, "--out", out, "--steps", 200, "--val-every", 100, "--width", "32", "--depth", "3",
                "--num-samples", "16", "--batch-rays", "256", "--lr", "3e-3", "--lr-final", "3e-4", "--quiet")
    rows = read_csv(out / "metrics.csv")
    first, last = float(rows[0]["train_psnr"]), float(rows[-1]["train_psnr"])
    # measured (seed 0): 12.3 dB at step 1, 18.3 dB at step 200; val 15.7 dB on the reference path
    # (--set occupancy=false); with the occupancy filter val is 16.0 dB at steps 100 and 200 already
    assert last > first + 4, (first, last)
    val = [float(r["val_psnr"]) for r in rows if r["val_psnr"]]
    assert min(val) > 15.0, val


def test_hierarchical_trains(tmp_path, data):
    out = tmp_path / "h"
    run_toolkit("train", data, "--out", out, "--model", "hierarchical", "--steps", 10, "--val-every", 10, *TINY_MODEL, "--num-fine-samples", 8, "--quiet")
    ckpt = torch.load(out / "checkpoint.pt", weights_only=True)
    assert ckpt["config"]["model"] == "hierarchical"
    assert any(k.startswith("fine_field.") for k in ckpt["model"])


def test_eval_matches_training_validation(trained, data):
    proc = run_toolkit("eval", trained / "checkpoint.pt", "--data", data, "--split", "val")
    result = json.loads(proc.stdout.strip().splitlines()[-1])
    last_val = float([r for r in read_csv(trained / "metrics.csv") if r["val_psnr"]][-1]["val_psnr"])
    assert result["num_images"] == 2 and len(result["psnr_per_image"]) == 2
    assert abs(result["psnr"] - last_val) < 0.01
    assert 0 < result["ssim"] <= 1 and result["seconds_per_frame"] > 0


def test_render_test_poses_and_orbit(trained, data, tmp_path):
    out = tmp_path / "r"
    run_toolkit("render", trained / "checkpoint.pt", "--out", out, "--poses", "test", "--data", data,
                "--outputs", "rgb,depth,opacity", "--acc-thresh", "0.3", "--background", "1,1,1", "--quiet")
    for k in ("rgb", "depth", "opacity"):
        assert len(list((out / k).glob("*.png"))) == 3
        gif = iio.imread(out / f"{k}.gif")
        assert gif.shape[0] == 3 and gif.shape[1:3] == (12, 12)
    out2 = tmp_path / "o"
    run_toolkit("render", trained / "checkpoint.pt", "--out", out2, "--poses", "orbit", "--frames", 4, "--scale", 2, "--quiet")
    assert iio.imread(out2 / "rgb.gif").shape[:3] == (4, 24, 24)


def test_demo_runs_end_to_end(tmp_path):
    out = tmp_path / "demo"
    proc = run_toolkit("demo", "--out", out, "--steps", 10, "--size", 12, "--model", "small", "--frames", 3, "--quiet")
    assert "val PSNR" in proc.stdout
    for rel in ("train/metrics.csv", "train/checkpoint.pt", "train/psnr.png", "orbit/rgb.gif", "orbit/depth.gif"):
        assert (out / rel).is_file(), rel


def test_fit_image_grid_encoding(tmp_path):
    from skimage import data as skdata
    from skimage.transform import resize

    img = (resize(skdata.astronaut(), (48, 48), anti_aliasing=True) * 255).astype(np.uint8)
    iio.imwrite(tmp_path / "img.png", img)
    out = tmp_path / "grid"
    run_toolkit("fit-image", tmp_path / "img.png", "--out", out, "--encoding", "grid", "--steps", 60, "--log-every", 20,
                "--snapshots", "1", "--quiet")
    psnrs = [float(r["psnr"]) for r in read_csv(out / "metrics.csv")]
    # measured (seed 0): 11.0 dB at step 1, 30.4 at step 40, 35.4 at step 60 (the finest level has a cell per pixel)
    assert psnrs[-1] > 28, psnrs


def test_train_fast_model_with_settings(tmp_path, data):
    out = tmp_path / "fast"
    run_toolkit("train", data, "--out", out, "--model", "fast", "--steps", 20, "--val-every", 10, "--batch-rays", 128,
                "--set", "resolution=16", "occupancy_resolution=8", "num_samples=32", "aabb=[-1.2,-1.2,-1.2,1.2,1.2,1.2]",
                "--quiet")
    ckpt = torch.load(out / "checkpoint.pt", weights_only=True)
    assert ckpt["config"]["model"] == "fast" and ckpt["config"]["resolution"] == 16
    assert ckpt["config"]["aabb"] == [-1.2, -1.2, -1.2, 1.2, 1.2, 1.2]
    rows = read_csv(out / "metrics.csv")
    assert [int(r["step"]) for r in rows if r["val_psnr"]] == [10, 20]
