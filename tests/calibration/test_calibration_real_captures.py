"""Real phone captures, reproduced synthetically: a calibration whose distortion folds back inside
the frame, undistortion that never aborts, the size-scaled pose bar, the scene box, small photos.

The folding camera is the one ``toolkit calibrate`` fitted to capture_mouse's iPhone photos (1512 x
2016: fx 1511.4, fy 1508.5, cx 738.4, cy 988.9, dist (0.2233, -0.7951, -0.0053, -0.0038, 0)), used
at a quarter of its size; a second iPhone calibration (3024 x 4032, 2 cm tags) folds the same way.
"""

from __future__ import annotations

import functools
import os

import numpy as np
import pytest
import torch

from calibration_fixtures import TAG_SIZE, calibrated_camera, calibration_set, object_set
from toolkit.calibration import synthetic as S
from toolkit.calibration.calibrate import choose_model, compare_models
from toolkit.calibration.capture import capture_dataset, scene_box
from toolkit.calibration.poses import rotation_error_deg
from toolkit.calibration.undistort import distortion_validity, undistort, undistort_camera

IPHONE_K = np.array([[1511.4, 0, 738.4], [0, 1508.5, 988.9], [0, 0, 1]])
IPHONE_DIST = np.array([0.2233, -0.7951, -0.0053, -0.0038, 0.0])
IPHONE_SIZE = (1512, 2016)
IPHONE2_K = np.array([[3133.4, 0, 1521.1], [0, 3128.2, 1966.8], [0, 0, 1]])
IPHONE2_DIST = np.array([0.2145, -0.8447, -0.00197, 0.00095, 0.0])
IPHONE2_SIZE = (3024, 4032)
#: cv2.getOptimalNewCameraMatrix(alpha=1) on IPHONE2 (its iterative undistortion of the border
#: diverges past the fold): the "valid" ROI it reports, (x, y, w, h)
IPHONE2_CV_ROI = (495, 559, 2189, 2750)


def _quarter(K):
    Kq = np.array(K, dtype=np.float64)
    Kq[:2] /= 4  # exact in the +0.5 convention
    return Kq


def _fold_radius(k1, k2):
    """Closed form: where d/dr [r (1 + k1 r^2 + k2 r^4)] = 1 + 3 k1 r^2 + 5 k2 r^4 = 0 (k2 < 0)."""
    r2 = (-3 * k1 - np.sqrt(9 * k1 ** 2 - 20 * k2)) / (10 * k2)
    return float(np.sqrt(r2))


def test_folding_distortion_is_found_where_the_closed_form_puts_it():
    for K, d, (W, H) in ((IPHONE_K, IPHONE_DIST, IPHONE_SIZE), (IPHONE2_K, IPHONE2_DIST, IPHONE2_SIZE)):
        radial = d.copy()
        radial[2:4] = 0
        v = distortion_validity(K, radial, W, H)
        assert v["valid_radius"] == pytest.approx(_fold_radius(d[0], d[1]), rel=0.005)
        v = distortion_validity(K, d, W, H)  # with the tangential terms: still folds, about as far out
        assert not v["covers_frame"] and v["folds"]
        assert abs(v["valid_radius"] / _fold_radius(d[0], d[1]) - 1) < 0.03
        assert v["valid_radius_px"] < 0.8 * v["frame_radius_px"]
    # a mild model holds over the whole frame; so does the synthetic set's barrel lens
    assert distortion_validity(IPHONE_K, np.array([0.11, 0, -0.004, -0.004, 0]), *IPHONE_SIZE)["covers_frame"]
    assert distortion_validity(S.DEFAULT_K, S.DEFAULT_DIST, 640, 480)["covers_frame"]


