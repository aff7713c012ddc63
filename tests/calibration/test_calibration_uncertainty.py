"""Calibration that knows its uncertainty: the standard deviations OpenCV reports are written to
camera.json and agree with the scatter of repeated fits; photos that cannot pin the focal length
(too few, face-on, the real capture_mouse's first 10) get a warning naming the figure, the whole
folder does not; the same photo given twice is used once. Then the one-line errors of the
camera.json fields this adds, as rows of the hostile-input table's kind."""

from __future__ import annotations

import json
import os
import shutil

import numpy as np
import pytest

from toolkit.calibration.board import grid_board
from toolkit.calibration.calibrate import calibrate_camera, calibrate_records
from toolkit.calibration.camera_io import load_camera, save_camera
from toolkit.calibration.detection import TagDetection
from toolkit.calibration.photos import detect_in_photos, list_images
from toolkit.calibration.synthetic import project_points, random_poses
from toolkit.calibration.uncertainty import MAX_FOCAL_STD, MIN_TILT_DEG, intrinsics_std

from calibration_fixtures import calibration_set
from conftest import data_dir
from hostile_fixtures import assert_refused, run_cli

K_TRUE = np.array([[560.0, 0, 327.3], [0, 556.0, 236.8], [0, 0, 1]])
SIZE = (640, 480)
BOARD = grid_board(5, 4, 0.04, 0.012)
FOCAL_WORDS = "the photos cannot pin the focal length"


def _records(poses, noise_px, seed, dist=np.zeros(5)):
    """detect_in_photos-like records of the board seen from ``poses``, corners with Gaussian noise."""
    rng = np.random.default_rng(seed)
    return [{"file": f"v{i}.png", "size": SIZE, "sharpness": 1.0,
             "detections": [TagDetection(t, project_points(c, K_TRUE, dist, p) + rng.normal(0, noise_px, (4, 2)))
                            for t, c in BOARD.items()]} for i, p in enumerate(poses)]


def _tilted(n, seed=1):
    return random_poses(n, distance=(0.38, 0.55), elevation_deg=(40.0, 72.0), roll_deg=25, seed=seed)


def _focal_warnings(cam):
    return [w for w in cam["warnings"] if FOCAL_WORDS in w]


# ------------------------------------------------------------------------------------- synthetic ground truth
def test_reported_std_matches_the_scatter_of_repeated_fits():
    """Forty fits of the same views under fresh corner noise: the spread of their fx is what each
    fit's std says (within the sampling error of forty draws and OpenCV's linearisation)."""
    poses = _tilted(8)
    fx, reported = [], []
    for k in range(40):
        res = calibrate_camera([r["detections"] for r in _records(poses, 0.3, seed=k)], SIZE, board=BOARD)
        fx.append(res.K[0, 0])
        reported.append(intrinsics_std(res.std_intrinsics, len(res.dist))["K_std"]["fx"])
    spread, typical = float(np.std(fx, ddof=1)), float(np.median(reported))
    assert 0.6 < spread / typical < 1.7, (spread, typical)
    assert abs(np.mean(fx) - K_TRUE[0, 0]) < 3 * spread / np.sqrt(len(fx))  # unbiased: the truth is where the fits scatter


def test_well_posed_set_has_small_std_keys_written_and_no_warning(tmp_path):
    cam = calibrate_records(_records(_tilted(10), 0.3, seed=0), [], 10, board=BOARD, model="k1k2")
    assert set(cam["K_std"]) == {"fx", "fy", "cx", "cy"} and len(cam["dist_std"]) == len(cam["dist"]) == 5
    assert cam["dist_std"][4] == 0.0  # k3 is held at 0, so it has no spread
    assert all(v > 0 for v in cam["K_std"].values()) and all(v > 0 for v in cam["dist_std"][:4])
    assert cam["focal_rel_std"] < MAX_FOCAL_STD / 2
    for i, name in enumerate(("fx", "fy")):
        assert abs(cam["K"][i][i] - K_TRUE[i, i]) < 4 * cam["K_std"][name]
    assert abs(cam["K"][0][2] - K_TRUE[0, 2]) < 4 * cam["K_std"]["cx"]
    assert cam["warnings"] == [], cam["warnings"]
    save_camera(tmp_path / "camera.json", cam)
    back = load_camera(tmp_path / "camera.json")
    assert back["K_std"] == cam["K_std"] and back["dist_std"].tolist() == cam["dist_std"]


