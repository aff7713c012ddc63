"""Structure-from-motion poses (``toolkit capture --poses sfm``, :mod:`toolkit.calibration.sfm`,
:mod:`toolkit.calibration.sfm_align`).

The alignment and comparison are checked on synthetic cameras (no pycolmap needed); the
reconstruction on 10 consecutive capture_mouse object photos at half size, SfM at 512 px, with a
camera calibrated from every fourth calibration photo (skipped when pycolmap or the data is absent).
"""

from __future__ import annotations

import os
import subprocess
import sys

import numpy as np
import pytest
import torch

from sfm_fixtures import ROOT, half_size_copies, need_pycolmap_and_data
from toolkit.calibration.board import tag_object_points
from toolkit.calibration.sfm_align import (align_similarity, align_to_tag, apply_similarity, pose_disagreement,
                                           triangulate_corners)
from toolkit.calibration.synthetic import project_points
from toolkit.cameras import look_at
from toolkit.errors import ToolkitError

OBJECT_PHOTOS = slice(0, 10)  # IMG_4529..IMG_4538: the first 10 (the mouse hides the tag in some)


def _rotation(axis, deg):
    import cv2

    return cv2.Rodrigues(np.asarray(axis, dtype=np.float64) / np.linalg.norm(axis) * np.radians(deg))[0]


def _cameras(n=8):
    """Cameras on a ring 0.3 m from the origin looking at it (OpenCV c2w)."""
    out = []
    for i in range(n):
        a = 2 * np.pi * i / n
        eye = np.array([0.3 * np.cos(a), 0.3 * np.sin(a), 0.2])
        c2w = look_at(torch.tensor(eye[None]), torch.zeros(1, 3, dtype=torch.float64),
                      torch.tensor([[0.0, 0.0, 1.0]], dtype=torch.float64))
        out.append(c2w.double().numpy()[0])
    return np.stack(out)


class _Recon:
    """A stand-in reconstruction: the true cameras moved into another frame (scale, turn, shift)."""

    def __init__(self, c2ws, K, scale, R, t):
        from toolkit.calibration.sfm_align import Similarity

        self.registered = [f"{i:02d}.jpg" for i in range(len(c2ws))]
        self.c2ws = apply_similarity(Similarity(scale, R, t, np.ones(3, bool), 0.0), c2ws)
        self.K, self.dist = K, np.zeros(5)

    def c2w_of(self, name):
        return self.c2ws[self.registered.index(name)]


def test_align_similarity_recovers_a_similarity_despite_outliers():
    rng = np.random.default_rng(3)
    src = rng.normal(size=(30, 3))
    R = _rotation([1, 2, 3], 40)
    dst = 0.37 * src @ R.T + [0.1, -0.2, 0.3] + rng.normal(scale=1e-4, size=src.shape)
    dst[[2, 11, 17]] += 2.0  # three gross outliers
    fit = align_similarity(src, dst)
    assert sorted(np.flatnonzero(~fit.inliers).tolist()) == [2, 11, 17]
    assert fit.scale == pytest.approx(0.37, rel=1e-3)
    assert np.allclose(fit.R, R, atol=1e-3)
    plain = align_similarity(src, dst, robust=False)
    assert abs(plain.scale - 0.37) > 10 * abs(fit.scale - 0.37)  # the outliers pull the plain fit


def test_align_similarity_refuses_mismatched_shapes():
    with pytest.raises(ValueError, match="same shape"):
        align_similarity(np.zeros((4, 3)), np.zeros((5, 3)))


def test_align_to_tag_by_corners_recovers_the_tag_frame():
    K = np.array([[500.0, 0, 320], [0, 500, 240], [0, 0, 1]])
    truth = _cameras()
    tag = tag_object_points(0.1)
    rng = np.random.default_rng(0)
    corners = {f"{i:02d}.jpg": project_points(tag, K, np.zeros(5), c) + rng.normal(scale=0.2, size=(4, 2))
               for i, c in enumerate(truth)}
    recon = _Recon(truth, K, 3.7, _rotation([0.3, -1, 0.2], 70), np.array([1.0, 2.0, -0.5]))
    pts, n = triangulate_corners(corners, recon)
    assert n == len(truth)
    sim, used = align_to_tag(recon, {}, corners, 0.1)
    assert used == "corners"
    rot, pos = pose_disagreement(truth, apply_similarity(sim, recon.c2ws))
    assert rot.max() < 0.5 and pos.max() < 0.003  # 0.2 px corner noise: well under a degree, a few mm


def test_align_to_tag_by_centres_rejects_a_wrong_tag_pose():
    truth = _cameras(10)
    recon = _Recon(truth, np.eye(3), 0.5, _rotation([0, 0, 1], 30), np.zeros(3))
    tag_c2ws = {n: c.copy() for n, c in zip(recon.registered, truth)}
    tag_c2ws["03.jpg"][:3, 3] += [0.2, 0.0, 0.0]  # a tag pose 20 cm off
    sim, used = align_to_tag(recon, tag_c2ws, {}, 0.1, method="centres")
    assert used == "centres" and not sim.inliers[3] and sim.inliers.sum() == 9
    assert sim.scale == pytest.approx(2.0, rel=1e-6)


def test_pose_disagreement_measures_rotation_and_position():
    a = _cameras(2)
    b = a.copy()
    b[1, :3, :3] = b[1, :3, :3] @ _rotation([0, 1, 0], 3.0)
    b[1, :3, 3] += [0.0, 0.004, 0.0]
    rot, pos = pose_disagreement(a, b)
    assert rot[0] == pytest.approx(0.0, abs=1e-6) and rot[1] == pytest.approx(3.0, abs=1e-6)
    assert pos[1] == pytest.approx(0.004)


