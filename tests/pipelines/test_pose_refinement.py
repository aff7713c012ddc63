"""``toolkit train --refine-poses``, ``toolkit eval --align-poses`` and ``toolkit render`` with refined cameras."""

from __future__ import annotations

import csv
import json
import shutil

import pytest
import torch

from pipeline_fixtures import TINY_MODEL, run_toolkit, tiny_dataset
from toolkit.camera_opt import align_cameras, refined_frame_alignment
from toolkit.checkpoints import load_checkpoint
from toolkit.pipelines.camera_refine import camera_lr
from toolkit.pipelines.train_nerf import budget_fraction

pytestmark = pytest.mark.slow  # end-to-end runs of the commands


@pytest.fixture(scope="module")
def data(tmp_path_factory):
    return tiny_dataset(tmp_path_factory.mktemp("data"))


@pytest.fixture(scope="module")
def refined(tmp_path_factory, data):
    out = tmp_path_factory.mktemp("refined")
    run_toolkit("train", data, "--out", out, "--model", "vanilla", "--steps", 30, "--val-every", 15, *TINY_MODEL,
                "--refine-poses", "--refine-focal", "--pose-lr", "0.01", "--pose-warmup-steps", "10", "--pose-zero-mean", "--quiet")
    return out


@pytest.fixture(scope="module")
def plain(tmp_path_factory, data):
    out = tmp_path_factory.mktemp("plain")
    run_toolkit("train", data, "--out", out, "--model", "vanilla", "--steps", 30, "--val-every", 15, *TINY_MODEL, "--quiet")
    return out


def test_refined_run_records_its_cameras(refined, plain):
    ck = load_checkpoint(refined / "checkpoint.pt")
    cam = ck["camera"]
    assert cam["settings"]["num_frames"] == 6 and cam["settings"]["refine_focal"] is True
    assert cam["pose_settings"]["lr"] == 0.01 and cam["pose_settings"]["warmup_steps"] == 10
    tangent = cam["state"]["tangent"]
    assert tangent.shape == (6, 6) and float(tangent.abs().max()) > 0  # it moved
    # the pivots on the scene centre (the default); --pose-zero-mean: no motion shared by every frame
    assert cam["pose_settings"]["zero_mean"] is True and cam["pose_settings"]["pivot"] == "scene"
    assert float(tangent.mean(dim=0).abs().max()) < 1e-6
    assert len(cam["settings"]["pivot_depths"]) == 6 and min(cam["settings"]["pivot_depths"]) > 0
    # the refined cameras in the scene are the given ones times exp(tangent)
    from toolkit.camera_opt import CameraCorrection

    corr = CameraCorrection(**cam["settings"])
    corr.load_state_dict(cam["state"])
    assert torch.allclose(ck["scene"]["refined_c2ws"], corr.corrected(ck["scene"]["train_c2ws"]).detach(), atol=1e-6)
    # the camera group's lr is the camera schedule's at the last step, the field's is untouched
    groups = ck["optimizer"]["param_groups"]
    opt = torch.optim.Adam([{"params": [torch.zeros(1, requires_grad=True)], "camera": True}])
    expected = camera_lr(opt, cam["pose_settings"], 30, budget_fraction(30, 0.0, 30, None))
    assert groups[-1]["lr"] == pytest.approx(expected) and groups[-1]["camera"] is True
    assert groups[0]["lr"] == pytest.approx(load_checkpoint(plain / "checkpoint.pt")["optimizer"]["param_groups"][0]["lr"])
    with open(refined / "cameras.csv") as fh:
        rows = list(csv.DictReader(fh))
    assert [int(r["step"]) for r in rows] == [15, 30]
    assert float(rows[-1]["mean_rotation_deg"]) == pytest.approx(float(corr.rotation_deg().mean()), rel=1e-5)
    with open(refined / "corrections.csv") as fh:
        per_frame = list(csv.DictReader(fh))
    assert len(per_frame) == 6 and float(per_frame[2]["v3"]) == pytest.approx(float(tangent[2, 3]), rel=1e-4, abs=1e-9)
    assert "camera" not in load_checkpoint(plain / "checkpoint.pt")