def test_undistortion_of_a_folding_model_keeps_only_valid_pixels():
    """OpenCV's iterative border undistortion fails on the folding model (its ROI keeps half of the
    photo); the forward map gives a full frame of valid pixels at alpha 0 and keeps more of the photo
    (a wider view) as alpha grows."""
    x, y, w, h = IPHONE2_CV_ROI
    assert w * h / (IPHONE2_SIZE[0] * IPHONE2_SIZE[1]) < 0.5
    K = IPHONE2_K.copy()
    K[:2] /= 8
    W, H = IPHONE2_SIZE[0] // 8, IPHONE2_SIZE[1] // 8
    white = np.full((H, W, 3), 255, np.uint8)
    fx = []
    for alpha in (0.0, 0.5, 1.0):
        cam = undistort_camera(K, IPHONE2_DIST, W, H, alpha=alpha)
        out = undistort(white, K, IPHONE2_DIST, camera=cam)
        if alpha == 0.0:
            assert cam["valid_fraction"] == 1.0 and out.min() >= 250  # not one black (or blended) pixel
        else:
            assert 0.5 < cam["valid_fraction"] < 1.0 and (out[~cam["valid"]] == 0).all()
        # every valid output pixel's source lies in the photo and inside the model's one-to-one area
        src = cam["map"][cam["valid"]]
        assert (src >= 0).all() and (src[:, 0] <= W).all() and (src[:, 1] <= H).all()
        fx.append(cam["K"][0, 0])
    assert fx[0] > fx[1] > fx[2]  # alpha 1 zooms out to keep every modelled photo pixel


@functools.lru_cache(maxsize=None)
def _folding_calibration_set():
    torch.set_num_threads(1)
    s = S.make_calibration_set(14, width=IPHONE_SIZE[0] // 4, height=IPHONE_SIZE[1] // 4, K=_quarter(IPHONE_K),
                               dist=IPHONE_DIST, seed=0)
    import tempfile

    folder = os.path.join(tempfile.gettempdir(), f"toolkit_calib_tests_{os.getpid()}", "fold_calib")
    s["paths"] = S.write_images(folder, s["images"])
    s["folder"] = folder
    return s


def test_folding_calibration_gets_a_warning_and_a_refit_chosen_by_held_out_error():
    """The iPhone's folding model as the true lens, photographed (like the real set) only near the
    image centre: the default k1k2 fit recovers it, folds, is warned about and replaced by the best
    model that is one-to-one over the frame; camera.json records the valid radius."""
    from toolkit.calibration import calibrate_photos

    s = _folding_calibration_set()
    cam = calibrate_photos(s["folder"], tag_size=0.04)
    assert len(cam["photos"]) == 14
    assert any("folds back inside the frame" in w for w in cam["warnings"])
    sel = cam["model_selection"]
    cands = {c["model"]: c for c in sel["candidates"]}
    assert set(cands) == {"k1", "k1k2", "rational"}
    # the folding fit is the truth (k1, k2 within 10 %) and the best on held-out photos ...
    assert cands["k1k2"]["dist"][0] == pytest.approx(IPHONE_DIST[0], rel=0.1)
    assert cands["k1k2"]["dist"][1] == pytest.approx(IPHONE_DIST[1], rel=0.1)
    assert not cands["k1k2"]["covers_frame"]
    # ... but it folds; the chosen model holds over the whole frame and is the best of those that do
    assert sel["chosen"] == cam["distortion_model"]
    chosen = cands[sel["chosen"]]
    assert chosen["covers_frame"] and cam["covers_frame"]
    ok = [c["held_out_px"] for c in cands.values() if c["covers_frame"]]
    assert chosen["held_out_px"] == min(ok)
    assert chosen["held_out_px"] < 0.5 and "fold" in sel["reason"]
    K, K_gt = np.array(cam["K"]), _quarter(IPHONE_K)
    assert abs(K[0, 0] / K_gt[0, 0] - 1) < 0.01 and abs(K[1, 1] / K_gt[1, 1] - 1) < 0.01
    assert cam["valid_radius_px"] > cam["frame_radius_px"]
    # explicitly asking for k1k2 keeps it, with the warning and its (short) valid radius
    cam2 = calibrate_photos(s["folder"], tag_size=0.04, model="k1k2")
    assert cam2["distortion_model"] == "k1k2" and "model_selection" not in cam2 and not cam2["covers_frame"]
    assert cam2["valid_radius_px"] < 0.8 * cam2["frame_radius_px"]


