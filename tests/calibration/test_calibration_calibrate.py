"""Calibration against ground truth, skipped photos, misdetections, camera.json and the command."""

from __future__ import annotations

import argparse
import json

import numpy as np
import pytest
import torch

from calibration_fixtures import (BOARD_SPEC, calibrated_camera, calibration_set, link_photos,
                                  write_bad_photos)
from toolkit.calibration import synthetic as S
from toolkit.calibration.board import grid_board, load_board, tag_object_points
from toolkit.calibration.calibrate import calibrate_camera, calibrate_photos
from toolkit.calibration.camera_io import load_camera, save_camera
from toolkit.calibration.detection import TagDetection
from toolkit.errors import ToolkitError


def _model_error_px(K_gt, d_gt, K_est, d_est, width, height, step=16):
    """RMS over a pixel grid of: take the ray the true camera sees at a pixel, project it with the
    estimated camera, distance to the pixel. Measures K and distortion together."""
    from kornia.geometry.calibration import undistort_points

    u, v = np.meshgrid(np.arange(0, width, step) + 0.5, np.arange(0, height, step) + 0.5)
    uv = np.stack([u.ravel(), v.ravel()], -1)
    Kc = torch.tensor(K_gt, dtype=torch.float64).clone()
    Kc[:2, 2] -= 0.5
    xy = undistort_points(torch.from_numpy(uv - 0.5)[None], Kc[None], torch.tensor(d_gt)[None],
                          new_K=torch.eye(3, dtype=torch.float64)[None], num_iters=50)[0].numpy()
    X = np.concatenate([xy, np.ones((len(xy), 1))], 1)
    proj = S.project_points(X, K_est, d_est, np.eye(4))
    return float(np.sqrt(((proj - uv) ** 2).sum(1).mean()))


def test_board_calibration_recovers_ground_truth():
    s = calibration_set()
    cam = calibrated_camera()
    K, K_gt = np.array(cam["K"]), s["K"]
    assert abs(K[0, 0] / K_gt[0, 0] - 1) < 0.005
    assert abs(K[1, 1] / K_gt[1, 1] - 1) < 0.005
    assert abs(K[0, 2] - K_gt[0, 2]) < 2.0
    assert abs(K[1, 2] - K_gt[1, 2]) < 2.0
    assert cam["rms_px"] < 0.5
    assert _model_error_px(K_gt, s["dist"], K, np.array(cam["dist"]), 640, 480) < 0.5
    assert cam["image_size"] == [640, 480]
    assert len(cam["photos"]) == 14 and cam["skipped"] == []
    assert all(p["rms_px"] < 0.5 for p in cam["photos"])


def test_calibration_without_board_infers_the_layout():
    """No --board: each tag is first its own target, then the sheet's layout is inferred from the
    photos and the calibration rerun with it; that meets the same bars as the known board."""
    s = calibration_set()
    cam = calibrate_photos(s["folder"], tag_size=BOARD_SPEC["marker_size"])
    assert cam["target"] == "inferred-board" and len(cam["inferred_board"]) == 20
    K, K_gt = np.array(cam["K"]), s["K"]
    assert abs(K[0, 0] / K_gt[0, 0] - 1) < 0.005 and abs(K[1, 1] / K_gt[1, 1] - 1) < 0.005
    assert abs(K[0, 2] - K_gt[0, 2]) < 2.0 and abs(K[1, 2] - K_gt[1, 2]) < 2.0
    assert cam["rms_px"] < 0.5
    # the inferred layout matches the printed one up to the choice of reference tag
    true = grid_board(5, 4, 0.04, 0.012)
    inf = {int(k): np.array(v) for k, v in cam["inferred_board"].items()}
    # (re-measured by triangulation: the reference tag is no longer exactly the canonical square)
    ref = min(inf, key=lambda k: np.abs(inf[k] - tag_object_points(0.04)).max())
    assert np.abs(inf[ref] - tag_object_points(0.04)).max() < 1e-4
    for k, v in inf.items():  # the reference tag's frame is the sheet's, shifted to the tag's centre
        assert np.abs(v - (true[k] - true[ref].mean(0))).max() < 1e-3, k


def test_per_tag_calibration_with_separate_tags():
    """Each tag as its own 4-corner target (tags not on one sheet): weaker (documented), still sane."""
    s = calibration_set()
    cam = calibrate_photos(s["folder"], tag_size=BOARD_SPEC["marker_size"], infer_layout=False)
    assert cam["target"] == "per-tag"
    K, K_gt = np.array(cam["K"]), s["K"]
    assert abs(K[0, 0] / K_gt[0, 0] - 1) < 0.02
    assert abs(K[0, 2] - K_gt[0, 2]) < 10 and abs(K[1, 2] - K_gt[1, 2]) < 15
    assert cam["rms_px"] < 0.5


