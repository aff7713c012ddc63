"""Turn photos of an object beside an ArUco tag into a CS180-layout NeRF dataset plus a report.

:func:`capture_dataset` runs the phases, one function each, in their modules:

1. the argument checks: the settings groups of :mod:`.capture_settings` (:class:`TagSettings`,
   :class:`ImageSettings`, :class:`SplitSettings`) and the camera (:func:`photo_camera`);
2. detection: the tag in every photo, the photos of one size (:func:`~.capture_poses.detect_photos`);
3. poses: per photo the tag's pose (IPPE_SQUARE + LM; with a ``board``, from every visible tag of
   the sheet: :func:`~toolkit.calibration.poses.solve_board_pose`) inverted to camera-to-world
   (OpenCV axes, world = the tag's frame: origin at its centre, z out of the paper; with a board,
   the board's frame), the poses that cannot be right dropped (:func:`~.capture_poses.pose_frames`);
4. flip repair: IPPE's mirrored solution where it agrees with the neighbours (:func:`~.capture_poses.repair_flips`);
5. images: downscale, undistort by the forward map into a new pinhole K (``alpha`` 0: no black
   pixel), resize to the requested width, K following (:func:`~.capture_images.package_images`);
6. splits and box: train/val, the angular coverage, the scene box (:func:`scene_box`) with near/far
   that fit it, a test orbit (:func:`~.capture_scene.lay_out_scene`), and the photos' agreement on
   the floor (:func:`~toolkit.calibration.consistency.exposure_check`);
7. warnings (:func:`~.capture_report.capture_warnings`);
8. the dataset's arrays and the report (:func:`~.capture_report.dataset_arrays`,
   :func:`~.capture_report.capture_report`).

With ``calibration_photos`` (``--refine-intrinsics``), phase 3 runs twice: the camera's intrinsics are
refined over the calibration photos and the first poses' tags in between
(:func:`~.refine_intrinsics.refine_capture_camera`), and the photos posed again with them.

A video (:func:`capture_video`) first becomes photos: its sharpest frame of each window, upright,
written as JPEGs in video order (:func:`~toolkit.calibration.video.extract_frames`); the report's
``video`` entry lists them.

The npz keys: ``images_train`` (N, H, W, 3) uint8, ``c2ws_train`` (N, 4, 4) float32,
``images_val``, ``c2ws_val``, ``c2ws_test`` (M, 4, 4), ``focal`` (fx at the packaged resolution),
and the optional ``K`` (3, 3) float32 (toolkit pixel convention, centres at +0.5), ``near``,
``far`` (float32 scalars), ``aabb`` (6 float32: ``[xmin, ymin, zmin, xmax, ymax, zmax]``, world units),
``background_model`` (``"room"``: outside the box, a contracted 3D room whose rays going down end
on the floor z = 0; see :class:`toolkit.fields.ContractedBackground`), ``view_dependence``
(``False``: models train diffuse colour; ``--set view_sh_degree=2`` still turns the fast model's
view grid on), ``grid_lr_scale`` (0.3: the fast model's lr relative to its preset's; ``--set
grid_lr_scale=1`` restores it).
"""

from __future__ import annotations

import json
import os
import time
from dataclasses import replace

import numpy as np

from .._atomic import atomic_path
from .._checks import check_dict, check_not_empty
from .capture_images import package_images
from .capture_poses import detect_photos, pose_frames, repair_flips
from .capture_report import GL_FLIP, CaptureParts, capture_report, capture_warnings, dataset_arrays
from .capture_scene import coverage, lay_out_scene, near_far, scene_box, split_indices
from .camera_io import load_camera
from .capture_settings import ImageSettings, PoseSettings, SplitSettings, TagSettings, photo_camera
from .capture_sfm import TAGLESS_WORLD, clip_box_to_points, sfm_layout_split, sfm_poses, sfm_report_entry
from .consistency import exposure_check
from .photos import list_images
from .poses import pose_outliers
from .refine_intrinsics import refine_capture_camera
from .video import DEFAULT_MAX_FRAMES, extracted_frames, frames_dir_for

__all__ = ["capture_dataset", "capture_with_settings", "capture_from_sfm", "capture_video", "frames_dir_for",
           "TagSettings", "ImageSettings", "SplitSettings", "PoseSettings",
           "save_dataset", "save_report",
           # re-exported from the phases' modules (.capture_scene, .poses, .capture_report)
           "coverage", "near_far", "scene_box", "split_indices", "pose_outliers", "GL_FLIP"]