def test_model_comparison_sees_overfitting():
    """Held-out error is what training RMS is not: on detections (0.1 px noise) of the synthetic
    k1 = -0.12, k2 = 0.05 lens, the 8-term rational model has the lowest training RMS but fits the
    noise (held-out 30 % worse than its training RMS); it is not chosen."""
    from toolkit.calibration.board import grid_board
    from toolkit.calibration.detection import TagDetection

    rng = np.random.default_rng(0)
    board = grid_board(5, 4, 0.04, 0.012)
    dets = [[TagDetection(t, S.project_points(c, S.DEFAULT_K, S.DEFAULT_DIST, p) + rng.normal(0, 0.1, (4, 2)))
             for t, c in board.items()] for p in S.random_poses(12, seed=3)]
    cands = compare_models(dets, (640, 480), board=board)
    by = {c["model"]: c for c in cands}
    assert all(c["covers_frame"] for c in cands)
    assert by["rational"]["rms_px"] <= min(by["k1"]["rms_px"], by["k1k2"]["rms_px"])
    assert by["rational"]["held_out_px"] > 1.3 * by["rational"]["rms_px"]
    assert by["k1k2"]["held_out_px"] < 0.15 and by["k1k2"]["held_out_px"] < 1.05 * by["k1k2"]["rms_px"]
    pick, why = choose_model(cands)
    assert pick["model"] in ("k1", "k1k2") and pick["held_out_px"] <= 1.02 * by["k1k2"]["held_out_px"]


def test_capture_with_a_folding_camera_never_aborts_and_has_no_black_pixel(tmp_path):
    """Object photos through the folding lens (its pixels past the fold see nothing): the capture
    used to stop with 'the distortion leaves no valid area'; now it packages every frame with
    right poses and an undistorted view whose every pixel has a source."""
    torch.set_num_threads(1)
    K, dist = _quarter(IPHONE_K), IPHONE_DIST
    W, H = IPHONE_SIZE[0] // 4, IPHONE_SIZE[1] // 4
    o = S.make_object_capture(8, width=W, height=H, K=K, dist=dist, seed=0)
    S.write_images(str(tmp_path), o["images"])
    data, report = capture_dataset(str(tmp_path), {"K": K, "dist": dist, "image_size": (W, H)}, tag_size=0.06,
                                   width=120, min_frames=1, n_test=4)
    assert report["n_frames"] == 8 and report["skipped"] == []
    u = report["undistortion"]
    assert u["undistorted"] and u["alpha"] == 0.0 and u["valid_fraction"] == 1.0 and not u["model_covers_frame"]
    assert any("folds" in w for w in report["warnings"])
    c2w = np.array([f["c2w_opencv"] for f in report["frames"]])
    assert rotation_error_deg(c2w, o["c2w"]).max() < 1.0
    # the same undistorted view of a white photo: no black pixel
    Ww, Hw = u["work_size"]
    Kw = K.copy()
    Kw[0] *= Ww / W
    Kw[1] *= Hw / H
    cam = undistort_camera(Kw, dist, Ww, Hw, alpha=0.0)
    assert np.allclose(cam["K"], u["K_work"], atol=1e-3)
    assert undistort(np.full((Hw, Ww, 3), 255, np.uint8), Kw, dist, camera=cam).min() >= 250
    # --alpha 1 keeps more of the view (black corners), --no-undistort keeps the photos' K
    _, rep1 = capture_dataset(str(tmp_path), {"K": K, "dist": dist, "image_size": (W, H)}, tag_size=0.06,
                              width=120, min_frames=1, n_test=4, alpha=1.0)
    assert rep1["undistortion"]["valid_fraction"] < 1.0 and rep1["K"][0][0] < report["K"][0][0]
    d2, rep2 = capture_dataset(str(tmp_path), {"K": K, "dist": dist, "image_size": (W, H)}, tag_size=0.06,
                               width=120, min_frames=1, n_test=4, undistort_images=False)
    assert not rep2["undistortion"]["undistorted"]
    assert np.allclose(rep2["K"], K * np.array([[120 / W], [120 / W], [1]]), atol=0.05)


