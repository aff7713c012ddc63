"""From photos to a dataset: ArUco detection, camera calibration, tag poses, undistortion and
packaging into the CS180 npz layout (see ``docs/capture.md``).

Modules, by job: :mod:`.photos` (reading photos, detecting over folders), :mod:`.detection` (tags in
one image), :mod:`.board` (tag and board geometry), :mod:`.calibrate` (intrinsics), :mod:`.uncertainty`
(how well the photos pin them), :mod:`.camera_io` (camera.json), :mod:`.poses` (a camera's pose from a tag), :mod:`.undistort`, :mod:`.capture`
(packaging a dataset: the composition of its phases, :mod:`.capture_settings`, :mod:`.capture_poses`,
:mod:`.capture_images`, :mod:`.capture_scene`, :mod:`.capture_report`), :mod:`.video` (a video's
sharpest frames, upright, as a capture's input; PyAV, the ``video`` extra), :mod:`.synthetic`
(ground-truth test captures), :mod:`.commands` (the CLI).

Every step is a function you can call from your own code::

    from toolkit.calibration import (read_image, detect_tags, calibrate_photos, save_camera,
                                     load_camera, solve_tag_pose, capture_dataset, save_dataset)

Pixel convention everywhere: pixel centres at +0.5 (OpenCV's integer-centre coordinates are
converted right around the OpenCV/kornia calls). World frame of a capture: the tag's frame.
Poses: camera-to-world, OpenCV camera axes.

Example:
    >>> from toolkit.calibration import tag_object_points
    >>> tag_object_points(0.1).shape
    (4, 3)
"""

from .board import grid_board, infer_board, load_board, tag_object_points
from .calibrate import CalibrationResult, calibrate_camera, calibrate_photos, calibrate_video
from .camera_io import load_camera, save_camera
from .capture import capture_dataset, capture_video, capture_with_settings, coverage, near_far, pose_outliers, \
    save_dataset, save_report, split_indices
from .capture_settings import ImageSettings, SplitSettings, TagSettings
from .consistency import exposure_check, floor_agreement
from .detection import TagDetection, detect_tags, get_dictionary, identify_dictionary, refine_corners_edges, sharpness
from .photos import detect_in_photos, list_images, read_image
from .poses import TagPose, reprojection_errors, rotation_error_deg, solve_tag_pose, w2c_to_c2w
from .undistort import crop, resize, undistort, undistort_crop_resize, valid_box
from .video import extract_frames

__all__ = [
    "grid_board", "infer_board", "load_board", "tag_object_points",
    "CalibrationResult", "calibrate_camera", "calibrate_photos", "calibrate_video",
    "load_camera", "save_camera",
    "capture_dataset", "capture_video", "capture_with_settings", "coverage", "near_far", "pose_outliers", "save_dataset", "save_report",
    "split_indices", "TagSettings", "ImageSettings", "SplitSettings",
    "exposure_check", "floor_agreement",
    "TagDetection", "detect_tags", "get_dictionary", "identify_dictionary", "refine_corners_edges", "sharpness",
    "detect_in_photos", "list_images", "read_image",
    "TagPose", "reprojection_errors", "rotation_error_deg", "solve_tag_pose", "w2c_to_c2w",
    "crop", "resize", "undistort", "undistort_crop_resize", "valid_box",
    "extract_frames",
]
