"""Tag poses against ground truth: IPPE_SQUARE + LM, w2c -> c2w, flips and outliers."""

from __future__ import annotations

import numpy as np
import pytest

from calibration_fixtures import TAG_SIZE, calibrated_camera, camera_distance, object_set
from toolkit.calibration import synthetic as S
from toolkit.calibration.board import tag_object_points
from toolkit.calibration.capture import pose_outliers
from toolkit.calibration.detection import detect_tags
from toolkit.calibration.poses import reprojection_errors, rotation_error_deg, solve_tag_pose, w2c_to_c2w


def _solve_all(K, dist):
    o = object_set()
    out = []
    for img in o["images"]:
        d = detect_tags(img)
        assert d and d[0].tag_id == 0
        out.append(solve_tag_pose(d[0].corners, K, dist, TAG_SIZE))
    return o, out


@pytest.mark.parametrize("which", ["ground-truth camera", "calibrated camera"])
def test_poses_match_ground_truth(which):
    if which == "ground-truth camera":
        o = object_set()
        K, dist = o["K"], o["dist"]
    else:
        cam = calibrated_camera()
        K, dist = np.array(cam["K"]), np.array(cam["dist"])
    o, poses = _solve_all(K, dist)
    c2w = np.stack([p.c2w for p in poses])
    rot = rotation_error_deg(c2w, o["c2w"])
    trans = np.linalg.norm(c2w[:, :3, 3] - o["c2w"][:, :3, 3], axis=1) / camera_distance(o["c2w"])
    assert rot.max() < 0.5, rot.max()
    assert trans.max() < 0.01, trans.max()
    assert max(p.error_px for p in poses) < 0.3
    # OpenCV axes: every camera's +z looks towards the tag, cameras are above the paper
    to_tag = -c2w[:, :3, 3] / np.linalg.norm(c2w[:, :3, 3], axis=1, keepdims=True)
    assert (np.einsum("ni,ni->n", c2w[:, :3, 2], to_tag) > 0.8).all()
    assert (c2w[:, 2, 3] > 0).all()


def test_exact_corners_give_exact_pose_and_ippe_alternative():
    K = np.array([[500.0, 0, 320], [0, 500, 240], [0, 0, 1]])
    dist = np.array([-0.1, 0.02, 0.001, 0.0, 0.0])
    c2w = S.random_poses(1, seed=4)[0]
    uv = S.project_points(tag_object_points(0.05), K, dist, c2w)
    pose = solve_tag_pose(uv, K, dist, 0.05)
    assert np.allclose(pose.c2w, c2w, atol=1e-6)
    assert np.allclose(pose.w2c @ pose.c2w, np.eye(4), atol=1e-9)
    assert pose.error_px < 1e-6 and reprojection_errors(tag_object_points(0.05), uv, K, dist, pose.w2c).max() < 1e-6
    assert pose.alt_c2w is not None and pose.ambiguity < 0.5


def test_w2c_to_c2w_and_rotation_error():
    c2w = S.random_poses(5, seed=1)
    w2c = np.linalg.inv(c2w)
    assert np.allclose(w2c_to_c2w(w2c), c2w, atol=1e-12)
    assert np.allclose(rotation_error_deg(c2w, c2w), 0, atol=1e-5)
    flipped = c2w[0].copy()
    flipped[:3, :3] = flipped[:3, :3] @ np.diag([1.0, -1.0, -1.0])
    assert abs(float(rotation_error_deg(c2w[0], flipped)) - 180.0) < 1e-3


def test_flipped_frame_is_flagged():
    o = object_set()
    c = o["c2w"].copy()
    c[7, :3, :3] = c[7, :3, :3] @ np.diag([1.0, -1.0, -1.0])
    assert [i for i, _ in pose_outliers(c)] == [7]
    assert pose_outliers(o["c2w"]) == []


def test_bad_pose_inputs():
    K = np.eye(3)
    with pytest.raises(ValueError, match="corners"):
        solve_tag_pose(np.zeros((3, 2)), K, np.zeros(5), 0.05)
    with pytest.raises(ValueError, match="tag_size"):
        solve_tag_pose(np.zeros((4, 2)), K, np.zeros(5), 0.0)
    with pytest.raises(ValueError, match="dist"):
        solve_tag_pose(np.zeros((4, 2)), K, np.zeros(3), 0.05)
    with pytest.raises(ValueError, match="K"):
        solve_tag_pose(np.zeros((4, 2)), np.eye(4), np.zeros(5), 0.05)


def test_flipped_ippe_solution_is_corrected():
    """Swap one frame's IPPE solutions (the flip a small/frontal tag produces): the sequence check
    flags it and correct_flips restores the right pose."""
    from toolkit.calibration.poses import TagPose, correct_flips

    o = object_set()
    corners = [detect_tags(img)[0].corners for img in o["images"]]
    poses = [solve_tag_pose(c, o["K"], o["dist"], TAG_SIZE) for c in corners]
    p = poses[9]
    assert p.alt_c2w is not None
    poses[9] = TagPose(np.linalg.inv(p.alt_c2w), p.alt_c2w, p.alt_error_px, p.error_px, p.c2w)
    assert rotation_error_deg(poses[9].c2w, o["c2w"][9]) > 10  # really flipped
    assert 9 in [i for i, _ in pose_outliers(np.stack([q.c2w for q in poses]))]
    fixed, idx = correct_flips(poses, corners, o["K"], o["dist"], TAG_SIZE)
    assert idx == [9]
    assert rotation_error_deg(fixed[9].c2w, o["c2w"][9]) < 0.5


def test_board_pose_uses_every_visible_tag():
    """Poses from all tags of a sheet beat poses from one of its tags, against ground truth."""
    from calibration_fixtures import calibration_set
    from toolkit.calibration.board import load_board
    from toolkit.calibration.poses import solve_board_pose

    s = calibration_set()
    board = load_board(s["board"])
    board_rot, tag_rot, board_err = [], [], []
    for img, c2w in zip(s["images"], s["c2w"]):
        dets = [d for d in detect_tags(img) if d.tag_id in board]
        assert len(dets) >= 4
        pose = solve_board_pose(dets, board, s["K"], s["dist"])
        board_rot.append(float(rotation_error_deg(pose.c2w, c2w)))
        board_err.append(pose.error_px)
        # the same photo posed from its most central tag alone, carried into the board's frame
        one = dets[0]
        single = solve_board_pose([one], board, s["K"], s["dist"])
        tag_rot.append(float(rotation_error_deg(single.c2w, c2w)))
        assert single.alt_c2w is not None and pose.alt_c2w is None  # one tag leaves IPPE's mirror ambiguity
    assert max(board_rot) < 0.1, board_rot
    assert np.mean(board_rot) < 0.5 * np.mean(tag_rot), (np.mean(board_rot), np.mean(tag_rot))
    assert max(board_err) < 0.5


def test_board_pose_bad_input():
    from toolkit.calibration.board import grid_board
    from toolkit.calibration.detection import TagDetection
    from toolkit.calibration.poses import solve_board_pose

    with pytest.raises(ValueError, match="none of the board's tags"):
        solve_board_pose([TagDetection(9, np.zeros((4, 2)))], grid_board(2, 1, 0.04, 0.01), np.eye(3), np.zeros(5))
