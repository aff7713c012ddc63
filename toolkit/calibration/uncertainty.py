"""How well a calibration's photos pin its intrinsics: the standard deviations OpenCV's
``calibrateCameraExtended`` reports, named, and the check on the focal length they feed.

A low reprojection RMS says the model fits the photos, not that the photos determine it: a few
photos of a sheet seen nearly face-on fit many focal lengths equally well (the focal length trades
against the sheet's distance). The standard deviation of fx, relative to fx, measures that; the
bar :data:`MAX_FOCAL_STD` and the principal point's :data:`MAX_CENTRE_OFFSET` come from ``benchmarks/calibration_uncertainty.py`` (its table is
``benchmarks/results/calibration_uncertainty.md``).
"""

from __future__ import annotations

import numpy as np

__all__ = ["MAX_FOCAL_STD", "MAX_CENTRE_OFFSET", "MIN_TILT_DEG", "intrinsics_std", "focal_uncertainty", "centre_offset",
           "view_tilts", "tilt_check"]

#: Relative standard deviation of fx (std / fx) above which a calibration is reported as not
#: pinning the focal length (a fraction, so the same bar holds for any resolution or lens).
MAX_FOCAL_STD = 0.02

#: Distance of the principal point from the frame's centre, as a fraction of the frame's side along
#: that axis, beyond which a calibration is reported as implausible (lenses sit centred on their
#: sensors; a fit the photos do not pin trades the principal point against the views' rotations).
MAX_CENTRE_OFFSET = 0.08

#: The largest angle between the sheet's normal and a view's optical axis below which the views are
#: all too nearly face-on to separate the focal length from the sheet's distance. OpenCV's standard
#: deviations miss that case: it inverts a near-singular system by SVD, which gives the direction
#: the photos do not constrain no variance at all.
MIN_TILT_DEG = 15.0

_NAMES = ("fx", "fy", "cx", "cy")


def intrinsics_std(std, n_dist: int) -> dict:
    """Name OpenCV's ``stdDeviationsIntrinsics`` (``fx, fy, cx, cy, k1, k2, p1, p2, k3, k4, k5, k6,
    ...``): ``{"K_std": {"fx", "fy", "cx", "cy"}, "dist_std": [one per distortion coefficient]}``
    in pixels (the distortion's unitless), zero for a parameter the fit held fixed; NaN where the
    fit gave none.

    Example:
        >>> intrinsics_std(np.r_[2.0, 2.5, 1.0, 1.5, 0.01, 0.02, 0, 0, 0, np.zeros(9)], 5)["K_std"]
        {'fx': 2.0, 'fy': 2.5, 'cx': 1.0, 'cy': 1.5}
        >>> intrinsics_std([], 5)["dist_std"]
        [nan, nan, nan, nan, nan]
    """
    std = np.asarray(std, dtype=np.float64).reshape(-1)
    if std.size < 4 + n_dist:
        std = np.full(4 + n_dist, np.nan)
    return {"K_std": {k: round(float(v), 4) for k, v in zip(_NAMES, std[:4])},
            "dist_std": [round(float(v), 6) for v in std[4:4 + n_dist]]}


def focal_uncertainty(K, K_std: dict, max_rel_std: float = MAX_FOCAL_STD) -> dict:
    """The focal length's relative standard deviation (the larger of fx's and fy's) and, above
    ``max_rel_std``, the warning that names it: ``{"rel_std", "warning"}`` (``warning`` None when
    the photos pin the focal length). An unknown std (NaN) is reported as unknown, not as fine.

    Example:
        >>> K = np.array([[820.8, 0, 756], [0, 820.8, 1008], [0, 0, 1]])
        >>> print(focal_uncertainty(K, {"fx": 95.3, "fy": 90.0})["warning"])  # doctest: +ELLIPSIS
        fx = 820.8 ± 95.3 px (11.6 %): the photos cannot pin the focal length; add photos ...
        >>> focal_uncertainty(K, {"fx": 4.1, "fy": 4.0})
        {'rel_std': 0.005, 'warning': None}
    """
    K = np.asarray(K, dtype=np.float64)
    fx, fy = float(K[0, 0]), float(K[1, 1])
    rel_x, rel_y = float(K_std["fx"]) / abs(fx), float(K_std["fy"]) / abs(fy)
    rel = max(rel_x, rel_y) if np.isfinite(rel_x) and np.isfinite(rel_y) else float("nan")
    name, f, s = ("fx", fx, K_std["fx"]) if not rel_y > rel_x else ("fy", fy, K_std["fy"])
    advice = ("add photos that show the sheet tilted (30 to 60 degrees) and in the frame's corners, "
              "from nearer and farther")
    if not np.isfinite(rel):
        return {"rel_std": None, "warning": f"the fit gave no standard deviation of the focal length: {advice}"}
    warning = None
    if rel > max_rel_std:
        warning = (f"{name} = {f:.1f} ± {s:.1f} px ({100 * rel:.1f} %): the photos cannot pin the focal length; "
                   f"{advice} (bar: {100 * max_rel_std:g} %)")
    return {"rel_std": round(rel, 5), "warning": warning}


