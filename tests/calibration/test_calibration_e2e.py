"""End to end: synthetic photos -> ``toolkit calibrate`` -> ``toolkit capture`` -> ``toolkit train``.

The object capture is 24 photos (640 x 480, known K, distortion and poses) of two spheres beside a
6 cm tag on a dark table (black background beyond it); it is packaged at 80 x 60 and a tiny vanilla
NeRF (width 64, depth 4, 32 samples, 512 rays a step, Adam 2e-3 -> 2e-4) is trained for 300 steps.

Measured (seed 0, 2 shared CPU cores, forward-map undistortion at alpha 0, near/far fitted to the
scene box): predicting the training images' mean colour scores 17.5 dB on the 2 val frames; the
trained field scores 19.7 dB at step 150 and 20.4 dB at step 300 (undistorting at only twice the
packaged width instead: 19.9 dB at step 300). Bar: the final val PSNR is at least
PSNR_BAR_DB = 19.5 dB, at least 2 dB above the mean-colour baseline, and at least 0.5 dB above the
first validation (at step 150: the PSNR rises).
"""

from __future__ import annotations

import csv

import numpy as np

from calibration_fixtures import TAG_SIZE, calibration_set, object_set
import pytest

pytestmark = pytest.mark.slow  # whole captures, calibrated and trained end to end

PSNR_BAR_DB = 19.5


def test_calibrate_capture_train(tmp_path, capsys):
    import toolkit.pipelines.commands  # noqa: F401  (the toolkit's own modules: a broken import fails the test)
    from toolkit.cli import main
    cal = calibration_set()
    obj = object_set()
    cam = tmp_path / "camera.json"
    assert main(["calibrate", cal["folder"], "--board", cal["board"], "--out", str(cam), "--quiet"]) == 0
    data = tmp_path / "dataset.npz"
    assert main(["capture", obj["folder"], "--camera", str(cam), "--tag-id", "0", "--tag-size", str(TAG_SIZE),
                 "--width", "80", "--n-test", "4", "--out", str(data), "--quiet"]) == 0
    with np.load(data) as z:
        train, val = z["images_train"].astype(np.float64) / 255, z["images_val"].astype(np.float64) / 255
    baseline = -10 * np.log10(np.mean((val - train.mean((0, 1, 2))) ** 2))
    run = tmp_path / "run"
    rc = main(["train", str(data), "--out", str(run), "--model", "vanilla", "--steps", "300", "--width", "64",
               "--depth", "4", "--num-samples", "32", "--batch-rays", "512", "--lr", "2e-3", "--lr-final", "2e-4",
               "--val-every", "150", "--seed", "0", "--quiet"])
    assert rc == 0
    with open(run / "metrics.csv") as f:
        vals = [(int(r["step"]), float(r["val_psnr"])) for r in csv.DictReader(f) if r.get("val_psnr")]
    assert len(vals) >= 2, vals
    final = vals[-1][1]
    print(f"e2e: mean-colour baseline {baseline:.2f} dB, val PSNR {vals}")
    assert final >= PSNR_BAR_DB, (final, baseline, vals)
    assert final >= baseline + 2.0, (final, baseline)
    assert final >= vals[0][1] + 0.5, vals
