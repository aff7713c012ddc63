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
    """12 views around the object, each with a second photo 1 cm to its right (as a hand-held walk takes them)."""
    cap = S.make_object_capture(12, width=320, height=240, K=K, dist=np.zeros(5), noise_std=0.5, seed=1,
                                pattern_m=0.03)
    images, c2ws = [], []
    for i, c in enumerate(cap["c2w"]):
        beside = c.copy()
        beside[:3, 3] += 0.01 * c[:3, 0]
        images += [cap["images"][i], S.render_view(cap["scene"], K, np.zeros(5), beside, 320, 240, noise_std=0.5, seed=50 + i)]
        c2ws += [c, beside]
    return np.stack(images), np.stack(c2ws)


def test_consistent_photos_agree_without_gain(photos):
    images, c2w = photos
    rows = floor_agreement(images, c2w, K, BOX, blurs=(0, 8))
    assert len(rows) >= 40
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
    assert check["pairs"] == len(images) and check["exposure_varies"] is False and check["median_psnr_db"] > 30.0


def test_an_exposure_change_is_measured_and_flagged(photos):
    images, c2w = photos
    gains = np.where(np.arange(len(images)) % 2 == 0, 1.0, 1 / 1.2)  # the second of each pair 20 % darker (nothing clips)
    dim = np.clip(images.astype(np.float64) * gains[:, None, None, None], 0, 255).astype(np.uint8)
    check = exposure_check(dim, c2w, K, BOX)
    assert check["exposure_varies"] and check["median_abs_log_gain"] > EXPOSURE_WARN_LOG_GAIN
    # each photo's nearest is its pair, 1 cm away: every pair differs by the full gain
    assert check["close_pairs"] == len(images) and check["median_abs_log_gain"] == pytest.approx(np.log(1.2), abs=0.03)
    # a gain does not move the floor: after it, the pair agrees as before
    rows = floor_agreement(dim, c2w, K, BOX, pairs=[(0, 1)], blurs=(8,))
    plain = floor_agreement(images, c2w, K, BOX, pairs=[(0, 1)], blurs=(8,))
    assert rows and rows[0]["gain_psnr"] > rows[0]["psnr"][8] + 5 and rows[0]["gain_psnr"] > plain[0]["psnr"][8] - 5