def test_overwrite_starts_the_camera_logs_afresh(refined, data, tmp_path):
    out = tmp_path / "again"
    shutil.copytree(refined, out)
    run_toolkit("train", data, "--out", out, "--model", "vanilla", "--steps", 15, "--val-every", 15, *TINY_MODEL,
                "--refine-poses", "--overwrite", "--quiet")
    with open(out / "cameras.csv") as fh:
        assert [int(r["step"]) for r in csv.DictReader(fh)] == [15]  # not the replaced run's 15, 30 before it


def test_eval_align_poses_reports_the_method(refined, data):
    plain_eval = json.loads(run_toolkit("eval", refined / "checkpoint.pt", "--data", data).stdout)
    aligned = json.loads(run_toolkit("eval", refined / "checkpoint.pt", "--data", data, "--align-poses").stdout)
    photo = json.loads(run_toolkit("eval", refined / "checkpoint.pt", "--data", data, "--align-poses", "--align-steps", "5").stdout)
    assert plain_eval["pose_alignment"] == {"method": "none", "refined_model": True}
    assert aligned["pose_alignment"]["method"] == "umeyama" and aligned["pose_alignment"]["steps"] == 0
    assert photo["pose_alignment"]["method"] == "umeyama+photometric" and photo["pose_alignment"]["steps"] == 5
    assert aligned["pose_alignment"]["focal_scale"] != 1.0  # the learned focal applies to the evaluated views
    assert all(r["num_images"] == 2 for r in (plain_eval, aligned, photo))


def test_align_poses_on_a_model_without_refinement_changes_nothing(plain, data):
    a = json.loads(run_toolkit("eval", plain / "checkpoint.pt", "--data", data).stdout)
    b = json.loads(run_toolkit("eval", plain / "checkpoint.pt", "--data", data, "--align-poses").stdout)
    assert b["pose_alignment"]["scale"] == pytest.approx(1.0, abs=1e-9)
    assert b["psnr"] == pytest.approx(a["psnr"], abs=1e-4)


def test_render_test_poses_of_a_refined_model_are_aligned(refined, data, tmp_path):
    run_toolkit("render", refined / "checkpoint.pt", "--out", tmp_path / "r", "--poses", "test", "--max-frames", "1", "--quiet")
    assert len(list((tmp_path / "r" / "rgb").glob("*.png"))) == 1
    ck = load_checkpoint(refined / "checkpoint.pt")
    s, R, t = refined_frame_alignment(ck["scene"]["train_c2ws"], ck["scene"]["refined_c2ws"])
    moved = align_cameras(ck["scene"]["train_c2ws"].double(), s, R, t)
    # the fit is a least-squares one: it moves the given cameras closer to the refined ones than no move
    before = (ck["scene"]["train_c2ws"][:, :3, 3] - ck["scene"]["refined_c2ws"][:, :3, 3]).norm(dim=-1).mean()
    after = (moved[:, :3, 3].float() - ck["scene"]["refined_c2ws"][:, :3, 3]).norm(dim=-1).mean()
    assert after <= before + 1e-7


@pytest.mark.parametrize("args, message", [
    (["--pose-lr", "0.01"], "--pose-lr needs --refine-poses"),
    (["--pose-weight", "1"], "--pose-weight needs --refine-poses"),
    (["--pose-pivot", "camera"], "--pose-pivot needs --refine-poses"),
])
def test_pose_flags_need_refinement(data, tmp_path, args, message):
    proc = run_toolkit("train", data, "--out", tmp_path / "x", "--steps", "1", *TINY_MODEL, *args, "--quiet", check_rc=2)
    assert message in proc.stderr and "Traceback" not in proc.stderr


def test_align_steps_need_align_poses(plain, data):
    proc = run_toolkit("eval", plain / "checkpoint.pt", "--data", data, "--align-steps", "3", check_rc=2)
    assert "--align-steps needs --align-poses" in proc.stderr


def test_resume_must_keep_refinement(refined, data, tmp_path):
    import shutil

    copy = tmp_path / "copy"
    shutil.copytree(refined, copy)
    proc = run_toolkit("train", data, "--out", copy, "--model", "vanilla", "--steps", 40, *TINY_MODEL, "--resume", "--quiet",
                       check_rc=2)
    assert "with pose refinement" in proc.stderr