def centre_offset(K, image_size, max_offset: float = MAX_CENTRE_OFFSET) -> dict:
    """How far the principal point lies from the frame's centre, as a fraction of the frame's side
    (the larger of the two axes') and, beyond ``max_offset``, the warning that names it:
    ``{"offset", "warning"}``.

    Example:
        >>> K = np.array([[1226.0, 0, 727.4], [0, 1297.9, 1344.9], [0, 0, 1]])
        >>> print(centre_offset(K, (1512, 2016))["warning"])  # doctest: +ELLIPSIS
        the principal point (727.4, 1344.9) lies 16.7 % of the frame's height from its centre (756.0, 1008.0): ...
        >>> centre_offset(np.array([[500.0, 0, 330], [0, 500, 236], [0, 0, 1]]), (640, 480))
        {'offset': 0.01562, 'warning': None}
    """
    K = np.asarray(K, dtype=np.float64)
    w, h = float(image_size[0]), float(image_size[1])
    off_x, off_y = abs(K[0, 2] - w / 2) / w, abs(K[1, 2] - h / 2) / h
    off, side = (off_x, "width") if off_x >= off_y else (off_y, "height")
    warning = None
    if off > max_offset:
        warning = (f"the principal point ({K[0, 2]:.1f}, {K[1, 2]:.1f}) lies {100 * off:.1f} % of the frame's {side} "
                   f"from its centre ({w / 2:.1f}, {h / 2:.1f}): the photos do not pin the intrinsics; add photos "
                   f"that show the sheet tilted and in the frame's corners (bar: {100 * max_offset:g} %)")
    return {"offset": round(float(off), 5), "warning": warning}


def view_tilts(rvecs) -> np.ndarray:
    """Each view's tilt in degrees: the angle between the target plane's normal (its ``z`` axis,
    rotated by the view's world-to-camera ``rvec``) and the camera's optical axis; 0 is face-on.

    Example:
        >>> view_tilts([np.zeros(3), np.array([np.radians(30.0), 0, 0])]).round(1)
        array([ 0., 30.])
    """
    import cv2

    tilts = [np.degrees(np.arccos(min(1.0, abs(float(cv2.Rodrigues(np.asarray(r, dtype=np.float64))[0][2, 2])))))
             for r in rvecs]
    return np.asarray(tilts, dtype=np.float64)


def tilt_check(tilts, min_tilt_deg: float = MIN_TILT_DEG) -> dict:
    """The views' largest tilt (:func:`view_tilts`) and, below ``min_tilt_deg``, the warning that
    names it: ``{"max_tilt_deg", "warning"}``.

    Example:
        >>> print(tilt_check([2.0, 8.1])["warning"])  # doctest: +ELLIPSIS
        every photo shows the sheet nearly face-on (at most 8.1 degrees of tilt): ...
        >>> tilt_check([5.0, 40.0])
        {'max_tilt_deg': 40.0, 'warning': None}
    """
    top = float(np.max(tilts)) if len(tilts) else 0.0
    warning = None
    if top < min_tilt_deg:
        warning = (f"every photo shows the sheet nearly face-on (at most {top:.1f} degrees of tilt): the photos cannot "
                   f"pin the focal length; add photos that show the sheet tilted (30 to 60 degrees) "
                   f"(bar: {min_tilt_deg:g} degrees)")
    return {"max_tilt_deg": round(top, 2), "warning": warning}
