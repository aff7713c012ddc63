"""Packaging: npz layout, the c2w/K conventions (rays through the tag's corners hit the tag),
undistortion/crop/resize, the report (skips, coverage, near/far, warnings) and the command."""

from __future__ import annotations

import argparse
import functools
import json

import numpy as np
import pytest
import torch

from calibration_fixtures import TAG_SIZE, calibrated_camera, link_photos, object_set, write_bad_photos
from toolkit.calibration import synthetic as S
from toolkit.calibration.board import tag_object_points
from toolkit.calibration.camera_io import save_camera
from toolkit.calibration.capture import capture_dataset, coverage, near_far, save_dataset, split_indices
from toolkit.calibration.detection import detect_tags
from toolkit.calibration.undistort import crop, resize, undistort, valid_box
from toolkit.errors import ToolkitError


@functools.lru_cache(maxsize=None)
def _captured():
    return capture_dataset(object_set()["folder"], calibrated_camera(), tag_size=TAG_SIZE, width=200)


def test_npz_layout(tmp_path):
    data, report = _captured()
    n = report["n_frames"]
    assert n == 24 and report["n_train"] + report["n_val"] == n and report["n_val"] >= 2
    H, W = report["image_size"][1], report["image_size"][0]
    assert W == 200 and H == 150
    assert data["images_train"].shape == (report["n_train"], H, W, 3) and data["images_train"].dtype == np.uint8
    assert data["c2ws_train"].shape == (report["n_train"], 4, 4) and data["c2ws_train"].dtype == np.float32
    assert data["images_val"].shape[0] == data["c2ws_val"].shape[0] == report["n_val"]
    assert data["c2ws_test"].shape == (60, 4, 4)
    assert data["focal"].shape == () and float(data["focal"]) == pytest.approx(float(data["K"][0, 0]))
    assert data["K"].shape == (3, 3) and data["K"].dtype == np.float32
    assert 0 < float(data["near"]) < float(data["far"])
    # the test orbit looks at the tag like the Lego file's cameras look at the origin
    c = data["c2ws_test"]
    to_origin = -c[:, :3, 3] / np.linalg.norm(c[:, :3, 3], axis=1, keepdims=True)
    assert np.allclose(np.einsum("ni,ni->n", c[:, :3, 2], to_origin), 1.0, atol=1e-4)
    p = tmp_path / "d.npz"
    save_dataset(p, data)
    with np.load(p) as z:
        assert set(z.files) == {"images_train", "c2ws_train", "images_val", "c2ws_val", "c2ws_test", "focal", "K",
                                "near", "far", "aabb", "background_model", "view_dependence", "grid_lr_scale"}
        assert float(z["grid_lr_scale"]) == pytest.approx(0.3)
        assert str(z["background_model"]) == "room"
        assert z["view_dependence"].dtype == np.bool_ and not bool(z["view_dependence"])
    # consistent synthetic photos: neighbours agree on the floor, no exposure warning
    agreement = report["photo_agreement"]
    assert agreement["pairs"] >= 12 and not agreement["exposure_varies"] and agreement["median_abs_log_gain"] < 0.02
    assert not any("exposure varies" in w for w in report["warnings"])
    json.dumps(report)  # JSON-ready


def test_packaged_poses_match_ground_truth():
    o = object_set()
    data, report = _captured()
    from toolkit.calibration.poses import rotation_error_deg

    c2w = np.array([f["c2w_opencv"] for f in report["frames"]])
    assert rotation_error_deg(c2w, o["c2w"]).max() < 0.5
    assert (np.linalg.norm(c2w[:, :3, 3] - o["c2w"][:, :3, 3], axis=1) / np.linalg.norm(o["c2w"][:, :3, 3], axis=1)
            ).max() < 0.01
    gl = np.array([f["c2w_opengl"] for f in report["frames"]])
    assert np.allclose(gl, c2w @ np.diag([1.0, -1, -1, 1]), atol=1e-6)


def _frames(data):
    return ([(data["images_train"][i], data["c2ws_train"][i]) for i in range(len(data["c2ws_train"]))]
            + [(data["images_val"][i], data["c2ws_val"][i]) for i in range(len(data["c2ws_val"]))])


def test_packaged_K_projects_tag_where_it_is_seen():
    """Project the tag's corners with the packaged K and c2w: they land on the corners detected in
    the packaged (undistorted, resized) images."""
    data, _ = _captured()
    K = data["K"].astype(np.float64)
    errs = []
    for img, c2w in _frames(data):
        d = detect_tags(img)
        if not d:
            continue
        errs.append(np.abs(S.project_points(tag_object_points(TAG_SIZE), K, np.zeros(5), c2w) - d[0].corners).max())
    assert len(errs) >= 12
    assert np.median(errs) < 0.5 and max(errs) < 1.0