def test_show_draws_given_and_refined_cameras(refined, plain, data, tmp_path):
    png = tmp_path / "view.png"
    run_toolkit("show", data, "--out", png, "--checkpoint", refined / "checkpoint.pt", "--window", "320,240")
    assert png.stat().st_size > 0
    proc = run_toolkit("show", data, "--out", tmp_path / "v2.png", "--checkpoint", plain / "checkpoint.pt", check_rc=2)
    assert "not from a run with --refine-poses" in proc.stderr
    assert (refined / "corrections.png").stat().st_size > 0


def _demo_runs(tmp_path, settings, perturb, align_steps=0):
    from toolkit.camera_opt import perturb_poses, pose_errors
    from toolkit.cameras import Cameras
    from toolkit.data import Split, load_dataset
    from toolkit.data.demo_scene import make_demo_dataset
    from toolkit.pipelines.evaluate import evaluate_checkpoint
    from toolkit.pipelines.train_nerf import train_nerf

    path = make_demo_dataset(tmp_path / "demo.npz", size=32, n_train=20, n_val=3, n_test=2, seed=0)
    # the density lr these bounds were measured with (the preset's 3x gives a sharper field sooner
    # and other figures; docs/pose_refinement.md)
    cfg = {"model": "fast", "resolution": 48, "occupancy_resolution": 16, "num_samples": 96, "batch_rays": 1024,
           "aabb": [-1.5, -1.5, -1.5, 1.5, 1.5, 1.5], "density_lr_scale": 1.0}
    out = {}
    for name, refine in (("plain", False), ("refined", True)):
        ds = load_dataset(path)
        clean = ds.train.cameras.c2w.clone()
        if perturb:
            ds.train = Split(Cameras(ds.train.cameras.K, perturb_poses(clean, 2.0, 0.02, seed=0), 32, 32), ds.train.images)
        folder = tmp_path / name
        train_nerf(ds, cfg, folder, steps=300, val_every=300, progress=False, refine_poses=refine, pose_settings=settings)
        ev = evaluate_checkpoint(folder / "checkpoint.pt", path, "val", align_poses=True, align_steps=align_steps,
                                 notes=open(__import__("os").devnull, "w"))
        err = None
        if refine:
            err = pose_errors(load_checkpoint(folder / "checkpoint.pt")["camera"]["refined_c2ws"], clean)
        out[name] = (ev["psnr"], err)
    return out


def test_refinement_on_clean_poses_costs_little(tmp_path):
    """The generated scene (32 px, 20 frames), fast model, 300 steps, with and without refinement on its exact poses.

    Scored as the pose issue asks a refined model to be scored (BARF's protocol, the same for both
    runs): the val cameras moved into the model's frame (Umeyama), then each view's pose fitted to
    its image for 100 steps with the field frozen, on all its pixels. Measured with the default pose
    settings: 28.50 dB without and 28.46 dB with refinement (-0.04 dB; the issue's bound is 0.3), the
    cameras within a pixel of their exact poses (0.84 deg; a pixel is 1.2 deg). With the similarity alone the
    refined run scores 25.97 dB: this scene is nearly symmetric about its centre, and the part of
    the cameras' wandering all frames share is not a similarity (docs/pose_refinement.md).
    Bounds: 0.3 dB, and under a pixel of drift.
    """
    runs = _demo_runs(tmp_path, None, perturb=False, align_steps=100)
    plain, (refined, err) = runs["plain"][0], runs["refined"]
    assert abs(refined - plain) < 0.3, (plain, refined)
    assert float(err["rotation_deg"].mean()) < 1.2


def test_refinement_with_the_field_brings_perturbed_poses_back(tmp_path):
    """The same scene with its training poses moved by 2 deg and 2 % of the camera distance (seeded).

    Measured (this seed, default settings, 300 steps): val PSNR (aligned) 21.21 dB without
    refinement, 25.68 dB with it (clean poses: 28.05 dB); mean rotation error 2.0 -> 1.37 deg
    (about a pixel). Bounds: a gain of at least 3 dB and the error below 1.6 deg.
    """
    runs = _demo_runs(tmp_path, None, perturb=True)
    plain, (refined, err) = runs["plain"][0], runs["refined"]
    assert refined > plain + 3.0
    assert float(err["rotation_deg"].mean()) < 1.6
