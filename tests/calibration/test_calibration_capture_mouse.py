"""The real capture_mouse photos (iPhone 13 Pro, ``../shared/data/capture_mouse``; skipped when
absent): calibration at half size (756 x 1008) from every second photo of the sheet, then the
capture of every second object photo; and the same at thumbnail size (302 x 403). About 20 s on one
core.

Ground truth for the focal length comes from the photos' own EXIF: a 35 mm-equivalent focal length
``f35`` (mm) gives ``f_px = f35 / 43.27 x the image diagonal in pixels`` (43.27 mm: the diagonal of
a 36 x 24 mm frame); EXIF rounds ``f35`` to a millimetre (26 mm: +-2 %).
"""

from __future__ import annotations

import os

import numpy as np
import pytest

from conftest import data_dir

pytestmark = pytest.mark.slow  # whole captures, calibrated and trained end to end

ROOT = data_dir() / "capture_mouse"


def _exif_focal_px(path, width, height):
    from PIL import Image

    with Image.open(path) as im:
        f35 = im.getexif().get_ifd(0x8769).get(0xA405)  # FocalLengthIn35mmFilm
    return None if not f35 else float(f35) / 43.27 * float(np.hypot(width, height))


def _run(tmp_path_factory, scale):
    if not (ROOT / "calibration").is_dir() or not (ROOT / "object").is_dir():
        pytest.skip(f"real data {ROOT} not found (set TOOLKIT_DATA to the folder holding capture_mouse/)")
    import cv2

    from toolkit.calibration import calibrate_photos, capture_dataset, list_images, read_image

    d = tmp_path_factory.mktemp(f"capture_mouse_{scale}")
    for sub in ("calibration", "object"):
        (d / sub).mkdir()
        for p in list_images(str(ROOT / sub))[::2]:
            im = read_image(p)  # upright (EXIF orientation 6)
            im = cv2.resize(im, (round(im.shape[1] * scale), round(im.shape[0] * scale)), interpolation=cv2.INTER_AREA)
            cv2.imwrite(str(d / sub / os.path.basename(p)), cv2.cvtColor(im, cv2.COLOR_RGB2BGR),
                        [cv2.IMWRITE_JPEG_QUALITY, 95])
    cam = calibrate_photos(str(d / "calibration"), tag_size=0.06)
    data, report = capture_dataset(str(d / "object"), cam, tag_size=0.1, width=100, n_test=4)
    first = list_images(str(ROOT / "calibration"))[0]
    return {"camera": cam, "data": data, "report": report, "n_object": len(list_images(str(d / "object"))),
            "exif_focal_px": _exif_focal_px(first, *cam["image_size"])}


@pytest.fixture(scope="module")
def half_size_capture(tmp_path_factory):
    return _run(tmp_path_factory, 0.5)


@pytest.fixture(scope="module")
def thumbnail_capture(tmp_path_factory):
    return _run(tmp_path_factory, 0.2)


def test_real_calibration_folds_then_holds(half_size_capture):
    cam = half_size_capture["camera"]
    assert cam["image_size"] == [756, 1008] and len(cam["photos"]) == 23 and cam["skipped"] == []
    # the photos only show the sheet near the centre: the default k1k2 fit folds inside the frame
    assert any("folds back inside the frame" in w for w in cam["warnings"])
    sel = cam["model_selection"]
    cands = {c["model"]: c for c in sel["candidates"]}
    assert not cands["k1k2"]["covers_frame"]
    assert cam["covers_frame"] and cands[sel["chosen"]]["covers_frame"]
    assert cam["rms_px"] < 0.6 and cands[sel["chosen"]]["held_out_px"] < 0.6
    # the bent sheet's layout was re-measured
    assert cam["target"] == "inferred-board" and cam["layout_refined"]
    f = half_size_capture["exif_focal_px"]
    assert f is not None
    K = np.array(cam["K"])
    assert abs(K[0, 0] / f - 1) < 0.04 and abs(K[1, 1] / f - 1) < 0.04
    assert abs(K[0, 2] - 378) < 30 and abs(K[1, 2] - 504) < 30  # principal point near the centre


def test_real_capture_poses_most_frames_with_a_box_around_the_tag(half_size_capture):
    r, data = half_size_capture["report"], half_size_capture["data"]
    n = half_size_capture["n_object"]
    assert r["n_photos"] == n == 27
    assert r["n_frames"] >= 0.85 * n
    assert r["n_frames"] + len(r["skipped"]) == n and all(s["reason"] for s in r["skipped"])
    assert all(f["reprojection_error_px"] < 0.015 * f["tag_side_px"] for f in r["frames"])
    assert r["undistortion"]["valid_fraction"] == 1.0
    box = np.asarray(data["aabb"], dtype=np.float64)
    # the mouse lies beside the 10 cm tag: the box holds the tag and is object-sized, not room-sized
    assert (box[:2] < -0.05).all() and (box[3:5] > 0.05).all() and -0.02 < box[2] <= 0 and box[5] > 0.03
    assert (box[3:] - box[:3]).max() < 0.6
    c = np.array([f["c2w_opencv"] for f in r["frames"]])[:, :3, 3]
    assert (c[:, 2] > 0).all() and 0 < float(data["near"]) < float(data["far"])  # cameras above the floor
    # neighbouring photos agree on the floor through z = 0 with these poses, and the exposure held
    agreement = r["photo_agreement"]
    print("photo agreement", agreement)
    assert agreement["pairs"] >= 0.8 * r["n_frames"] and agreement["median_psnr_db"] > 24.0
    # (every second photo: neighbours 8 cm apart, too far to tell exposure from the floor's sheen)
    assert agreement["exposure_varies"] in (False, None) and not any("exposure varies" in w for w in r["warnings"])


def test_real_thumbnails_give_the_same_camera_and_poses(thumbnail_capture, half_size_capture):
    """302 x 403 thumbnails (tags of 20-40 px): every sheet photo is used, the focal length in
    full-resolution pixels agrees with the half-size calibration within 3 %, and as many frames
    are posed."""
    cam, half = thumbnail_capture["camera"], half_size_capture["camera"]
    assert cam["image_size"] == [302, 403] and len(cam["photos"]) == 23 and cam["covers_frame"]
    f = thumbnail_capture["exif_focal_px"]
    K = np.array(cam["K"])
    assert abs(K[0, 0] / f - 1) < 0.04
    assert abs(K[0, 0] / 0.2 / (np.array(half["K"])[0, 0] / 0.5) - 1) < 0.03
    r = thumbnail_capture["report"]
    assert r["n_frames"] >= half_size_capture["report"]["n_frames"] - 1
    assert r["max_error_rule"]["floor_px"] < 1.0  # the pixel floor scales with the photo