def test_pose_bar_scales_with_the_tag_size_in_pixels():
    """Four corners leave a square-tag pose two degrees of freedom of residual, so its error grows
    with the tag's size in pixels: a tag bent by 1 % of its side stays under the default bar
    (1.5 % of the side) at full and at quarter resolution, while a corner misdetected by a quarter
    of the side exceeds it at both; the errors in pixels scale with the image, so no fixed pixel bar
    can do both at every size."""
    from toolkit.calibration.board import tag_object_points
    from toolkit.calibration.poses import solve_tag_pose

    o = object_set()
    c2w = o["c2w"][3].copy()
    c2w[:3, 3] *= 0.35  # closer: a big tag, as in capture_mouse (about 600 px at 1512 x 2016)
    ratios = []
    for scale in (1.0, 0.25):
        K = o["K"].copy()
        K[:2] *= scale
        uv = S.project_points(tag_object_points(TAG_SIZE), K, np.zeros(5), c2w)
        side = float(np.mean(np.linalg.norm(uv - np.roll(uv, -1, 0), axis=1)))
        bent = uv + np.array([[1, 0], [1, 0], [1, 0], [0, 0]]) * 0.01 * side
        wrong = uv + np.array([[1, 1], [0, 0], [0, 0], [0, 0]]) * 0.25 * side
        e_bent = solve_tag_pose(bent, K, np.zeros(5), TAG_SIZE).error_px
        e_wrong = solve_tag_pose(wrong, K, np.zeros(5), TAG_SIZE).error_px
        bar = max(2.0 * min(1.0, 640 * scale / 1000), 0.015 * side)
        assert e_bent < bar < e_wrong, (scale, side, e_bent, e_wrong)
        ratios.append((e_bent / side, e_wrong / side))
    assert np.allclose(ratios[0], ratios[1], rtol=0.02)


def _contains(box, centre, radius):
    box = np.asarray(box)
    return bool(((np.asarray(centre) - radius) >= box[:3]).all() and ((np.asarray(centre) + radius) <= box[3:]).all())


def test_scene_box_contains_the_object_in_metres_and_in_lego_units(tmp_path):
    o = object_set()
    spheres = o["scene"].spheres
    data, report = capture_dataset(o["paths"], calibrated_camera(), tag_size=TAG_SIZE, width=80, n_test=2)
    box = np.asarray(data["aabb"], dtype=np.float64)
    assert box.shape == (6,) and report["scene_box"]["aabb"] == pytest.approx(box.tolist(), abs=1e-6)
    for sp in spheres:  # the object, whole
        assert _contains(box, sp.center, sp.radius)
    assert box[2] <= 0 and box[2] > -0.02  # from just under the table up
    d = np.linalg.norm(o["c2w"][:, :3, 3], axis=1)
    assert (box[3:] - box[:3]).max() < 1.5 * d.min()  # a box around the object, not the whole room
    # near/far bracket the box from every camera
    c = np.array([f["c2w_opencv"] for f in report["frames"]])[:, :3, 3]
    corners = np.array([[x, y, z] for x in box[[0, 3]] for y in box[[1, 4]] for z in box[[2, 5]]])
    assert float(data["far"]) >= np.linalg.norm(c[:, None] - corners[None], axis=-1).max() - 1e-4
    assert 0 < float(data["near"]) < np.linalg.norm(c - box[:3].clip(None, box[3:]), axis=1).min()
    # the same cameras in Lego-like units (x 12: cameras about 4-5.5 units away): the box scales along
    c2w = np.array([f["c2w_opencv"] for f in report["frames"]])
    K, (W, H) = np.array(report["K"]), report["image_size"]
    b1 = np.array(scene_box(c2w, K, W, H)["aabb"])
    big = c2w.copy()
    big[:, :3, 3] *= 12
    b12 = np.array(scene_box(big, K, W, H)["aabb"])
    assert np.allclose(b12, 12 * b1, atol=12 * 0.03)
    for sp in spheres:
        assert _contains(b12, 12 * np.asarray(sp.center), 12 * sp.radius)