@pytest.mark.parametrize("poses, words", [
    pytest.param(random_poses(3, distance=(0.3, 0.6), elevation_deg=(80.0, 86.0), seed=1), [FOCAL_WORDS, "±", " %)"],
                 id="three-nearly-face-on"),
    pytest.param(random_poses(8, distance=(0.3, 0.6), elevation_deg=(86.0, 89.0), seed=1),
                 ["nearly face-on", "degrees of tilt", FOCAL_WORDS], id="eight-face-on"),
])
def test_degenerate_sets_get_the_warning(poses, words):
    cam = calibrate_records(_records(poses, 0.3, seed=0), [], len(poses), board=BOARD, model="k1k2")
    assert any(all(w in line for w in words) for line in cam["warnings"]), cam["warnings"]


def test_face_on_views_fool_the_std_but_not_the_tilt_check():
    """Exactly degenerate views: OpenCV's std of fx is tiny (its SVD inverse gives the unconstrained
    direction no variance), so the tilt check is what warns."""
    cam = calibrate_records(_records(random_poses(8, distance=(0.3, 0.6), elevation_deg=(86.0, 89.0), seed=1), 0.3, 0),
                            [], 8, board=BOARD, model="k1k2")
    assert cam["focal_rel_std"] < MAX_FOCAL_STD and cam["max_tilt_deg"] < MIN_TILT_DEG
    assert any("nearly face-on" in w for w in cam["warnings"])


# ------------------------------------------------------------------------------------- duplicates
def test_the_same_photo_twice_is_used_once(tmp_path, capsys):
    s = calibration_set()
    photos = s["paths"][:6]
    copy = tmp_path / "copy_of_first.png"
    shutil.copy(photos[0], copy)
    board = s["board"]
    rc, out, err = run_cli(["calibrate", *photos, photos[2], copy, "--board", board, "--out", tmp_path / "c.json",
                            "--quiet"], capsys)
    assert rc == 0, err
    cam = json.loads((tmp_path / "c.json").read_text())
    assert [p["file"] for p in cam["photos"]] == [os.path.basename(p) for p in photos]
    assert {(d["file"], d["same_as"]) for d in cam["duplicates"]} == {(photos[2], photos[2]), (str(copy), photos[0])}
    warned = [line for line in out.splitlines() if "warning:" in line and "used once" in line]
    assert len(warned) == 2 and any("copy_of_first.png" in w and os.path.basename(photos[0]) in w for w in warned)
    assert run_cli(["calibrate", *photos, "--board", board, "--out", tmp_path / "alone.json", "--quiet"], capsys)[0] == 0
    assert json.loads((tmp_path / "alone.json").read_text())["K"] == cam["K"]  # the same fit as without the duplicates


def test_printed_summary_names_the_standard_deviations(tmp_path, capsys):
    s = calibration_set()
    rc, out, _ = run_cli(["calibrate", *s["paths"][:6], "--board", s["board"], "--out", tmp_path / "c.json", "--quiet"],
                         capsys)
    cam = json.loads((tmp_path / "c.json").read_text())
    assert rc == 0 and f"fx ±{cam['K_std']['fx']:.2f}" in out and "standard deviations" in out


# ------------------------------------------------------------------------------------- real photos
@pytest.fixture(scope="module")
def mouse_records():
    """capture_mouse's calibration photos, detected once (skips when absent)."""
    folder = data_dir() / "capture_mouse" / "calibration"
    if not folder.is_dir():
        pytest.skip(f"real data {folder} not found (set TOOLKIT_DATA to the folder holding capture_mouse/)")
    records, skipped = detect_in_photos(list_images(str(folder)))
    assert skipped == []
    return records


