"""The settings of a capture (:func:`~toolkit.calibration.capture.capture_dataset`), in three small
groups checked when they are made, and the camera a capture starts from.

- :class:`TagSettings`: which tag (or board) defines the world, how photos are detected and which
  poses are trusted;
- :class:`ImageSettings`: how the photos become the dataset's images (undistortion, size);
- :class:`SplitSettings`: the train/val split, the test orbit and the scene's extent;
- :class:`PoseSettings`: where the poses come from (the tag, or structure-from-motion).

Example:
    >>> TagSettings(tag_size=0.1).tag_id, ImageSettings(width=100).resolved_alpha, SplitSettings().n_test
    (0, 0.0, 60)
"""

from __future__ import annotations

import os
from dataclasses import dataclass

import numpy as np

from .._checks import (check_dict, check_in_interval, check_int_at_least, check_nonnegative_int,
                       check_positive_number)
from .camera_io import load_camera
from .detection import get_dictionary

__all__ = ["TagSettings", "ImageSettings", "SplitSettings", "PoseSettings", "PhotoCamera", "photo_camera"]


@dataclass(frozen=True)
class TagSettings:
    """The tag (or board) a capture is posed from, its detection and the pose checks.

    Args:
        tag_size: the tag's side in metres; tag_id: which tag defines the world frame. None (and
            no board): no tag poses anything, which only a tagless SfM capture can do
            (``PoseSettings(source="sfm")``: the world from the reconstruction alone).
        dictionary: the ArUco dictionary of the printed tags.
        board: ``{tag_id: (4, 3) corners}`` of the sheet the object sits on
            (:func:`~toolkit.calibration.board.load_board`): each photo is posed from every visible
            tag of it (:func:`~toolkit.calibration.poses.solve_board_pose`), the world is the
            board's frame, and ``tag_size`` / ``tag_id`` are not used.
        max_side, min_sharpness: detection on a copy downscaled to this longer side; photos whose
            tags are blurrier are skipped (:func:`~toolkit.calibration.photos.detect_in_photos`).
        max_error_px, max_error_frac: skip frames whose tag reprojection RMS exceeds
            ``max(floor, fraction x the tag's side in pixels)`` (misdetections; a calibration's
            residual model error grows with the tag's size in the image, so the bar does too). None
            (default): both terms from the capture's own corner noise
            (:func:`~toolkit.calibration.capture_poses.pose_frames`: the floor from the calibration's
            RMS, the fraction from the spread of the frames' errors); a number fixes the term: the
            floor ``max_error_px x s``, ``s = min(1, longer photo side / 1000)``, the fraction ``max_error_frac``.
        fix_flips: replace a frame's pose by IPPE's mirrored solution when that one agrees with the
            neighbouring frames and the chosen one does not (see :func:`~toolkit.calibration.poses.correct_flips`;
            single-tag poses only).

    Example:
        >>> TagSettings(tag_size=0)
        Traceback (most recent call last):
        ...
        ValueError: tag_size must be a number > 0, got 0
    """

    tag_size: float | None = None
    tag_id: int = 0
    dictionary: str = "DICT_4X4_50"
    board: dict | None = None
    max_side: int | None = 2000
    min_sharpness: float = 0.1
    max_error_px: float | None = None
    max_error_frac: float | None = None
    fix_flips: bool = True

    @property
    def can_pose(self) -> bool:
        """Whether a tag (or the board) can pose a photo: a size or a board was given."""
        return self.board is not None or self.tag_size is not None

    def __post_init__(self):
        if self.board is not None:
            check_dict("board", self.board, non_empty=True, what="a non-empty {tag_id: (4, 3) corners} dict")
        elif self.tag_size is not None:
            check_positive_number("tag_size", self.tag_size)
        check_nonnegative_int("tag_id", self.tag_id)
        for name in ("max_error_px", "max_error_frac"):
            if getattr(self, name) is not None:
                check_positive_number(name, getattr(self, name))
        get_dictionary(self.dictionary)

    @property
    def wanted_ids(self) -> set:
        """The tag ids a photo is searched for: the board's, or the one tag's."""
        return set(self.board) if self.board is not None else {self.tag_id}


@dataclass(frozen=True)
class ImageSettings:
    """How the photos become the dataset's images.

    Args:
        width: packaged image width (height keeps the aspect ratio); ``None`` keeps the crop's size.
        crop_valid: keep only valid pixels (``alpha = 0``); False is ``alpha = 1``.
        alpha: the undistorted view, 0 (default: zoomed so that every pixel has a source in the photo,
            no black pixel) to 1 (every photo pixel where the distortion model holds is kept, black
            corners), as ``cv2.getOptimalNewCameraMatrix`` (:func:`~toolkit.calibration.undistort.undistort_camera`).
        undistort_images: False packages the photos as they are (resized; K scaled), lens distortion included.
        oversample: the photos are area-downscaled to ``oversample x width`` (never up) before the
            undistortion, which then resamples far fewer pixels.

    Example:
        >>> ImageSettings(width=3)
        Traceback (most recent call last):
        ...
        ValueError: width must be an integer >= 8, got 3
    """

    width: int | None = 200
    crop_valid: bool = True
    alpha: float | None = None
    undistort_images: bool = True
    oversample: float = 8.0

    def __post_init__(self):
        if self.width is not None:
            check_int_at_least("width", self.width, 8)
        check_in_interval("oversample", self.oversample, 1.0)

    @property
    def resolved_alpha(self) -> float:
        """``alpha``, or 0 / 1 from ``crop_valid`` when it is not given."""
        return (0.0 if self.crop_valid else 1.0) if self.alpha is None else float(self.alpha)


