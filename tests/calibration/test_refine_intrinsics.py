"""``toolkit capture --refine-intrinsics`` (one bundle adjustment over the calibration photos and the
object photos' tags) and the tag-pose bar derived from the capture's own corner noise.

Synthetic cases use projected corners with Gaussian noise (no rendering): ground truth known. The
capture_mouse case (skipped when the data is absent) runs the command on half-size copies of every
third photo.
"""

from __future__ import annotations

import json
import os

import cv2
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from conftest import data_dir
from toolkit.calibration.board import grid_board, tag_object_points
from toolkit.calibration.calibrate import calibrate_camera
from toolkit.calibration.capture_poses import DetectedPhotos, pose_frames
from toolkit.calibration.capture_settings import PhotoCamera, TagSettings
from toolkit.calibration.detection import TagDetection
from toolkit.calibration.refine_intrinsics import CalibrationViews, refine_intrinsics
from toolkit.calibration.synthetic import DEFAULT_K, project_points, random_poses
from toolkit.cameras import K_to_opencv

W, H = 640, 480
TRUE_DIST = np.array([-0.12, 0.0, 0.0008, -0.0005, 0.0])


def _central(uv) -> bool:
    return bool((np.abs(uv[:, 0] - W / 2) < 0.3 * W).all() and (np.abs(uv[:, 1] - H / 2) < 0.3 * H).all())


def _inside(uv) -> bool:
    return bool((uv > 5).all() and (uv[:, 0] < W - 5).all() and (uv[:, 1] < H - 5).all())


def _synthetic_views(seed: int, noise: float = 0.15):
    """A calibration set whose small sheet stays in the middle 60 % of the frame, and object photos
    whose 6 cm tag lies outside it (towards the frame's edges and corners)."""
    rng = np.random.default_rng(seed)
    board = grid_board(3, 3, 0.02, 0.006)
    pts = np.concatenate([board[t] for t in sorted(board)])
    cal_obj, cal_img = [], []
    for c in random_poses(40, distance=(0.3, 0.45), elevation_deg=(30, 70), target_jitter=0.01, seed=1 + seed):
        uv = project_points(pts, DEFAULT_K, TRUE_DIST, c)
        if _central(uv):
            cal_obj.append(pts)
            cal_img.append(uv + rng.normal(0, noise, uv.shape))
    tag = tag_object_points(0.06)
    obj_obj, obj_img = [], []
    for c in random_poses(80, distance=(0.25, 0.4), elevation_deg=(35, 65), target_jitter=0.0, seed=2 + seed):
        off = rng.uniform(-1, 1, 2)
        c = c.copy()
        c[:3, :3] = c[:3, :3] @ Rotation.from_euler("xy", [0.35 * off[1], -0.45 * off[0]]).as_matrix()
        uv = project_points(tag, DEFAULT_K, TRUE_DIST, c)
        if _inside(uv) and not _central(uv):
            obj_obj.append(tag)
            obj_img.append(uv + rng.normal(0, noise, uv.shape))
    return board, CalibrationViews(cal_obj, cal_img, ["c"] * len(cal_obj)), CalibrationViews(obj_obj, obj_img, ["o"] * len(obj_obj))


def _edge_error_px(K, dist) -> float:
    """The largest distance, over points by the frame's edges and corners, between where the true
    camera sees a ray and where ``(K, dist)`` puts it."""
    px = np.array([[5.0, 5], [W - 5, 5], [5, H - 5], [W - 5, H - 5], [W / 2, 5], [5, H / 2]])
    n = cv2.undistortPoints(px.reshape(-1, 1, 2) - 0.5, K_to_opencv(DEFAULT_K), TRUE_DIST).reshape(-1, 2)
    return float(np.abs(project_points(np.c_[n, np.ones(len(n))], K, dist, np.eye(4)) - px).max())


