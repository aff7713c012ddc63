"""``toolkit view`` / ``toolkit train --viewer`` / ``toolkit render --path`` as a user runs them, and the
camera path format both share (no browser needed here)."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from toolkit.camera_path import CameraPath, Keyframe, load_path, save_path
from toolkit.cameras import orbit_poses
from toolkit.cli import main
from toolkit.data.demo_scene import make_demo_dataset
from toolkit.errors import ToolkitError

from hostile_fixtures import TINY

REPO = Path(__file__).resolve().parents[2]


@pytest.fixture(scope="module")
def run(tmp_path_factory) -> Path:
    folder = tmp_path_factory.mktemp("viewcmd")
    make_demo_dataset(folder / "demo.npz", size=16, n_train=6, n_val=2, n_test=2)
    assert main(["train", str(folder / "demo.npz"), "--out", str(folder / "run"), "--steps", "20", "--val-every", "20",
                 *TINY]) == 0
    return folder / "run"


def test_import_toolkit_and_its_parser_do_not_import_viser():
    code = "import sys, toolkit, toolkit.cli; toolkit.cli.build_parser(); print('viser' in sys.modules)"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True, cwd=REPO)
    assert out.stdout.strip() == "False"


def test_view_without_viser_says_how_to_install(run, monkeypatch, capsys):
    monkeypatch.setitem(sys.modules, "viser", None)
    assert main(["view", str(run), "--seconds", "0"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "pip install 'toolkit[viewer]'" in err[0]


def test_view_refuses_a_missing_target(tmp_path, capsys):
    assert main(["view", str(tmp_path / "nothing.npz"), "--seconds", "0"]) == 2
    assert "no such file or folder" in capsys.readouterr().err


def test_view_serves_a_dataset_then_exits(run, capsys):
    pytest.importorskip("viser")
    assert main(["view", str(run.parent / "demo.npz"), "--port", "0", "--seconds", "0.2"]) == 0
    out = capsys.readouterr().out
    assert out.startswith("viewer: http://127.0.0.1:") and "8 cameras" in out and "cameras only" in out


def test_view_export_writes_a_page_with_rendered_views(run, tmp_path, capsys):
    assert main(["view", str(run), "--export", str(tmp_path / "scene.html"), "--views", "2"]) == 0
    assert "8 cameras, 2 rendered views" in capsys.readouterr().out
    text = (tmp_path / "scene.html").read_text()
    assert text.count("data:image/png;base64,") >= 2 and "https://" not in text


def test_train_with_viewer_serves_then_stops_on_sigterm(tmp_path):
    """After the run the page stays up; SIGTERM (what a job manager sends; Ctrl-C likewise) ends it with status 0."""
    pytest.importorskip("viser")
    make_demo_dataset(tmp_path / "demo.npz", size=12, n_train=4, n_val=1, n_test=1)
    cmd = [sys.executable, "-m", "toolkit", "train", str(tmp_path / "demo.npz"), "--out", str(tmp_path / "run"), "--steps",
           "5", "--val-every", "5", "--viewer", "--viewer-port", "0", *TINY]
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=REPO)
    lines = []
    end = time.monotonic() + 120
    while time.monotonic() < end:
        line = proc.stdout.readline()
        lines.append(line)
        if "still at" in line or not line:
            break
    proc.send_signal(signal.SIGTERM)  # a background job (CI) ignores SIGINT; SIGTERM is handled the same way
    out, err = proc.communicate(timeout=30)
    text = "".join(lines) + out
    assert proc.returncode == 0, (text, err)
    assert "viewer: http://127.0.0.1:" in text and "stopped at step 5" in text and "still at" in text
    assert (tmp_path / "run" / "checkpoint.pt").is_file()


def test_render_follows_a_camera_path_through_its_keyframes(run, tmp_path, capsys):
    keys = [Keyframe(c.numpy(), 0.6) for c in orbit_poses(3, 4.0)]
    save_path(tmp_path / "p.json", CameraPath(keys, frames=5, fps=7))
    assert main(["render", str(run / "checkpoint.pt"), "--path", str(tmp_path / "p.json"), "--out", str(tmp_path / "r"),
                 "--quiet"]) == 0
    assert "5 frames" in capsys.readouterr().out
    assert sorted(os.listdir(tmp_path / "r" / "rgb"))[:5] == [f"{i:04d}.png" for i in range(5)]


def test_a_one_keyframe_path_renders_what_the_val_camera_sees(run, tmp_path):
    """The path's camera (fov -> K) is the dataset's own camera: the same image as the val render."""
    import imageio.v3 as iio

    from toolkit.data import load_dataset
    from toolkit.pipelines.render import model_from_checkpoint

    val = load_dataset(run.parent / "demo.npz").val.cameras
    c2w, K, H = val.c2w[0].double().numpy(), val.K[0].double().numpy(), val.height
    save_path(tmp_path / "v.json", CameraPath([Keyframe(c2w, 2 * np.arctan(0.5 * H / K[1, 1]))], frames=1))
    assert main(["render", str(run / "checkpoint.pt"), "--path", str(tmp_path / "v.json"), "--out", str(tmp_path / "r"),
                 "--quiet"]) == 0
    model, ckpt = model_from_checkpoint(run / "checkpoint.pt")
    ref = model.render_image(val, 0, ckpt["scene"]["near"], ckpt["scene"]["far"])["rgb"].numpy()
    got = iio.imread(tmp_path / "r" / "rgb" / "0000.png")[..., :3] / 255.0
    assert np.abs(got - ref).max() <= 1.0 / 255 + 1e-6


def test_camera_path_round_trips_and_passes_through_every_keyframe(tmp_path):
    poses = orbit_poses(4, 4.0, elevation_deg=20.0).numpy()
    path = CameraPath([Keyframe(p, 0.5 + 0.1 * i) for i, p in enumerate(poses)], frames=31, fps=10, loop=True)
    back = load_path(save_path(tmp_path / "p.json", path))
    assert (back.frames, back.fps, back.loop, len(back.keyframes)) == (31, 10, True, 4)
    c2w, fov = back.poses()
    R = c2w[:, :3, :3]
    assert np.abs(R.transpose(0, 2, 1) @ R - np.eye(3)).max() < 1e-9 and (np.linalg.det(R) > 0).all()
    for k in path.keyframes:  # every keyframe is on the path (to the frame spacing)
        d = np.linalg.norm(c2w[:, :3, 3] - k.c2w[:3, 3], axis=1)
        assert d.min() < 0.6, d.min()
    assert np.allclose(c2w[0], poses[0]) and np.allclose(c2w[-1], poses[0])  # a loop ends where it began
    assert fov.min() >= 0.5 - 1e-9 and fov.max() <= 0.8 + 1e-9


@pytest.mark.parametrize("text, words", [
    ("not json", "not JSON"),
    ('{"keyframes": []}', "not a toolkit camera path"),
    ('{"format": "toolkit-camera-path", "keyframes": []}', "no keyframes"),
    ('{"format": "toolkit-camera-path", "keyframes": [{"c2w": [[1, 0], [0, 1]], "fov_y": 0.5}]}', "4x4"),
    ('{"format": "toolkit-camera-path", "keyframes": [{"c2w": [[2,0,0,0],[0,1,0,0],[0,0,1,0],[0,0,0,1]], "fov_y": 0.5}]}',
     "not a rotation"),
    ('{"format": "toolkit-camera-path", "keyframes": [{"c2w": [[1,0,0,0],[0,1,0,0],[0,0,1,0],[0,0,0,1]], "fov_y": 4}]}',
     "fov_y"),
    ('{"format": "toolkit-camera-path", "frames": 0, "keyframes": [{"c2w": [[1,0,0,0],[0,1,0,0],[0,0,1,0],[0,0,0,1]], '
     '"fov_y": 0.5}]}', "frames and fps"),
])
def test_a_bad_camera_path_is_refused_in_one_line(run, tmp_path, capsys, text, words):
    (tmp_path / "bad.json").write_text(text)
    with pytest.raises(ToolkitError, match=words):
        load_path(tmp_path / "bad.json")
    assert main(["render", str(run / "checkpoint.pt"), "--path", str(tmp_path / "bad.json"), "--out",
                 str(tmp_path / "r"), "--quiet"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and words in err[0]
    assert not (tmp_path / "r").exists()


def test_a_path_saved_by_the_viewer_is_the_file_render_reads(tmp_path):
    pytest.importorskip("viser")
    from types import SimpleNamespace

    from toolkit.viewer.content import ViewCamera, ViewContent
    from toolkit.viewer.server import Viewer

    cam = ViewCamera("train/0000", "train", orbit_poses(1, 4.0)[0].double().numpy(), np.array([[20.0, 0, 8], [0, 20, 8], [0, 0, 1]]),
                     16, 16)
    v = Viewer(ViewContent([cam]), port=0, path_file=tmp_path / "saved.json")
    try:
        client = SimpleNamespace(camera=SimpleNamespace(wxyz=np.array([1.0, 0, 0, 0]), position=np.array([0.0, 0, -4]),
                                                        fov=0.7, aspect=1.0))
        v.controls.add_keyframe(client)
        client.camera.position = np.array([1.0, 0, -4])
        v.controls.add_keyframe(client)
        saved = v.controls.save_path()
    finally:
        v.close()
    path = json.loads(saved.read_text())
    assert path["format"] == "toolkit-camera-path" and len(path["keyframes"]) == 2
    assert load_path(saved).poses()[0].shape == (60, 4, 4)
    assert np.allclose(np.array(path["keyframes"][1]["c2w"])[:3, 3], [1.0, 0, -4])


def test_a_mesh_and_a_point_cloud_from_files_join_the_scene(run, tmp_path, capsys):
    import pyvista as pv

    from toolkit.viewer.targets import load_geometry

    sphere = pv.Sphere(radius=0.5, theta_resolution=8, phi_resolution=8)
    sphere.save(tmp_path / "mesh.ply")
    cloud = pv.PolyData(np.random.default_rng(0).uniform(-1, 1, (50, 3)))
    cloud.point_data["RGB"] = np.full((50, 3), 200, np.uint8)
    cloud.save(tmp_path / "cloud.ply", texture="RGB")
    kind, (v, f, _) = load_geometry(tmp_path / "mesh.ply")
    assert kind == "mesh" and len(v) == sphere.n_points and f.shape == (sphere.triangulate().n_cells, 3)
    kind, (xyz, rgb) = load_geometry(tmp_path / "cloud.ply")
    assert kind == "points" and xyz.shape == (50, 3) and (rgb == 200).all()
    assert main(["view", str(run), "--mesh", str(tmp_path / "mesh.ply"), "--points", str(tmp_path / "cloud.ply"),
                 "--export", str(tmp_path / "p.html"), "--views", "1"]) == 0
    import re

    data = json.loads(re.search(r'<script type="application/json" id="scene-data">(.*?)</script>',
                                (tmp_path / "p.html").read_text(), re.S).group(1))
    assert data["mesh"]["faces"] == f.shape[0] and data["points"]["n"] == 50
    with pytest.raises(ToolkitError, match="no such mesh"):
        load_geometry(tmp_path / "missing.ply")