def test_import_toolkit_does_not_import_pycolmap():
    code = "import sys, toolkit, toolkit.calibration, toolkit.calibration.capture; print('pycolmap' in sys.modules)"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True,
                         cwd=os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__)))))
    assert out.stdout.strip() == "False"


def test_capture_sfm_without_pycolmap_says_how_to_install(tmp_path, monkeypatch, capsys):
    import imageio.v3 as iio

    from toolkit.calibration import save_camera
    from toolkit.cli import main

    monkeypatch.setitem(sys.modules, "pycolmap", None)  # import fails as when it is not installed
    for i in range(3):
        iio.imwrite(tmp_path / f"{i}.png", np.zeros((48, 64, 3), np.uint8))
    save_camera(tmp_path / "cam.json", {"K": np.array([[50.0, 0, 32], [0, 50, 24], [0, 0, 1]]), "dist": np.zeros(5),
                                         "image_size": (64, 48)})
    before = sorted(os.listdir(tmp_path))
    rc = main(["capture", str(tmp_path), "--camera", str(tmp_path / "cam.json"), "--tag-size", "0.1",
               "--poses", "sfm", "--out", str(tmp_path / "out" / "d.npz"), "--quiet"])
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 2 and len(err) == 1
    assert err[0].startswith("error: ") and 'pip install -e ".[sfm]"' in err[0]
    assert sorted(os.listdir(tmp_path)) == before


# -- pycolmap on real photos ---------------------------------------------------------------------


@pytest.fixture(scope="module")
def mouse(tmp_path_factory):
    """capture_mouse at half size: a camera from every fourth calibration photo, the tag capture and
    the SfM capture of 10 object photos, and copies of those with the tag blacked out."""
    need_pycolmap_and_data()
    from toolkit.calibration import calibrate_photos, list_images
    from toolkit.calibration.capture import (ImageSettings, PoseSettings, SplitSettings, TagSettings,
                                             capture_with_settings)

    d = tmp_path_factory.mktemp("sfm_mouse")
    calib = half_size_copies(list_images(str(ROOT / "calibration"))[::4], d / "calibration")
    photos = list_images(str(ROOT / "object"))[OBJECT_PHOTOS]
    obj = half_size_copies(photos, d / "object")
    cam = calibrate_photos(str(calib), tag_size=0.06)
    groups = (TagSettings(tag_size=0.1), ImageSettings(width=64), SplitSettings(n_test=2, min_frames=5))
    tag = capture_with_settings(str(obj), cam, *groups)
    sfm = capture_with_settings(str(obj), cam, *groups, poses=PoseSettings(source="sfm", max_size=512))
    return {"camera": cam, "tag": tag, "sfm": sfm, "folder": d, "photos": photos, "object": obj}


def test_sfm_registers_the_photos_with_a_small_error(mouse):
    data, report = mouse["sfm"]
    sfm = report["sfm"]
    assert sfm["of"] == 10 and sfm["registered"] >= 9
    assert sfm["mean_reprojection_error_px"] < 1.0
    assert report["n_frames"] == sfm["registered"] and report["poses"] == "sfm"
    assert data["points_xyz"].dtype == np.float32 and data["points_xyz"].shape == (sfm["n_points"], 3)
    assert data["points_rgb"].dtype == np.uint8 and sfm["n_points"] > 200


def test_sfm_poses_agree_with_the_tag_poses(mouse):
    _, report = mouse["sfm"]
    check = report["sfm"]["tag_vs_sfm"]
    assert report["sfm"]["alignment"]["method"] == "corners"
    assert check["n"] >= 5
    assert check["rotation_deg"]["median"] < 3.0 and check["position_m"]["median"] < 0.02
    per = {f["file"]: f["tag_vs_sfm"] for f in report["frames"]}
    assert sum(v is not None for v in per.values()) == check["n"]


def test_sfm_points_lie_on_and_above_the_tag_plane(mouse):
    data, _ = mouse["sfm"]
    z = data["points_xyz"][:, 2]
    assert np.mean(np.abs(z) < 0.01) > 0.3  # most features are the floor around the tag: z = 0
    assert np.mean(z > -0.02) > 0.95


def test_sfm_capture_validates_on_the_tag_captures_val_photos(mouse):
    val = [{f["file"] for f in r["frames"] if f["split"] == "val"} for _, r in (mouse["tag"], mouse["sfm"])]
    assert val[0] and val[0] == val[1]


def test_sfm_registers_the_photos_with_the_tag_blacked_out(mouse):
    from toolkit.calibration.sfm import reconstruct

    dark = half_size_copies(mouse["photos"], mouse["folder"] / "tagless", black_tag=True)
    recon = reconstruct(sorted(str(p) for p in dark.iterdir()), max_size=512, progress=False)
    assert len(recon.registered) >= 9 and recon.reprojection_error_px < 1.0


def test_sfm_on_unrelated_images_is_one_clear_error(tmp_path):
    pytest.importorskip("pycolmap", reason='pycolmap not installed (pip install -e ".[sfm]")')
    import imageio.v3 as iio

    from toolkit.calibration.sfm import reconstruct

    rng = np.random.default_rng(0)
    paths = []
    for i in range(3):
        paths.append(str(tmp_path / f"{i}.png"))
        iio.imwrite(paths[-1], (rng.random((96, 128, 3)) * 255).astype(np.uint8))
    with pytest.raises(ToolkitError) as exc:
        reconstruct(paths, max_size=128, progress=False)
    assert "\n" not in str(exc.value) and "no reconstruction from the 3 photos" in str(exc.value)