@dataclass(frozen=True)
class SplitSettings:
    """The train/val split, the test orbit and the scene's extent.

    Args:
        val_fraction: share of frames for validation (:func:`~toolkit.calibration.capture_scene.split_indices`);
            n_test: number of test-orbit poses.
        center: the point (tag frame, metres) the test orbit circles and coverage is measured around.
        object_radius: scene radius for near/far (default: the scene box's; see
            :func:`~toolkit.calibration.capture_scene.near_far`).
        view_fraction: share of the cameras that must see a point of the scene box
            (:func:`~toolkit.calibration.capture_scene.scene_box`).
        min_frames: fewer usable frames than this triggers a warning.

    Example:
        >>> SplitSettings(center=[0, 0, 0.05]).center
        (0.0, 0.0, 0.05)
    """

    val_fraction: float = 0.1
    n_test: int = 60
    center: tuple = (0.0, 0.0, 0.0)
    object_radius: float | None = None
    view_fraction: float = 0.8
    min_frames: int = 20

    def __post_init__(self):
        check_in_interval("val_fraction", self.val_fraction, 0.0, 1.0)
        check_nonnegative_int("n_test", self.n_test)
        object.__setattr__(self, "center", tuple(float(v) for v in np.asarray(self.center, dtype=np.float64).reshape(3)))


@dataclass(frozen=True)
class PoseSettings:
    """Where a capture's poses and intrinsics come from.

    Args:
        source: ``"tag"`` (each photo posed from the tag, intrinsics from camera.json) or ``"sfm"``
            (structure-from-motion over every photo, :mod:`toolkit.calibration.sfm`, aligned to the
            tag's frame where the tag is seen: :mod:`toolkit.calibration.sfm_align`).
        max_size: the photos' longer side for SfM's features; matcher: ``"auto"``, ``"exhaustive"``
            or ``"sequential"``; camera_model: the shared camera's COLMAP model (``"OPENCV"``,
            ``"SIMPLE_RADIAL"``, ``"RADIAL"``).
        align: ``"corners"`` (the tag's corners triangulated in the reconstruction onto the tag's
            known corners) or ``"centres"`` (SfM camera centres onto the tag-posed ones).

    Example:
        >>> PoseSettings(source="colmap")
        Traceback (most recent call last):
        ...
        ValueError: poses must be 'tag' or 'sfm', got 'colmap'
    """

    source: str = "tag"
    max_size: int = 1024
    matcher: str = "auto"
    camera_model: str = "OPENCV"
    align: str = "corners"

    def __post_init__(self):
        for name, value, allowed in (("poses", self.source, ("tag", "sfm")),
                                     ("matcher", self.matcher, ("auto", "exhaustive", "sequential")),
                                     ("camera_model", self.camera_model, ("OPENCV", "SIMPLE_RADIAL", "RADIAL")),
                                     ("align", self.align, ("corners", "centres"))):
            if value not in allowed:
                raise ValueError(f"{name} must be {' or '.join(repr(a) for a in allowed)}, got {value!r}")
        check_int_at_least("max_size", self.max_size, 64)


@dataclass(frozen=True)
class PhotoCamera:
    """A calibrated camera as a capture uses it: ``K`` (3, 3) float64 (toolkit convention),
    ``dist`` (OpenCV coefficients, flat float64), ``size`` ``(W, H)`` of the photos it describes, and
    ``rms_px`` (its calibration's reprojection RMS per corner at that size: the corner noise the
    tag-pose bar starts from; None when the camera does not record it)."""

    K: np.ndarray
    dist: np.ndarray
    size: tuple
    rms_px: float | None = None


def photo_camera(camera) -> PhotoCamera:
    """The :class:`PhotoCamera` of a camera dict (``K``, ``dist``, ``image_size``) or camera.json path.

    Example:
        >>> photo_camera({"K": np.eye(3), "dist": [0.1, 0, 0, 0, 0], "image_size": (64, 48)}).size
        (64, 48)
        >>> photo_camera({"K": np.eye(3)})
        Traceback (most recent call last):
        ...
        ValueError: camera must be a camera.json path or a dict with K, dist and image_size (missing dist, image_size)
    """
    if isinstance(camera, (str, os.PathLike)):
        camera = load_camera(camera)
    check_dict("camera", camera, ("K", "dist", "image_size"), what="a camera.json path or a dict")
    rms = camera.get("rms_px")
    return PhotoCamera(K=np.asarray(camera["K"], dtype=np.float64),
                       dist=np.asarray(camera["dist"], dtype=np.float64).reshape(-1),
                       size=tuple(int(v) for v in camera["image_size"]),
                       rms_px=float(rms) if isinstance(rms, (int, float)) and np.isfinite(rms) and rms > 0 else None)