def test_rays_through_tag_corners_hit_the_tag(tmp_path):
    """Through the training side's own loader and ray code: rays cast through the tag corners
    detected in the packaged images meet the paper (z = 0) at the tag's corners."""
    from toolkit.data import load_dataset  # the toolkit's own modules: a broken import fails the test
    from toolkit.rays import pixel_to_ray
    data, _ = _captured()
    p = tmp_path / "dataset.npz"
    save_dataset(p, data)
    ds = load_dataset(str(p))
    cams = ds.train.cameras
    truth = tag_object_points(TAG_SIZE)
    errs = []
    for i in range(len(cams)):
        img = (ds.train.images[i].numpy() * 255).round().astype(np.uint8)
        d = detect_tags(img)
        if not d:
            continue
        o, dirs = pixel_to_ray(cams.K[i].double(), cams.c2w[i].double(), torch.from_numpy(d[0].corners))
        t = -o[:, 2] / dirs[:, 2]
        assert (t > 0).all()
        hit = (o + t[:, None] * dirs).numpy()
        errs.append(np.linalg.norm(hit - truth, axis=1).max())
    assert len(errs) >= 10
    assert np.median(errs) < 0.1 * TAG_SIZE / 2 and max(errs) < 0.2 * TAG_SIZE / 2


def test_undistort_matches_pinhole_render():
    o = object_set()
    K, dist, c2w = o["K"], o["dist"], o["c2w"][10]
    scene = o["scene"]
    pinhole = S.render_view(scene, K, np.zeros(5), c2w, 640, 480, noise_std=0)
    distorted = S.render_view(scene, K, dist, c2w, 640, 480, noise_std=0)
    und = undistort(distorted, K, dist)
    x0, y0, x1, y1 = valid_box(K, dist, 640, 480)
    a = und[y0 + 4:y1 - 4, x0 + 4:x1 - 4].astype(float)
    b = pinhole[y0 + 4:y1 - 4, x0 + 4:x1 - 4].astype(float)
    psnr_und = 10 * np.log10(255 ** 2 / np.mean((a - b) ** 2))
    psnr_raw = 10 * np.log10(255 ** 2 / np.mean((distorted[y0 + 4:y1 - 4, x0 + 4:x1 - 4].astype(float) - b) ** 2))
    assert psnr_und > 30 and psnr_und > psnr_raw + 8


def test_crop_and_resize_move_K_exactly():
    img = np.zeros((480, 640, 3), np.uint8)
    K = np.array([[500.0, 0, 321.0], [0, 498, 239.0], [0, 0, 1]])
    c, Kc = crop(img, K, (10, 20, 610, 460))
    assert c.shape == (440, 600, 3) and Kc[0, 2] == 311.0 and Kc[1, 2] == 219.0
    r, Kr = resize(c, Kc, 300, 220)
    assert r.shape == (220, 300, 3)
    assert np.allclose(Kr[:2], Kc[:2] * 0.5)
    # pincushion distortion leaves black borders, which the valid box removes
    x0, y0, x1, y1 = valid_box(K, np.array([0.15, 0, 0, 0, 0]), 640, 480)
    und = undistort(np.full((480, 640, 3), 200, np.uint8), K, np.array([0.15, 0, 0, 0, 0]))
    assert und[0, 0].max() < 50 and und[y0:y1, x0:x1].min() > 150
    with pytest.raises(ValueError, match="box"):
        crop(img, K, (5, 5, 5, 9))
    with pytest.raises(ValueError, match="K"):
        resize(img, np.eye(2), 10, 10)


def test_skipped_photos_and_warnings(tmp_path):
    o = object_set()
    folder = tmp_path / "photos"
    link_photos(o["paths"][:6], str(folder))  # only a quarter of the walk: few frames, narrow coverage
    names = write_bad_photos(str(folder))
    data, report = capture_dataset(str(folder), calibrated_camera(), tag_size=TAG_SIZE, width=160, n_test=8)
    reasons = {s["file"]: s["reason"] for s in report["skipped"]}
    assert set(reasons) == set(names.values())
    assert "DICT_6X6_50" in reasons[names["other_dictionary"]]
    assert "tag 0 not detected" in reasons[names["no_tag"]]
    assert report["n_frames"] == 6 and data["c2ws_test"].shape == (8, 4, 4)
    w = " | ".join(report["warnings"])
    assert "too few frames" in w and "narrow coverage" in w
    for f in report["frames"]:
        assert f["reprojection_error_px"] < 0.5 and f["split"] in ("train", "val")
    assert report["coverage"]["azimuth_spread_deg"] < 120


def test_no_usable_photo_is_a_clear_error(tmp_path):
    write_bad_photos(str(tmp_path))
    with pytest.raises(ValueError, match="no usable photo among 3"):
        capture_dataset(str(tmp_path), calibrated_camera(), tag_size=TAG_SIZE)
    with pytest.raises(ValueError, match="tag_size"):
        capture_dataset(str(tmp_path), calibrated_camera(), tag_size=0)
    with pytest.raises(ValueError, match="no tag size .* --poses sfm"):  # only a tagless SfM capture does without
        capture_dataset(str(tmp_path), calibrated_camera(), tag_size=None)
    with pytest.raises(ValueError, match="width"):
        capture_dataset(str(tmp_path), calibrated_camera(), tag_size=TAG_SIZE, width=3)


