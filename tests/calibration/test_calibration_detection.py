"""Tag detection: accuracy against ground truth, the +0.5 pixel convention, downscaled detection,
EXIF orientation, other dictionaries and blur."""

from __future__ import annotations

import os

import cv2
import numpy as np
import pytest
from PIL import Image

from calibration_fixtures import bad_photos, object_set
from toolkit.calibration import synthetic as S
from toolkit.calibration.detection import detect_tags, get_dictionary, identify_dictionary, sharpness
from toolkit.calibration.photos import list_images, read_image


def _gt_corners(o, i, tag_id=0):
    return S.project_points(o["scene"].sheet.tags[tag_id], o["K"], o["dist"], o["c2w"][i])


def test_corners_match_ground_truth_without_bias():
    """Detected corners (edge-refined) are within 0.15 px RMS of the true projections, and their mean
    error is ~0: a half-pixel convention slip would show up as a 0.5 px bias."""
    o = object_set()
    errs = []
    for i in range(0, 24, 2):
        d = detect_tags(o["images"][i])
        assert [t.tag_id for t in d] == [0]
        errs.append(d[0].corners - _gt_corners(o, i))
    e = np.concatenate(errs)
    assert np.sqrt((e ** 2).sum(1).mean()) < 0.15
    assert np.abs(e.mean(0)).max() < 0.05


def test_pixel_convention_on_pinhole_render():
    """A pinhole render (no distortion): the tag centre's projection is K @ X with K's +0.5 centres."""
    K = np.array([[400.0, 0, 160.0], [0, 400, 120.0], [0, 0, 1]])
    scene = S.SyntheticScene(S.TagSheet.single_tag(3, 0.1, half_extent=0.12, px_per_m=3000))
    from toolkit.cameras import look_at
    import torch

    c2w = look_at(torch.tensor([0.0, 0.0, 0.5]) + torch.tensor([0.01, -0.005, 0.0]), torch.tensor([0.01, -0.005, 0.0]),
                  torch.tensor([0.0, 1.0, 0.0])).numpy()
    img = S.render_view(scene, K, np.zeros(5), c2w, 320, 240, supersample=3, noise_std=0)
    d = detect_tags(img)
    assert [t.tag_id for t in d] == [3]
    gt = S.project_points(scene.sheet.tags[3], K, np.zeros(5), c2w)
    assert np.abs(d[0].corners - gt).max() < 0.1


def test_downscaled_detection_maps_corners_to_full_resolution():
    o = object_set()
    img = o["images"][3]
    big = cv2.resize(img, (1280, 960), interpolation=cv2.INTER_CUBIC)  # a 2x larger "phone photo"
    full = detect_tags(big, max_side=None)[0].corners
    small = detect_tags(big, max_side=640)[0].corners
    assert np.abs(full - small).max() < 0.3
    assert np.abs(full / 2 - _gt_corners(o, 3)).max() < 0.3  # exact 2x scaling in the +0.5 convention


def test_exif_orientation_applied(tmp_path):
    o = object_set()
    img = o["images"][0]
    stored = np.ascontiguousarray(np.rot90(img, k=1))  # stored sideways, as phones do
    exif = Image.Exif()
    exif[0x0112] = 6  # "rotate 90 CW to display"
    p = tmp_path / "phone.jpg"
    Image.fromarray(stored).save(p, exif=exif, quality=97)
    upright = read_image(p)
    assert upright.shape == img.shape
    assert np.abs(upright.astype(float) - img).mean() < 4.0
    assert [t.tag_id for t in detect_tags(upright)] == [0]


def test_other_dictionary_is_identified():
    img = bad_photos()["other_dictionary"]
    assert detect_tags(img, "DICT_4X4_50") == []
    assert identify_dictionary(img, exclude="DICT_4X4_50") == "DICT_6X6_50"


def test_sharpness_falls_with_blur():
    o = object_set()
    img = o["images"][4]
    c = detect_tags(img)[0].corners
    scores = [sharpness(cv2.GaussianBlur(img, (0, 0), s) if s else img, c) for s in (0, 1, 2, 4)]
    assert all(a > b for a, b in zip(scores, scores[1:]))
    assert scores[0] > 0.3 and scores[-1] < 0.12


def test_bad_inputs_raise_value_errors(tmp_path):
    with pytest.raises(ValueError, match="dictionary"):
        get_dictionary("DICT_9X9_7")
    with pytest.raises(ValueError, match="image"):
        detect_tags(np.zeros((10, 10, 3), np.float32))
    with pytest.raises(ValueError, match="max_side"):
        detect_tags(np.zeros((10, 10), np.uint8), max_side=3)
    with pytest.raises(ValueError, match="path"):
        read_image(tmp_path / "missing.jpg")
    bad = tmp_path / "bad.jpg"
    bad.write_bytes(b"not an image")
    with pytest.raises(ValueError, match="could not be read"):
        read_image(bad)
    with pytest.raises(ValueError, match="photos"):
        list_images(tmp_path / "nowhere")
    assert list_images(str(tmp_path)) == [os.path.join(str(tmp_path), "bad.jpg")]
