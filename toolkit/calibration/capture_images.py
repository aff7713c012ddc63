"""The image phase of a capture (:func:`~toolkit.calibration.capture.capture_dataset`): each posed
photo is area-downscaled to about ``oversample`` x the packaged width, undistorted there by the
forward map into a new pinhole K (:func:`~toolkit.calibration.undistort.undistort_camera`), and
resized to the packaged width; K follows each step exactly.

Undistorting at the working size rather than the photo's resamples far fewer pixels, and the
area filter before it keeps the result free of aliasing.

Example:
    >>> work_size((4032, 3024), 200, 8.0)
    (1600, 1200)
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import cv2
import numpy as np

from .capture_settings import ImageSettings, PhotoCamera
from .photos import read_image
from .undistort import distortion_validity, resize, undistort, undistort_camera

__all__ = ["PackagedImages", "work_size", "package_images"]


@dataclass(frozen=True)
class PackagedImages:
    """The dataset's images and their camera.

    Attributes:
        images: one ``(H, W, 3)`` uint8 image per frame; K: ``(3, 3)`` intrinsics of the packaged images.
        K_work: intrinsics at the working size (after the undistortion, before the final resize).
        work_size: ``(W, H)`` the photos were downscaled to before the undistortion.
        undistorted: the :func:`~toolkit.calibration.undistort.undistort_camera` dict, None when the
            images keep their lens distortion (or the camera has none); alpha: the undistorted view's.
        validity: :func:`~toolkit.calibration.undistort.distortion_validity` of the photos' camera
            (None without distortion); warnings: what the report should say about the distortion.
        seconds: time spent on the phase.
    """

    images: list
    K: np.ndarray
    K_work: np.ndarray
    work_size: tuple
    undistorted: dict | None
    alpha: float
    validity: dict | None
    warnings: list
    seconds: float

    @property
    def size(self) -> tuple:
        """``(W, H)`` of the packaged images."""
        H, W = self.images[0].shape[:2]
        return W, H


def work_size(photo_size, width: int | None, oversample: float) -> tuple:
    """``(W, H)`` the photos are downscaled to before the undistortion: about ``oversample`` x the
    packaged ``width``, never more than the photo (``width`` None: the photo's size), at least 8 px.

    Example:
        >>> work_size((640, 480), 200, 2.0), work_size((640, 480), None, 8.0)
        ((400, 300), (640, 480))
    """
    W0, H0 = photo_size
    scale = 1.0 if width is None else min(1.0, oversample * width / W0)
    return max(8, int(round(W0 * scale))), max(8, int(round(H0 * scale)))


def _distortion_warnings(validity, has_dist: bool, undistort_images: bool) -> list:
    """The report's warnings on the lens model: it folds inside the photo, or it is kept in the images."""
    warnings = []
    if validity is not None and not validity["covers_frame"]:
        warnings.append(f"the camera's distortion model folds {validity['valid_radius_px']:.0f} px from the principal "
                        f"point, inside the photo (corners at {validity['frame_radius_px']:.0f} px): pixels beyond are "
                        "not used; recalibrate with photos that show the sheet in the frame's corners")
    if not undistort_images and has_dist:
        warnings.append("--no-undistort: the images keep the lens distortion, which the dataset's pinhole K "
                        "does not model")
    return warnings


def _package_one(path, camera: PhotoCamera, work, K_work, ucam, K_img, width):
    """One photo read, downscaled to ``work``, undistorted (with ``ucam``) and resized to ``width``:
    ``(image, K)``."""
    img = read_image(path)
    if work != tuple(camera.size):
        img = cv2.resize(img, work, interpolation=cv2.INTER_AREA)
    if ucam is not None:
        img = undistort(img, K_work, camera.dist, camera=ucam)
    if width is None:
        return img, K_img
    return resize(img, K_img, width, max(1, int(round(work[1] * width / work[0]))))


def package_images(frames, camera: PhotoCamera, settings: ImageSettings) -> PackagedImages:
    """The packaged images of the posed ``frames`` (:class:`~toolkit.calibration.capture_poses.Frame`)
    taken by ``camera`` (K at the photos' size), as ``settings`` asks.

    Example:
        >>> import os, tempfile, imageio.v3 as iio
        >>> from types import SimpleNamespace
        >>> p = os.path.join(tempfile.mkdtemp(), "a.png"); iio.imwrite(p, np.zeros((48, 64, 3), np.uint8))
        >>> cam = PhotoCamera(K=np.diag([50.0, 50.0, 1.0]), dist=np.zeros(5), size=(64, 48))
        >>> out = package_images([SimpleNamespace(record={"path": p})], cam, ImageSettings(width=32))
        >>> out.size, float(out.K[0, 0])
        ((32, 24), 25.0)
    """
    t0 = time.perf_counter()
    W0, H0 = camera.size
    work = work_size(camera.size, settings.width, settings.oversample)
    K_work = camera.K.copy()
    K_work[0] *= work[0] / W0
    K_work[1] *= work[1] / H0
    has_dist = bool(np.any(camera.dist))
    validity = distortion_validity(camera.K, camera.dist, W0, H0) if has_dist else None
    ucam = undistort_camera(K_work, camera.dist, *work, alpha=settings.resolved_alpha) \
        if settings.undistort_images and has_dist else None
    K_img = ucam["K"] if ucam is not None else K_work
    images, K_out = [], K_img
    for f in frames:
        img, K_out = _package_one(f.record["path"], camera, work, K_work, ucam, K_img, settings.width)
        images.append(img)
    return PackagedImages(images=images, K=K_out, K_work=K_img, work_size=work, undistorted=ucam,
                          alpha=settings.resolved_alpha, validity=validity,
                          warnings=_distortion_warnings(validity, has_dist, settings.undistort_images),
                          seconds=time.perf_counter() - t0)