def test_helpers():
    assert split_indices(1) == ([0], [])
    tr, va = split_indices(24, 0.1)
    assert len(va) == 2 and sorted(tr + va) == list(range(24))
    c = coverage(np.array([[1.0, 0, 0.1], [0.9, 0.1, 0.5]]))
    assert c["azimuth_spread_deg"] < 10 and c["elevation_max_deg"] > 25
    n, f = near_far(np.array([[0.0, 0.3, 0.3]]))
    assert 0 < n < f


def test_capture_command(tmp_path, capsys):
    from toolkit.calibration.commands import register

    o = object_set()
    cam_path = tmp_path / "camera.json"
    save_camera(cam_path, calibrated_camera())
    parser = argparse.ArgumentParser()
    register(parser.add_subparsers(dest="command"))
    out = tmp_path / "dataset.npz"
    args = parser.parse_args(["capture", o["folder"], "--camera", str(cam_path), "--tag-id", "0", "--tag-size",
                              str(TAG_SIZE), "--width", "120", "--n-test", "10", "--out", str(out), "--quiet"])
    assert args.func(args) == 0
    assert "24 frame(s) used of 24" in capsys.readouterr().out
    report = json.loads((tmp_path / "dataset.report.json").read_text())
    assert report["image_size"][0] == 120 and len(report["frames"]) == 24
    with np.load(out) as z:
        assert z["images_train"].shape[2] == 120
    args = parser.parse_args(["capture", o["folder"], "--camera", str(tmp_path / "missing.json"), "--tag-size",
                              "0.06", "--out", str(out)])
    with pytest.raises(ToolkitError, match="missing.json"):
        args.func(args)


def test_photos_at_another_resolution_use_scaled_K(tmp_path):
    """Object photos at half the calibration resolution (same aspect): K is scaled exactly, poses stay right."""
    import cv2
    import imageio.v3 as iio

    from toolkit.calibration.poses import rotation_error_deg

    o = object_set()
    folder = tmp_path / "half"
    folder.mkdir()
    idx = list(range(0, 24, 2))
    for i in idx:
        iio.imwrite(folder / f"p{i:02d}.png", cv2.resize(o["images"][i], (320, 240), interpolation=cv2.INTER_AREA))
    rotated = np.ascontiguousarray(np.rot90(cv2.resize(o["images"][1], (320, 240), interpolation=cv2.INTER_AREA)))
    iio.imwrite(folder / "zz_rotated.png", rotated)
    data, report = capture_dataset(str(folder), calibrated_camera(), tag_size=TAG_SIZE, width=160, n_test=4,
                                   min_frames=1)
    assert report["camera"]["photo_size"] == [320, 240]
    assert np.allclose(np.array(report["camera"]["K_photo"])[:2], np.array(calibrated_camera()["K"])[:2] / 2)
    assert [s["file"] for s in report["skipped"]] == ["zz_rotated.png"]
    assert "rotated" in report["skipped"][0]["reason"]
    c2w = np.array([f["c2w_opencv"] for f in report["frames"]])
    assert rotation_error_deg(c2w, o["c2w"][idx]).max() < 1.0


def test_capture_on_a_board_poses_from_every_tag(tmp_path, capsys):
    """`toolkit capture --board`: photos of a sheet of 20 tags, each posed from all the tags it shows."""
    from calibration_fixtures import calibration_set
    from toolkit.calibration.commands import register
    from toolkit.calibration.poses import rotation_error_deg

    s = calibration_set()
    cam_path = tmp_path / "camera.json"
    save_camera(cam_path, calibrated_camera())
    parser = argparse.ArgumentParser()
    register(parser.add_subparsers(dest="command"))
    out = tmp_path / "board.npz"
    args = parser.parse_args(["capture", s["folder"], "--camera", str(cam_path), "--board", s["board"], "--width", "80",
                              "--n-test", "4", "--out", str(out), "--quiet"])
    assert args.func(args) == 0
    assert "14 frame(s) used of 14" in capsys.readouterr().out
    report = json.loads((tmp_path / "board.report.json").read_text())
    assert min(f["tags_used"] for f in report["frames"]) >= 4
    assert "board's frame" in report["conventions"]["world"]
    c2w = np.array([f["c2w_opencv"] for f in report["frames"]])
    assert rotation_error_deg(c2w, s["c2w"]).max() < 0.2
    # without --board a tag size is needed
    args = parser.parse_args(["capture", s["folder"], "--camera", str(cam_path), "--out", str(out)])
    with pytest.raises(ToolkitError, match="--tag-size"):
        args.func(args)