def test_refinement_moves_the_camera_toward_the_truth_where_the_calibration_never_reached():
    """The sheet never leaves the frame's middle: its k1 calibration extrapolates the distortion to
    the edges wrongly. Adding the object photos' tags (which reach the edges) moves k1, fx and cy
    toward the truth and halves the error at the frame's edges, with the std of fx under 1 %."""
    board, cal, obj = _synthetic_views(seed=2)
    assert len(cal.obj) >= 20 and len(obj.obj) >= 30
    dets = [[TagDetection(t, im[4 * k:4 * k + 4]) for k, t in enumerate(sorted(board))] for im in cal.img]
    first = calibrate_camera(dets, (W, H), board=board, model="k1")
    camera = {"K": first.K, "dist": first.dist, "image_size": (W, H), "distortion_model": "k1"}
    refined = refine_intrinsics(camera, cal, obj)
    assert refined.n_object_views == len(obj.obj) and refined.n_calibration_views == len(cal.obj)
    assert abs(refined.dist[0] - TRUE_DIST[0]) < 0.5 * abs(first.dist[0] - TRUE_DIST[0])
    assert abs(refined.K[0, 0] - DEFAULT_K[0, 0]) < abs(first.K[0, 0] - DEFAULT_K[0, 0])
    assert abs(refined.K[1, 2] - DEFAULT_K[1, 2]) < abs(first.K[1, 2] - DEFAULT_K[1, 2])
    assert _edge_error_px(refined.K, refined.dist) < 0.5 * _edge_error_px(first.K, first.dist)
    assert refined.K_std["fx"] < 0.01 * refined.K[0, 0]
    # the calibration views fit as well as before: the object views did not bend the model
    assert refined.rms_calibration_px < 1.05 * first.rms


def test_a_seed_that_folds_inside_the_frame_is_refused_in_one_line():
    """A k1k2 calibration of the middle folds before the edges: the joint fit runs away, and says so."""
    board, cal, obj = _synthetic_views(seed=0, noise=0.3)
    dets = [[TagDetection(t, im[4 * k:4 * k + 4]) for k, t in enumerate(sorted(board))] for im in cal.img]
    first = calibrate_camera(dets, (W, H), board=board, model="k1k2")
    camera = {"K": first.K, "dist": first.dist, "image_size": (W, H), "distortion_model": "k1k2"}
    with pytest.raises(ValueError, match=r"^refine-intrinsics: the joint fit .* did not converge") as exc:
        refine_intrinsics(camera, cal, obj)
    assert "\n" not in str(exc.value)


def _noisy_capture(sigma: float, planted=(3, 11, 19), n: int = 30) -> DetectedPhotos:
    """Tag corners of ``n`` photos with corner noise ``sigma`` px; in the ``planted`` photos one
    corner is misdetected by 12 px in x and y (a wrong pose). The camera records the RMS its
    calibration at that noise measures (``sigma x sqrt(2)``)."""
    rng = np.random.default_rng(0)
    tag = tag_object_points(0.06)
    records = []
    for i, c in enumerate(random_poses(n, distance=(0.36, 0.46), elevation_deg=(35, 65), target=(0.06, 0, 0.03),
                                       seed=100)):
        uv = project_points(tag, DEFAULT_K, TRUE_DIST, c) + rng.normal(0, sigma, (4, 2))
        if i in planted:
            uv[0] += (12.0, -12.0)
        records.append({"file": f"f{i:02d}.png", "detections": [TagDetection(0, uv)], "sharpness": 1.0, "size": (W, H)})
    cam = PhotoCamera(DEFAULT_K, TRUE_DIST, (W, H), rms_px=sigma * np.sqrt(2))
    return DetectedPhotos([r["file"] for r in records], records, [], (W, H), cam, 0.0)


