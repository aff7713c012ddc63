"""Photo-to-photo agreement on the floor (toolkit.calibration.consistency): consistent synthetic
photos agree with no gain; photos whose exposure differs are measured and flagged."""

import numpy as np
import pytest

from toolkit.calibration import synthetic as S
from toolkit.calibration.consistency import EXPOSURE_WARN_LOG_GAIN, exposure_check, floor_agreement

K = np.array([[300.0, 0, 160], [0, 300, 120], [0, 0, 1]])
BOX = [0.02, -0.06, 0.0, 0.18, 0.06, 0.12]  # around the spheres beside the tag


@pytest.fixture(scope="module")
def photos():
    cap = S.make_object_capture(24, width=320, height=240, K=K, dist=np.zeros(5), noise_std=0.5, seed=1,
                                pattern_m=0.03)
    return np.stack(cap["images"]), cap["c2w"]


def test_consistent_photos_agree_without_gain(photos):
    images, c2w = photos
    rows = floor_agreement(images, c2w, K, BOX, blurs=(0, 8))
    assert len(rows) >= 20
    # each photo against its nearest: the same textured floor through the true poses agrees sharply,
    # with no brightness change (pairs far apart agree less: the spheres hide different floor)
    nearest = {}
    for r in rows:
        if r["i"] not in nearest or r["distance"] < nearest[r["i"]]["distance"]:
            nearest[r["i"]] = r
    # (blurred: a high-contrast print resampled from two distances differs at its edges)
    assert np.median([r["psnr"][8] for r in nearest.values()]) > 30.0
    assert max(r["log_gain"] for r in nearest.values()) < 0.01
    check = exposure_check(images, c2w, K, BOX)
    assert check["pairs"] == len(images) and not check["exposure_varies"] and check["median_psnr_db"] > 20.0


def test_an_exposure_change_is_measured_and_flagged(photos):
    images, c2w = photos
    gains = np.where(np.arange(len(images)) % 2 == 0, 1.0, 1.2)  # every second photo 20 % brighter
    bright = np.clip(images.astype(np.float64) * gains[:, None, None, None], 0, 255).astype(np.uint8)
    check = exposure_check(bright, c2w, K, BOX)
    assert check["exposure_varies"] and check["median_abs_log_gain"] > EXPOSURE_WARN_LOG_GAIN
    # neighbours along the walk alternate, so most pairs differ by the full gain
    assert check["median_abs_log_gain"] == pytest.approx(np.log(1.2), abs=0.03)
    # a gain does not move the floor: after it, the pair agrees as before
    rows = floor_agreement(bright, c2w, K, BOX, pairs=[(0, 1)], blurs=(8,))
    plain = floor_agreement(images, c2w, K, BOX, pairs=[(0, 1)], blurs=(8,))
    assert rows and rows[0]["gain_psnr"] > rows[0]["psnr"][8] + 5 and rows[0]["gain_psnr"] > plain[0]["psnr"][8] - 5