def capture_dataset(
    photos,
    camera,
    tag_size: float,
    tag_id: int = 0,
    width: int | None = 200,
    dictionary: str = "DICT_4X4_50",
    val_fraction: float = 0.1,
    n_test: int = 60,
    crop_valid: bool = True,
    center=(0.0, 0.0, 0.0),
    object_radius: float | None = None,
    max_error_px: float | None = None,
    max_side: int | None = 2000,
    min_sharpness: float = 0.1,
    min_frames: int = 20,
    fix_flips: bool = True,
    progress: bool = False,
    alpha: float | None = None,
    undistort_images: bool = True,
    max_error_frac: float | None = None,
    view_fraction: float = 0.8,
    oversample: float = 8.0,
    board: dict | None = None,
    calibration_photos=None,
) -> tuple:
    """Build a CS180-layout dataset from object photos (see the module docstring for the keys).

    Args:
        photos: files and/or folders of photos, in capture order (sorted by name within a folder).
        camera: a camera dict (from :func:`toolkit.calibration.load_camera` or ``calibrate_photos``)
            or the path of a camera.json. Photos of another resolution with the same aspect ratio
            use K scaled to theirs.
        progress: show a progress bar over the photos' detection.
        calibration_photos: the photos ``camera`` was calibrated from (files and/or folders): its
            intrinsics are refined over them and the object photos' tags in one bundle adjustment
            and the photos posed again with the result (``toolkit capture --refine-intrinsics``;
            :func:`~toolkit.calibration.refine_intrinsics.refine_capture_camera`). None: camera as given.
        The others are the fields of the settings groups, documented there: :class:`TagSettings`
        (``tag_size``, ``tag_id``, ``dictionary``, ``board``, ``max_side``, ``min_sharpness``,
        ``max_error_px``, ``max_error_frac``, ``fix_flips``), :class:`ImageSettings` (``width``,
        ``crop_valid``, ``alpha``, ``undistort_images``, ``oversample``) and :class:`SplitSettings`
        (``val_fraction``, ``n_test``, ``center``, ``object_radius``, ``view_fraction``, ``min_frames``);
        :func:`capture_with_settings` takes the groups themselves.

    Returns:
        ``(data, report)``: ``data`` the npz arrays (dict), ``report`` a JSON-ready dict.

    Raises:
        ValueError: bad arguments, no photos, or no usable photo (with every photo's reason).

    Example:
        >>> cam = {"K": np.eye(3), "dist": np.zeros(5), "image_size": (64, 48)}
        >>> capture_dataset([], cam, tag_size=0.05)
        Traceback (most recent call last):
        ...
        ValueError: photos: no image files given
    """
    tag = TagSettings(tag_size=tag_size, tag_id=tag_id, dictionary=dictionary, board=board, max_side=max_side,
                      min_sharpness=min_sharpness, max_error_px=max_error_px, max_error_frac=max_error_frac,
                      fix_flips=fix_flips)
    image = ImageSettings(width=width, crop_valid=crop_valid, alpha=alpha, undistort_images=undistort_images,
                          oversample=oversample)
    split = SplitSettings(val_fraction=val_fraction, n_test=n_test, center=center, object_radius=object_radius,
                          view_fraction=view_fraction, min_frames=min_frames)
    return capture_with_settings(photos, camera, tag, image, split, progress=progress,
                                 calibration_photos=calibration_photos)


def _refined(camera: dict, calibration_photos, detected, tag: TagSettings, progress: bool) -> tuple:
    """``(detected, posed, report entry)``: the photos posed again with the intrinsics refined over
    the calibration photos and the first poses' tags; the entry gains the re-posed tags' RMS."""
    posed = pose_frames(detected, tag)
    cam, entry = refine_capture_camera(camera, calibration_photos, detected, posed.frames, tag, progress=progress)
    detected = replace(detected, camera=cam)
    reposed = pose_frames(detected, tag)
    scale = float(camera["image_size"][0]) / float(detected.size[0])
    entry.update(object_tag_rms_after_px=round(float(np.sqrt(np.mean([(scale * f.pose.error_px) ** 2
                                                                       for f in reposed.frames]))), 4),
                 n_frames_before=len(posed.frames), n_frames_after=len(reposed.frames))
    return detected, reposed, entry