def test_bad_photos_are_skipped_and_reported(tmp_path):
    s = calibration_set()
    folder = tmp_path / "photos"
    link_photos(s["paths"][:8], str(folder))
    names = write_bad_photos(str(folder))
    (folder / "zz_corrupt.jpg").write_bytes(b"\x00garbage")
    cam = calibrate_photos(str(folder), board=load_board(s["board"]))
    reasons = {r["file"]: r["reason"] for r in cam["skipped"]}
    assert set(reasons) == set(names.values()) | {"zz_corrupt.jpg"}
    assert "DICT_6X6_50" in reasons[names["other_dictionary"]]
    assert "no DICT_4X4_50 tag" in reasons[names["no_tag"]]
    assert "blurry" in reasons[names["blurry"]] or "not detected" in reasons[names["blurry"]] \
        or "no DICT_4X4_50 tag" in reasons[names["blurry"]]
    assert "unreadable" in reasons["zz_corrupt.jpg"]
    assert len(cam["photos"]) == 8
    assert abs(cam["K"][0][0] / s["K"][0, 0] - 1) < 0.01


def test_moderately_blurred_photo_with_detected_tags_is_skipped_as_blurry(tmp_path):
    import cv2
    import imageio.v3 as iio

    s = calibration_set()
    folder = tmp_path / "photos"
    link_photos(s["paths"][:6], str(folder))
    blurred = cv2.GaussianBlur(s["images"][6], (0, 0), 3.0)
    iio.imwrite(folder / "zz_blur3.png", blurred)
    cam = calibrate_photos(str(folder), board=load_board(s["board"]), min_sharpness=0.15)
    reasons = {r["file"]: r["reason"] for r in cam["skipped"]}
    assert reasons["zz_blur3.png"].startswith("blurry")


def test_no_usable_photo_is_a_clear_error(tmp_path):
    write_bad_photos(str(tmp_path))
    with pytest.raises(ValueError, match=r"0 usable photo\(s\) out of 3.*DICT_6X6_50"):
        calibrate_photos(str(tmp_path), tag_size=0.04)
    empty = tmp_path / "empty"
    empty.mkdir()
    with pytest.raises(ValueError, match="no image files"):
        calibrate_photos(str(empty), tag_size=0.04)
    with pytest.raises(ValueError, match="tag_size"):
        calibrate_photos(str(tmp_path), tag_size=-1.0)


def test_misdetected_tag_is_dropped():
    """A tag reported with the wrong id (its corners belong elsewhere) is rejected as an outlier."""
    K = np.array([[500.0, 0, 320], [0, 500, 240], [0, 0, 1]])
    board = grid_board(5, 4, 0.04, 0.012)
    poses = S.random_poses(8, distance=(0.4, 0.5), elevation_deg=(45, 70), seed=3)
    rng = np.random.default_rng(0)
    dets = []
    for p in poses:
        dets.append([TagDetection(t, S.project_points(c, K, np.zeros(5), p) + rng.normal(0, 0.05, (4, 2)))
                     for t, c in board.items()])
    dets[2][0] = TagDetection(0, dets[2][7].corners.copy())  # tag 7's corners reported as tag 0
    res = calibrate_camera(dets, (640, 480), board=board)
    assert {(d["photo"], d["tag_id"]) for d in res.dropped_tags} >= {(2, 0)}
    assert res.rms < 0.2
    assert abs(res.K[0, 0] / 500 - 1) < 0.005


def test_camera_json_round_trip(tmp_path):
    cam = calibrated_camera()
    p = tmp_path / "camera.json"
    save_camera(p, cam)
    back = load_camera(p)
    assert np.allclose(back["K"], cam["K"]) and back["image_size"] == (640, 480)
    raw = json.loads(p.read_text())
    for key in ("K", "dist", "image_size", "rms_px", "photos", "skipped", "pixel_convention"):
        assert key in raw
    (tmp_path / "bad.json").write_text('{"K": [1, 2]}')
    with pytest.raises(ValueError, match="bad.json"):
        load_camera(tmp_path / "bad.json")


def test_calibrate_command(tmp_path, capsys):
    from toolkit.calibration.commands import register

    s = calibration_set()
    parser = argparse.ArgumentParser()
    register(parser.add_subparsers(dest="command"))
    out = tmp_path / "camera.json"
    args = parser.parse_args(["calibrate", s["folder"], "--board", s["board"], "--out", str(out), "--quiet"])
    assert args.func(args) == 0
    assert "RMS=" in capsys.readouterr().out
    assert abs(load_camera(out)["K"][0, 0] / s["K"][0, 0] - 1) < 0.005
    bad = tmp_path / "bad"
    write_bad_photos(str(bad))
    args = parser.parse_args(["calibrate", str(bad), "--tag-size", "0.04", "--out", str(tmp_path / "c2.json")])
    with pytest.raises(ToolkitError, match="usable"):
        args.func(args)
    args = parser.parse_args(["calibrate", str(bad), "--out", str(tmp_path / "c3.json")])
    with pytest.raises(ToolkitError, match="--tag-size"):
        args.func(args)


def test_cli_entry_point_reports_error(tmp_path, capsys):
    cli = pytest.importorskip("toolkit.cli", reason="toolkit.cli is not written yet")
    write_bad_photos(str(tmp_path))
    rc = cli.main(["calibrate", str(tmp_path), "--tag-size", "0.04", "--out", str(tmp_path / "c.json"), "--quiet"])
    assert rc == 2
    assert "error: photos: 0 usable photo(s)" in capsys.readouterr().err
