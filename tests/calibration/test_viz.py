"""pyvista scenes: offscreen PNGs of frustums, images, rays, points and a tag; ``toolkit show``."""

from __future__ import annotations

import argparse

import numpy as np
import pytest

pv = pytest.importorskip("pyvista", reason="pyvista is not installed")

from toolkit.cameras import orbit_poses  # noqa: E402
from toolkit.viz import build_scene, frustum_corners, save_scene_png  # noqa: E402


def _png(path):
    import imageio.v3 as iio

    return iio.imread(path)


def test_frustum_corners_follow_opencv_axes():
    K = np.array([[50.0, 0, 40], [0, 50, 30], [0, 0, 1]])
    c2w = orbit_poses(1, 4.0, 30.0).double().numpy()
    corners = frustum_corners(c2w, K, 60, 80, depth=2.0)[0]
    centre = corners.mean(0)
    # the frustum's far face is 2 units along the camera's +z, which points at the origin
    assert np.allclose((centre - c2w[0, :3, 3]) @ c2w[0, :3, 2], 2.0)
    # image top (v = 0) is towards world up (camera -y)
    assert corners[0, 2] > corners[3, 2]


def test_scene_png_has_content(tmp_path):
    K = np.array([[30.0, 0, 16], [0, 30, 12], [0, 0, 1]])
    c2w = orbit_poses(6, 3.0, 30.0).numpy()
    images = np.random.default_rng(0).integers(0, 255, (6, 24, 32, 3), dtype=np.uint8)
    o = np.repeat(c2w[:2, :3, 3], 3, axis=0)
    d = -o / np.linalg.norm(o, axis=1, keepdims=True)
    pts = (o[:, None] + np.linspace(1, 4, 5)[None, :, None] * d[:, None]).reshape(-1, 3)
    tag = np.array([[-0.3, 0.3, 0], [0.3, 0.3, 0], [0.3, -0.3, 0], [-0.3, -0.3, 0]])
    out = save_scene_png(tmp_path / "scene.png", c2ws=c2w, K=K, height=24, width=32, images=images, ray_origins=o,
                         ray_dirs=d, points=pts, tag_corners=tag, window_size=(320, 240))
    img = _png(out)
    assert img.shape[:2] == (240, 320)
    assert (img[..., :3] < 200).any(axis=-1).mean() > 0.01  # something was drawn on the white background


def test_bad_scene_inputs():
    K = np.eye(3)
    with pytest.raises(ValueError, match="c2ws"):
        build_scene(np.eye(3), K, 4, 4, off_screen=True)
    with pytest.raises(ValueError, match="images"):
        build_scene(np.eye(4)[None], K, 4, 4, images=np.zeros((2, 4, 4, 3)), off_screen=True)
    with pytest.raises(ValueError, match="ray_origins and ray_dirs"):
        build_scene(np.eye(4)[None], K, 4, 4, ray_origins=np.zeros((1, 3)), off_screen=True)


def test_show_command_on_a_capture(tmp_path):
    from calibration_fixtures import TAG_SIZE, calibrated_camera, object_set
    from toolkit.calibration.capture import capture_dataset, save_dataset, save_report
    from toolkit.calibration.commands import register, report_path_for

    data, report = capture_dataset(object_set()["paths"][:8], calibrated_camera(), tag_size=TAG_SIZE, width=96,
                                   n_test=4, min_frames=1)
    p = tmp_path / "dataset.npz"
    save_dataset(p, data)
    save_report(report_path_for(str(p)), report)
    parser = argparse.ArgumentParser()
    register(parser.add_subparsers(dest="command"))
    out = tmp_path / "view.png"
    args = parser.parse_args(["show", str(p), "--out", str(out), "--rays", "8", "--points", "4", "--window", "320,240"])
    assert args.func(args) == 0
    assert _png(out).shape[:2] == (240, 320)


def test_show_command_on_lego(tmp_path):
    import os
    from pathlib import Path

    from toolkit.calibration.commands import register

    root = Path(os.environ.get("TOOLKIT_DATA") or Path(__file__).resolve().parents[3] / "shared" / "data")
    lego = root / "lego_200x200.npz"
    if not lego.is_file():
        pytest.skip(f"real data {lego} not found (set TOOLKIT_DATA to the folder holding lego_200x200.npz)")
    parser = argparse.ArgumentParser()
    register(parser.add_subparsers(dest="command"))
    out = tmp_path / "lego.png"
    args = parser.parse_args(["show", str(lego), "--out", str(out), "--rays", "16", "--points",
                              "6", "--window", "320,240"])
    assert args.func(args) == 0
    assert _png(out).shape[:2] == (240, 320)


def test_far_points_do_not_zoom_the_view_out():
    """The view frames the cameras, the box and the tag; a few far SfM points are drawn but not framed."""
    K = np.array([[20.0, 0, 8], [0, 20, 6], [0, 0, 1]])
    c2ws = orbit_poses(6, 3.0).numpy()
    near_pts = np.random.default_rng(0).uniform(-1, 1, (200, 3))
    views = []
    for pts in (near_pts, np.concatenate([near_pts, [[200.0, 200, 200], [-300, 50, 10]]])):
        pl = build_scene(c2ws, K, 12, 16, off_screen=True, window_size=(64, 48), points=pts, aabb=[-1, -1, -1, 1, 1, 1])
        pl.screenshot(return_img=True)  # the first render must keep the framing
        views.append(np.asarray(pl.camera_position[0]))
        pl.close()
    assert np.allclose(views[0], views[1])
    assert np.linalg.norm(views[0]) < 30  # a few radii of the cameras' ring, not hundreds