def capture_with_settings(photos, camera, tag: TagSettings, image: ImageSettings = ImageSettings(),
                          split: SplitSettings = SplitSettings(), progress: bool = False,
                          poses: PoseSettings = PoseSettings(), calibration_photos=None) -> tuple:
    """:func:`capture_dataset` with its settings in their groups: ``(data, report)``. With
    ``poses.source == "sfm"`` the poses and the camera come from structure-from-motion
    (:func:`capture_from_sfm`); with ``calibration_photos`` the tag path refines the camera over
    them and the object photos' tags first (:mod:`~toolkit.calibration.refine_intrinsics`).

    Example:
        >>> cam = {"K": np.eye(3), "dist": np.zeros(5), "image_size": (64, 48)}
        >>> capture_with_settings([], cam, TagSettings(tag_size=0.05), ImageSettings(width=100))
        Traceback (most recent call last):
        ...
        ValueError: photos: no image files given
    """
    started = time.perf_counter()
    raw_camera = load_camera(camera) if isinstance(camera, (str, os.PathLike)) else camera
    camera = photo_camera(raw_camera)
    paths = check_not_empty("photos", list_images(photos), "no image files given")
    if poses.source == "sfm":
        if calibration_photos is not None:
            raise ValueError("--refine-intrinsics refines the tag path's camera; --poses sfm refines its own "
                             "in the bundle adjustment: give one of them")
        return capture_from_sfm(paths, camera, tag, image, split, poses, progress, started)
    if not tag.can_pose:
        raise ValueError("no tag size (the tag's side in metres) and no board: the tag cannot pose the photos "
                         "(a tagless capture takes its poses from structure-from-motion: --poses sfm)")
    detected = detect_photos(paths, camera, tag, progress=progress)
    refined = None
    if calibration_photos is not None:
        detected, posed, refined = _refined(raw_camera, calibration_photos, detected, tag, progress)
    else:
        posed = pose_frames(detected, tag)
    posed = repair_flips(posed, tag, detected.camera)
    images = package_images(posed.frames, detected.camera, image)
    layout = lay_out_scene(np.stack([f.pose.c2w for f in posed.frames]), images.K, *images.size, split)
    agreement = exposure_check(images.images, layout.c2ws, images.K, layout.box["aabb"])
    parts = CaptureParts(detected=detected, posed=posed, images=images, layout=layout, agreement=agreement)
    warnings = capture_warnings(parts, split.min_frames)
    report = capture_report(parts, tag, split, warnings, started)
    if refined is not None:
        report["refined_intrinsics"] = refined
    return dataset_arrays(parts), report


def capture_from_sfm(paths, camera, tag: TagSettings, image: ImageSettings, split: SplitSettings,
                     poses: PoseSettings, progress: bool, started: float) -> tuple:
    """The capture with poses and camera from structure-from-motion aligned to the tag's frame
    (:func:`~toolkit.calibration.capture_sfm.sfm_poses`); the images undistorted with the SfM camera,
    the val photos the tag capture's, the sparse points (tag frame) in ``points_xyz`` / ``points_rgb``,
    and the report's ``sfm`` entry (registration, reprojection error, tag-vs-SfM disagreement).
    When no photo has a usable tag the capture is tagless: the world from the reconstruction alone
    (:func:`~toolkit.calibration.sfm_frame.tagless_frame`, unit: the median camera distance = 1),
    the box clipped to the sparse points, and the report says so (``tagless``, ``unit``).
    ``started``: the ``time.perf_counter()`` the capture began at.

    Example:
        >>> cam = {"K": np.eye(3), "dist": np.zeros(5), "image_size": (64, 48)}
        >>> capture_with_settings([], cam, TagSettings(tag_size=0.05), poses=PoseSettings(source="sfm"))
        Traceback (most recent call last):
        ...
        ValueError: photos: no image files given
    """
    sp = sfm_poses(paths, camera, tag, poses, progress=progress)
    images = package_images(sp.posed.frames, sp.recon.camera, image)
    layout = lay_out_scene(np.stack([f.pose.c2w for f in sp.posed.frames]), images.K, *images.size, split)
    layout = sfm_layout_split(layout, sp, split.val_fraction)
    if sp.tagless:
        layout = _tagless_layout(layout, sp, split)
    agreement = exposure_check(images.images, layout.c2ws, images.K, layout.box["aabb"])
    parts = CaptureParts(detected=sp.detected, posed=sp.posed, images=images, layout=layout, agreement=agreement)
    warnings = capture_warnings(parts, split.min_frames)
    if sp.tagless and not tag.can_pose:
        seen = sum(1 for r in sp.detected.records if r["detections"])
        if seen:
            warnings.append(f"tag {tag.tag_id} seen in {seen} photo(s), but no tag size was given: the world's "
                            f"scale and frame come from the reconstruction alone (give --tag-size for metres)")
    flagged = sp.check["flagged"]
    if flagged:
        b = sp.check["bound"]
        warnings.append(f"{len(flagged)} frame(s) whose tag and SfM poses disagree by more than {b['rotation_deg']:g} deg "
                        f"or {1000 * b['position_m']:g} mm: {', '.join(flagged[:5])} (the SfM pose is used)")
    data = dataset_arrays(parts)
    data["points_xyz"] = sp.similarity(sp.recon.points_xyz).astype(np.float32)
    data["points_rgb"] = sp.recon.points_rgb.astype(np.uint8)
    report = capture_report(parts, tag, split, warnings, started)
    report["poses"] = "sfm"
    report["sfm"] = sfm_report_entry(sp)
    report["tagless"] = sp.tagless
    report["unit"] = sp.frame["unit"] if sp.tagless else "metres"
    if sp.tagless:
        report["conventions"]["world"] = TAGLESS_WORLD
        report["tag"] = {**report["tag"], "found": False}
    for fr in report["frames"]:
        fr["tag_vs_sfm"] = sp.check["per_frame"].get(fr["file"])
    return data, report


