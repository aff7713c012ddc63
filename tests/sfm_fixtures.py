"""capture_mouse photos for the structure-from-motion tests (tests/calibration/test_sfm*.py): the
skip when pycolmap or the data is absent, and upright half-size copies, optionally with the tag
blacked out (as if no tag were there)."""

from __future__ import annotations

import os

import numpy as np
import pytest

from conftest import data_dir

ROOT = data_dir() / "capture_mouse"


def need_pycolmap_and_data() -> None:
    """Skip the calling test when pycolmap or capture_mouse's photos are absent."""
    pytest.importorskip("pycolmap", reason='pycolmap not installed (pip install -e ".[sfm]")')
    if not (ROOT / "calibration").is_dir() or not (ROOT / "object").is_dir():
        pytest.skip(f"real data {ROOT} not found (set TOOLKIT_DATA to the folder holding capture_mouse/)")


def half_size_copies(paths, folder, black_tag=False):
    """Upright half-size copies of ``paths`` in ``folder`` (a ``pathlib.Path``, created); with
    ``black_tag`` a black polygon over the detected tag (grown by a quarter of its side), as if no
    tag were there."""
    import cv2

    from toolkit.calibration import read_image
    from toolkit.calibration.detection import detect_tags

    folder.mkdir()
    for p in paths:
        im = read_image(p)
        im = cv2.resize(im, (im.shape[1] // 2, im.shape[0] // 2), interpolation=cv2.INTER_AREA)
        if black_tag:
            for det in detect_tags(im, "DICT_4X4_50"):
                c = det.corners.mean(0)
                poly = c + 1.5 * (det.corners - c)
                cv2.fillPoly(im, [np.round(poly - 0.5).astype(np.int32)], (0, 0, 0))
        cv2.imwrite(str(folder / os.path.basename(p)), cv2.cvtColor(im, cv2.COLOR_RGB2BGR),
                    [cv2.IMWRITE_JPEG_QUALITY, 95])
    return folder