def test_real_first_ten_photos_are_flagged_and_the_whole_folder_is_not(mouse_records):
    ten = calibrate_records(mouse_records[:10], [], 10, tag_size=0.06)
    line = _focal_warnings(ten)
    assert line and f"{ten['K'][0][0]:.1f} ± " in line[0], ten["warnings"]
    full = calibrate_records(mouse_records, [], len(mouse_records), tag_size=0.06)
    assert _focal_warnings(full) == [] and full["focal_rel_std"] < MAX_FOCAL_STD
    assert not any(w.startswith(("the principal point (", "every photo shows the sheet")) for w in full["warnings"])
    assert full["focal_rel_std"] < ten["focal_rel_std"]


# ------------------------------------------------------------------------------------- one-line errors
@pytest.fixture(scope="module")
def G(tmp_path_factory):
    """Cameras with the new fields malformed, and a photo without tags."""
    g = tmp_path_factory.mktemp("uncertainty")
    base = {"K": [[50, 0, 32], [0, 50, 24], [0, 0, 1]], "dist": [0, 0, 0, 0, 0], "image_size": [64, 48]}
    (g / "std_words.json").write_text(json.dumps(dict(base, K_std={"fx": "wide", "fy": 1, "cx": 1, "cy": 1})))
    (g / "std_missing.json").write_text(json.dumps(dict(base, K_std={"fx": 1.0})))
    (g / "dist_std_short.json").write_text(json.dumps(dict(base, K_std={"fx": 1, "fy": 1, "cx": 1, "cy": 1},
                                                           dist_std=[0.1, 0.2])))
    (g / "photos").mkdir()
    import imageio.v3 as iio

    iio.imwrite(g / "photos" / "blank.png", np.full((16, 16, 3), 128, np.uint8))
    return g


CASES = [
    ("camera-K-std-words", ["capture", "{G}/photos", "--camera", "{G}/std_words.json", "--tag-size", "0.06", "--out",
                            "{T}/d.npz"], ["std_words.json", "K_std must be {fx, fy, cx, cy} numbers"]),
    ("camera-K-std-missing-key", ["capture", "{G}/photos", "--camera", "{G}/std_missing.json", "--tag-size", "0.06",
                                  "--out", "{T}/d.npz"], ["std_missing.json", "K_std must be", "'fy'"]),
    ("camera-dist-std-short", ["capture", "{G}/photos", "--camera", "{G}/dist_std_short.json", "--tag-size", "0.06",
                               "--out", "{T}/d.npz"], ["dist_std_short.json", "dist_std holds 2 numbers, dist 5"]),
    ("calibrate-one-photo-twice", ["calibrate", "{G}/photos/blank.png", "{G}/photos/blank.png", "--tag-size", "0.06",
                                   "--out", "{T}/c.json", "--quiet"], ["blank.png", "0 usable photo(s)", "no DICT_4X4_50 tag"]),
]


@pytest.mark.parametrize("argv, words", [pytest.param(a, w, id=i) for i, a, w in CASES])
def test_bad_input_gets_one_line_and_changes_nothing(G, tmp_path, monkeypatch, capsys, argv, words):
    assert_refused(G, argv, words, tmp_path, monkeypatch, capsys, "{G}")


def test_old_camera_json_without_std_still_loads_and_captures_its_checks(G, tmp_path):
    old = tmp_path / "old.json"
    old.write_text(json.dumps({"K": [[50, 0, 32], [0, 50, 24], [0, 0, 1]], "dist": [0.1, 0, 0, 0, 0],
                               "image_size": [64, 48]}))
    cam = load_camera(old)
    assert "K_std" not in cam and "dist_std" not in cam and cam["dist"][0] == 0.1
    with pytest.raises(ValueError, match="K_std must be"):
        load_camera(G / "std_words.json")