def capture_video(video, camera, frames_dir, max_frames: int = DEFAULT_MAX_FRAMES, progress: bool = False,
                  **groups) -> tuple:
    """:func:`capture_with_settings` of a video: the sharpest frame of each window, upright, written to
    ``frames_dir`` as JPEGs in video order (:func:`~toolkit.calibration.video.extract_frames`, at
    most ``max_frames``), then captured like photos (``groups``: :func:`capture_with_settings`'s
    ``tag``, ``image``, ``split``, ``poses``, ``calibration_photos``).

    ``frames_dir`` is filled only when the capture succeeds (the frames are extracted beside it
    first); a folder of an earlier extraction is replaced, any other content refused. The report
    gains ``video`` (:meth:`~toolkit.calibration.video.VideoFrames.report`: the kept frames in
    order, their source index, time and sharpness, the rotation applied).

    Returns:
        ``(data, report)`` as :func:`capture_with_settings`.

    Raises:
        ValueError: a bad ``frames_dir``, an unreadable video, or what :func:`capture_with_settings` raises;
        ImportError: PyAV is not installed (how to install it).

    Example:
        >>> import tempfile
        >>> d = tempfile.mkdtemp(); _ = open(os.path.join(d, "notes.txt"), "w").write("mine")
        >>> capture_video("walk.mp4", None, d, tag=TagSettings(tag_size=0.1))
        Traceback (most recent call last):
        ...
        ValueError: frames folder '...' holds files that are not extracted frames (notes.txt): give another --frames-dir
    """
    with extracted_frames(video, frames_dir, max_frames=max_frames, progress=progress) as frames:
        data, report = capture_with_settings(frames.paths, camera, progress=progress, **groups)
    report["video"] = frames.report(video, frames_dir)
    return data, report


def _tagless_layout(layout, sp, split: SplitSettings):
    """A tagless layout's box clipped to the sparse points (world frame), near/far following it
    unless ``split.object_radius`` sets them."""
    box = clip_box_to_points(layout.box, sp.similarity(sp.recon.points_xyz), sp.recon.points_track, layout.c2ws)
    if split.object_radius is not None:
        return replace(layout, box=box)
    return replace(layout, box=box, near=box["near"], far=box["far"])


def save_dataset(path: str | os.PathLike, data: dict) -> None:
    """Write the dataset arrays as an npz (compressed).

    Example:
        >>> import tempfile
        >>> p = os.path.join(tempfile.mkdtemp(), "d.npz")
        >>> save_dataset(p, {"focal": np.float32(100.0)})
        >>> float(np.load(p)["focal"])
        100.0
    """
    check_dict("data", data, ("focal",), what="a dict of arrays")
    with atomic_path(path) as tmp, open(tmp, "wb") as fh:  # never half a dataset
        np.savez_compressed(fh, **data)


def save_report(path: str | os.PathLike, report: dict) -> None:
    """Write the capture report as indented JSON.

    Example:
        >>> import tempfile
        >>> p = os.path.join(tempfile.mkdtemp(), "r.json")
        >>> save_report(p, {"warnings": []}); json.load(open(p))
        {'warnings': []}
    """
    os.makedirs(os.path.dirname(os.path.abspath(os.fspath(path))), exist_ok=True)
    with atomic_path(path) as tmp, open(tmp, "w") as f:
        json.dump(report, f, indent=2)