def test_scene_box_of_the_lego_cameras(lego_npz):
    """The Lego file's cameras (radius about 4, looking at the origin): the box holds the origin and
    the model (about 1.3 units across) and stays inside the camera sphere."""
    c2w = np.concatenate([lego_npz["c2ws_train"], lego_npz["c2ws_val"]]).astype(np.float64)
    f = float(lego_npz["focal"])
    H, W = lego_npz["images_train"].shape[1:3]
    K = np.array([[f, 0, W / 2], [0, f, H / 2], [0, 0, 1]])
    b = scene_box(c2w, K, W, H, ground_z=None)
    box = np.array(b["aabb"])
    assert _contains(box, (0, 0, 0), 0.6)
    r = np.linalg.norm(c2w[:, :3, 3], axis=1).min()
    assert (np.abs(box) < r).all() and np.linalg.norm(b["center_of_view"]) < 0.3


def test_small_photos_calibrate_and_capture(tmp_path):
    """The synthetic sets at half size (320 x 240): calibration gives K / 2, the capture poses every
    frame, and the thresholds scale (reprojection floor 2 px x 0.32)."""
    import cv2
    import imageio.v3 as iio

    from toolkit.calibration import calibrate_photos
    from toolkit.calibration.board import load_board

    s = calibration_set()
    cal = tmp_path / "cal"
    cal.mkdir()
    for i, im in enumerate(s["images"]):
        iio.imwrite(cal / f"c{i:02d}.png", cv2.resize(im, (320, 240), interpolation=cv2.INTER_AREA))
    cam = calibrate_photos(str(cal), board=load_board(s["board"]))
    K = np.array(cam["K"])
    assert cam["image_size"] == [320, 240] and len(cam["photos"]) == 14
    assert abs(K[0, 0] / (s["K"][0, 0] / 2) - 1) < 0.01 and abs(K[0, 2] - s["K"][0, 2] / 2) < 1.0
    assert cam["rms_px"] < 0.3 and cam["covers_frame"]
    o = object_set()
    obj = tmp_path / "obj"
    obj.mkdir()
    for i, im in enumerate(o["images"]):
        iio.imwrite(obj / f"o{i:02d}.png", cv2.resize(im, (320, 240), interpolation=cv2.INTER_AREA))
    data, report = capture_dataset(str(obj), cam, tag_size=TAG_SIZE, width=80, n_test=2)
    assert report["n_frames"] == 24 and report["max_error_rule"]["floor_px"] == pytest.approx(max(0.25, 2 * cam["rms_px"]), abs=1e-3)
    c2w = np.array([f["c2w_opencv"] for f in report["frames"]])
    assert rotation_error_deg(c2w, o["c2w"]).max() < 1.5


def test_capture_command_options(tmp_path, capsys):
    """--alpha outside [0, 1] is one clear error; --alpha / --no-undistort reach the report; the
    command prints the scene box."""
    import argparse

    from toolkit.calibration.camera_io import save_camera
    from toolkit.calibration.commands import register
    o = object_set()
    cam = tmp_path / "camera.json"
    save_camera(cam, calibrated_camera())
    parser = argparse.ArgumentParser()
    register(parser.add_subparsers(dest="command"))
    base = ["capture", *o["paths"][:6], "--camera", str(cam), "--tag-size", str(TAG_SIZE), "--width", "64",
            "--n-test", "2", "--quiet"]
    from toolkit.cli import main

    assert main(base + ["--out", str(tmp_path / "a.npz"), "--alpha", "2"]) == 2
    assert capsys.readouterr().err.strip().splitlines() == ["error: argument --alpha: must be a number in [0, 1], got 2"]
    assert not (tmp_path / "a.npz").exists()
    for extra, name in ((["--alpha", "1"], "b"), (["--no-undistort"], "c")):
        args = parser.parse_args(base + ["--out", str(tmp_path / f"{name}.npz")] + extra)
        assert args.func(args) == 0
    assert "scene box [" in capsys.readouterr().out
    import json

    rb = json.loads((tmp_path / "b.report.json").read_text())["undistortion"]
    rc = json.loads((tmp_path / "c.report.json").read_text())["undistortion"]
    assert rb["alpha"] == 1.0 and rb["valid_fraction"] < 1.0 and rc["undistorted"] is False