@pytest.mark.parametrize("sigma", [0.2, 1.0])
def test_the_derived_bar_keeps_every_clean_frame_and_rejects_the_planted_ones(sigma):
    posed = pose_frames(_noisy_capture(sigma), TagSettings(tag_size=0.06))
    assert sorted(s["file"] for s in posed.skipped) == ["f03.png", "f11.png", "f19.png"]
    assert all("reprojection error of the tag" in s["reason"] for s in posed.skipped)
    assert len(posed.frames) == 27
    assert posed.floor_px == pytest.approx(max(0.25, 2.0 * sigma * np.sqrt(2)))  # the floor follows the camera's noise
    assert posed.rule["fraction_from"].startswith("median + 5")


def test_the_fixed_bar_of_before_drops_a_clean_frame_of_the_noisier_camera():
    """The same noisy capture under the old fixed rule (``--max-error 2 --max-error-frac 0.015``)
    loses a clean frame: the bar did not follow the noise."""
    fixed = TagSettings(tag_size=0.06, max_error_px=2.0, max_error_frac=0.015)
    skipped = {s["file"] for s in pose_frames(_noisy_capture(1.0), fixed).skipped}
    assert {"f03.png", "f11.png", "f19.png"} < skipped
    assert pose_frames(_noisy_capture(1.0), fixed).rule["floor_from"] == "--max-error"


ROOT = data_dir() / "capture_mouse"


def _half_size_copy(src, dst, step: int = 3) -> None:
    from toolkit.calibration import list_images, read_image

    dst.mkdir()
    for p in list_images(str(src))[::step]:
        im = read_image(p)  # upright (EXIF orientation)
        im = cv2.resize(im, (im.shape[1] // 2, im.shape[0] // 2), interpolation=cv2.INTER_AREA)
        cv2.imwrite(str(dst / os.path.basename(p)), cv2.cvtColor(im, cv2.COLOR_RGB2BGR), [cv2.IMWRITE_JPEG_QUALITY, 95])


@pytest.mark.slow
def test_capture_mouse_refine_intrinsics_writes_the_refined_camera(tmp_path, capsys):
    """On capture_mouse (half size, every third photo): the command runs, writes
    camera_refined.json beside the dataset and the refinement into the report; the object tags'
    RMS falls; the focal, at full size, stays within 7 % of the EXIF-consistent 1515 px (the
    joint fit lands about 4 to 5 % above it, the calibration about 1 % above)."""
    if not (ROOT / "calibration").is_dir() or not (ROOT / "object").is_dir():
        pytest.skip(f"real data {ROOT} not found (set TOOLKIT_DATA to the folder holding capture_mouse/)")
    from toolkit.calibration import calibrate_photos, load_camera, save_camera
    from toolkit.cli import main

    _half_size_copy(ROOT / "calibration", tmp_path / "cal")
    _half_size_copy(ROOT / "object", tmp_path / "obj")
    save_camera(tmp_path / "camera.json", calibrate_photos(str(tmp_path / "cal"), tag_size=0.06))
    out = tmp_path / "out"
    out.mkdir()
    rc = main(["capture", str(tmp_path / "obj"), "--camera", str(tmp_path / "camera.json"), "--tag-size", "0.1",
               "--width", "64", "--n-test", "2", "--out", str(out / "d.npz"), "--quiet", "--refine-intrinsics",
               "--calibration-photos", str(tmp_path / "cal")])
    assert rc == 0 and "intrinsics refined: fx" in capsys.readouterr().out
    assert sorted(os.listdir(out)) == ["camera_refined.json", "d.npz", "d.report.json"]
    cam = load_camera(out / "camera_refined.json")
    entry = json.load(open(out / "d.report.json"))["refined_intrinsics"]
    assert np.allclose(cam["K"], entry["K"], atol=1e-3) and entry["object_views"] >= 10
    assert entry["object_tag_rms_after_px"] < entry["object_tag_rms_before_px"]
    fx_full = cam["K"][0][0] * 1512 / cam["image_size"][0]
    assert abs(fx_full / 1515.0 - 1) < 0.07
    assert cam["K_std"]["fx"] < 0.02 * cam["K"][0][0]
