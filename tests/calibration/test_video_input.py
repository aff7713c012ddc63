"""A video as the capture's input (``toolkit capture VIDEO.mp4``): the sharpest frame of each window
is kept, the display rotation is honoured, and the frames go through the photo path.

Videos are written here with PyAV (:func:`toolkit.calibration.video.write_video`), so the ground
truth is known: which frame of each window is the sharp one, and how the stored frames are turned.
The end-to-end test makes its video from every third of capture_mouse's object photos (480 x 640,
three frames per photo with Gaussian blurs of 0, 1.5 and 3 px) and calibrates from every fourth
calibration photo at the same size; it skips when the data is absent. Everything that reads or
writes a video skips when PyAV (the ``video`` extra) is not installed.
"""

from __future__ import annotations

import json
import os

import cv2
import numpy as np
import pytest

from conftest import data_dir
from toolkit.calibration import video as V
from toolkit.cli import main

MOUSE = data_dir() / "capture_mouse"


@pytest.fixture
def av():
    return pytest.importorskip("av", reason=V.INSTALL_HINT)


def _scene(h=96, w=128, seed=0) -> np.ndarray:
    """A textured picture (blocks of random colours, edges at every scale) that survives H.264."""
    rng = np.random.default_rng(seed)
    blocks = rng.integers(0, 256, (h // 8, w // 8, 3), dtype=np.uint8)
    img = cv2.resize(blocks, (w, h), interpolation=cv2.INTER_NEAREST)
    cv2.circle(img, (w // 3, h // 2), h // 5, (255, 255, 255), 2)
    return img


def run_cli(argv, capsys):
    capsys.readouterr()
    rc = main([str(a) for a in argv])
    cap = capsys.readouterr()
    return rc, cap.out, [line for line in cap.err.splitlines() if line.strip()]


# ------------------------------------------------------------------------------ the sharpest frame
def test_sharpest_frame_of_each_window_is_kept(av, tmp_path):
    window, n_windows = 3, 7
    frames, sharp = [], []
    for w in range(n_windows):
        img = _scene(seed=w)
        pos = w % window  # the sharp frame moves through the window
        sigmas = [2.0, 4.0, 1.2]
        sigmas.insert(pos, 0.0)
        sigmas = sigmas[:window]
        for s in sigmas:
            frames.append(cv2.GaussianBlur(img, (0, 0), s) if s else img)
        sharp.append(w * window + pos)
    frames.append(cv2.GaussianBlur(_scene(seed=99), (0, 0), 3.0))  # a last, shorter window of one frame
    V.write_video(tmp_path / "v.mp4", frames, fps=10)

    out = V.extract_frames(tmp_path / "v.mp4", tmp_path / "frames", max_frames=n_windows + 1)
    assert out.n_decoded == len(frames) and out.window == window
    assert out.indices == sharp + [len(frames) - 1]
    assert [os.path.basename(p) for p in out.paths] == sorted(os.listdir(tmp_path / "frames"))
    assert out.times_s[1] == pytest.approx(sharp[1] / 10)
    # the written frame is that frame: nearer to it than to any other frame of its window
    for w, (i, p) in enumerate(zip(sharp, out.paths)):
        kept = cv2.cvtColor(cv2.imread(p), cv2.COLOR_BGR2RGB).astype(np.float64)
        diffs = [np.abs(kept - frames[j]).mean() for j in range(w * window, (w + 1) * window)]
        assert int(np.argmin(diffs)) == i - w * window, diffs


@pytest.mark.parametrize("ext", [".mp4", ".mkv"])  # an mkv stream states no frame count: its packets are counted
def test_max_frames_bounds_the_count(av, tmp_path, ext):
    video = tmp_path / f"v{ext}"
    V.write_video(video, [_scene(seed=i % 3) for i in range(20)], fps=10)
    assert V.video_info(video)["n_frames"] == 20
    for max_frames, expected in ((20, 20), (6, 5), (1, 1)):  # windows of 1, 4 and 20 frames
        out = V.extract_frames(video, tmp_path / f"f{max_frames}", max_frames=max_frames)
        assert len(out.paths) == expected <= max_frames


def test_sharpest_in_windows_keeps_one_per_window():
    got = list(V.sharpest_in_windows([5, 1, 7, 2, 2, 9, 0], 3, score=float))
    assert [(i, f) for i, f, _ in got] == [(2, 7), (5, 9), (6, 0)]
    with pytest.raises(ValueError, match="window must be >= 1"):
        list(V.sharpest_in_windows([1], 0))


def test_laplacian_variance_orders_blur():
    img = _scene()
    scores = [V.laplacian_variance(cv2.GaussianBlur(img, (0, 0), s) if s else img) for s in (0, 1, 2, 4)]
    assert scores == sorted(scores, reverse=True) and scores[-1] < scores[0] / 10


# ------------------------------------------------------------------------------ the rotation
@pytest.mark.parametrize("rotation", [90, 180, -90])
def test_display_rotation_is_honoured(av, tmp_path, rotation):
    upright = _scene(h=96, w=64)  # portrait, as a phone held upright shows it
    upright[:16, :16] = (255, 0, 0)  # a red corner at the top left
    stored = V.rotate_upright(upright, -rotation)
    V.write_video(tmp_path / "v.mp4", [stored] * 3, fps=3, rotation_deg=rotation)
    assert V.video_info(tmp_path / "v.mp4")["stored_size"] == (stored.shape[1], stored.shape[0])

    out = V.extract_frames(tmp_path / "v.mp4", tmp_path / "frames", max_frames=1)
    frame = cv2.cvtColor(cv2.imread(out.paths[0]), cv2.COLOR_BGR2RGB)
    assert out.rotation_deg == rotation % 360 and out.size == (64, 96)
    upright_err = np.abs(frame.astype(np.float64) - upright).mean()
    assert upright_err < np.abs(frame.astype(np.float64) - np.rot90(upright, 2)).mean() / 3
    red = frame[:12, :12].reshape(-1, 3).mean(0)
    assert red[0] > 180 and red[1] < 80 and red[2] < 80


def test_rotate_upright_metadata_values():
    a = np.array([[1, 2], [3, 4], [5, 6]])  # 3 rows, 2 columns
    assert V.rotate_upright(a, 0) is a
    assert V.rotate_upright(a, 90).tolist() == [[2, 4, 6], [1, 3, 5]]  # counter-clockwise
    assert V.rotate_upright(a, -90).tolist() == [[5, 3, 1], [6, 4, 2]]  # clockwise: a portrait phone video
    assert V.rotate_upright(a, 270).tolist() == V.rotate_upright(a, -90).tolist()
    assert V.rotate_upright(a, 180).tolist() == [[6, 5], [4, 3], [2, 1]]
    with pytest.raises(ValueError, match="not a multiple of 90"):
        V.rotate_upright(a, 45)


# ------------------------------------------------------------------------------ the command's errors
def test_capture_refuses_bad_video_inputs(av, tmp_path, capsys):
    cam = tmp_path / "cam.json"
    cam.write_text(json.dumps({"K": [[50, 0, 32], [0, 50, 24], [0, 0, 1]], "dist": [0, 0, 0, 0, 0],
                               "image_size": [64, 48]}))
    video = tmp_path / "walk.mp4"
    V.write_video(video, [_scene()] * 2, fps=2)
    os.mkfifo(tmp_path / "pipe.mov")
    (tmp_path / "broken.mkv").write_bytes(b"not a video at all")
    busy = tmp_path / "busy"
    busy.mkdir()
    (busy / "notes.txt").write_text("mine")
    base = ["capture", "--camera", cam, "--tag-size", "0.1"]
    cases = [
        ([video, tmp_path / "more.jpg"], ["give one video alone", "2 inputs"]),
        ([tmp_path / "pipe.mov"], ["video", "pipe.mov", "named pipe"]),
        ([video, "--frames-dir", busy], ["--frames-dir", "not extracted frames (notes.txt)"]),
        ([video, "--frames-dir", cam], ["--frames-dir", "is a file"]),
        ([video, "--max-frames", "0"], ["--max-frames"]),
        ([tmp_path / "broken.mkv"], ["broken.mkv", "could not be read"]),
    ]
    for extra, words in cases:
        before = sorted(os.listdir(tmp_path))
        rc, out, err = run_cli([*base[:1], *extra, *base[1:], "--out", tmp_path / "d.npz", "--quiet"], capsys)
        assert rc == 2 and len(err) == 1 and err[0].startswith("error: "), (extra, rc, err)
        assert all(w in err[0] for w in words), (words, err[0])
        assert sorted(os.listdir(tmp_path)) == before, "a refused capture left files behind"
    assert os.listdir(busy) == ["notes.txt"]


def test_missing_backend_says_how_to_install(tmp_path, capsys, monkeypatch):
    import sys

    monkeypatch.setitem(sys.modules, "av", None)  # import av now raises ImportError
    (tmp_path / "walk.mp4").write_bytes(b"")
    rc, _, err = run_cli(["capture", tmp_path / "walk.mp4", "--camera", tmp_path / "c.json", "--tag-size", "0.1",
                          "--out", tmp_path / "d.npz"], capsys)
    assert rc == 2 and len(err) == 1 and 'pip install -e ".[video]"' in err[0], err
    assert sorted(os.listdir(tmp_path)) == ["walk.mp4"]


def test_frames_dir_is_only_for_a_video(tmp_path, capsys):
    (tmp_path / "photos").mkdir()
    rc, _, err = run_cli(["capture", tmp_path / "photos", "--camera", tmp_path / "c.json", "--tag-size", "0.1",
                          "--frames-dir", tmp_path / "f", "--out", tmp_path / "d.npz"], capsys)
    assert rc == 2 and len(err) == 1 and "--frames-dir is for a video input" in err[0], err


# ------------------------------------------------------------------------------ capture_mouse as a video
@pytest.fixture(scope="module")
def mouse_video(tmp_path_factory):
    pytest.importorskip("av", reason=V.INSTALL_HINT)
    if not (MOUSE / "calibration").is_dir() or not (MOUSE / "object").is_dir():
        pytest.skip(f"real data {MOUSE} not found (set TOOLKIT_DATA to the folder holding capture_mouse/)")
    from toolkit.calibration import calibrate_photos, list_images, read_image, save_camera

    d = tmp_path_factory.mktemp("mouse_video")
    (d / "calibration").mkdir()
    for p in list_images(str(MOUSE / "calibration"))[::4]:
        im = cv2.resize(read_image(p), (480, 640), interpolation=cv2.INTER_AREA)
        cv2.imwrite(str(d / "calibration" / os.path.basename(p)), cv2.cvtColor(im, cv2.COLOR_RGB2BGR),
                    [cv2.IMWRITE_JPEG_QUALITY, 95])
    save_camera(str(d / "camera.json"), calibrate_photos(str(d / "calibration"), tag_size=0.06, model="k1"))
    photos = list_images(str(MOUSE / "object"))[::3]
    sharpest = V.video_from_photos(photos, d / "mouse.mp4", width=480, rotation_deg=-90)  # stored sideways
    return {"dir": d, "video": d / "mouse.mp4", "camera": d / "camera.json", "n_photos": len(photos),
            "sharpest": sharpest}


@pytest.mark.slow  # a real capture end to end, as tests/calibration/test_calibration_capture_mouse.py
def test_capture_from_a_video(mouse_video, capsys):
    d = mouse_video["dir"]
    n = mouse_video["n_photos"]
    rc, out, err = run_cli(["capture", mouse_video["video"], "--camera", mouse_video["camera"], "--tag-size", "0.1",
                            "--width", "100", "--n-test", "4", "--max-frames", n, "--out", d / "data.npz", "--quiet"],
                           capsys)
    assert rc == 0, err
    report = json.loads((d / "data.report.json").read_text())
    video = report["video"]
    assert video["n_decoded"] == 3 * n and video["window"] == 3 and video["n_kept"] == n
    assert [f["index"] for f in video["frames"]] == mouse_video["sharpest"]
    assert video["rotation_deg"] == 270 and video["frame_size"] == [480, 640]
    assert sorted(os.listdir(d / "data.frames")) == [f["file"] for f in video["frames"]]
    # 18 photos; measured: 16 posed, the two skipped (IMG_4529, IMG_4532) are the photos the photo capture skips too
    assert report["n_frames"] >= 15, report["skipped"]
    assert f"{report['n_frames']} frame(s) used of {n}" in out and "data.frames" in out
    with np.load(d / "data.npz") as z:
        assert z["images_train"].shape[1:] == (133, 100, 3)
        assert len(z["images_train"]) + len(z["images_val"]) == report["n_frames"]


@pytest.mark.slow
def test_capture_again_replaces_the_frames(mouse_video, capsys):
    d = mouse_video["dir"]
    frames = d / "again.frames"
    frames.mkdir()
    (frames / "frame_999999.jpg").write_bytes(b"an older extraction's frame")
    rc, _, err = run_cli(["capture", mouse_video["video"], "--camera", mouse_video["camera"], "--tag-size", "0.1",
                          "--width", "100", "--n-test", "4", "--max-frames", "6", "--frames-dir", frames,
                          "--out", d / "again.npz", "--quiet"], capsys)
    assert rc == 0, err
    names = sorted(os.listdir(frames))
    assert len(names) == 6 and "frame_999999.jpg" not in names
    assert not [n for n in os.listdir(d) if n.startswith(".again.frames")], "the temporary folder was left"


# ------------------------------------------------------------------------------ calibration from a video
def test_calibrate_from_a_video(av, tmp_path, capsys):
    """``toolkit calibrate VIDEO``: the synthetic calibration set (known K) as a video stored sideways,
    three frames a photo of which two are blurred; the sharp frames are kept, turned upright, and the
    calibration meets the bars the photos themselves meet (tests/calibration/test_calibration_calibrate.py)."""
    from calibration_fixtures import BOARD_SPEC, calibration_set

    s = calibration_set()
    video = tmp_path / "sheet.mp4"
    sharpest = V.video_from_photos(s["paths"], video, width=s["width"], blur_sigmas=(2.5, 0.0, 1.5), rotation_deg=90)
    rc, out, err = run_cli(["calibrate", video, "--tag-size", BOARD_SPEC["marker_size"], "--max-frames",
                            len(s["paths"]), "--out", tmp_path / "camera.json", "--quiet"], capsys)
    assert rc == 0, err
    cam = json.loads((tmp_path / "camera.json").read_text())
    assert [f["index"] for f in cam["video"]["frames"]] == sharpest
    assert cam["video"]["rotation_deg"] == 90 and cam["image_size"] == [s["width"], s["height"]]
    assert sorted(os.listdir(tmp_path / "camera.frames")) == [f["file"] for f in cam["video"]["frames"]]
    assert len(cam["photos"]) == len(s["paths"]) and cam["skipped"] == []
    K, K_gt = np.array(cam["K"]), s["K"]
    assert abs(K[0, 0] / K_gt[0, 0] - 1) < 0.005 and abs(K[1, 1] / K_gt[1, 1] - 1) < 0.005, K
    assert abs(K[0, 2] - K_gt[0, 2]) < 2.0 and abs(K[1, 2] - K_gt[1, 2]) < 2.0, K
    assert cam["rms_px"] < 0.5
    assert "video" in out and "camera.frames" in out and "calibrated" in out


def test_calibrate_refuses_a_video_without_tags(av, tmp_path, capsys):
    """A video that shows no tag: one error line naming the cause, and no frames folder or camera left."""
    video = tmp_path / "walk.mp4"
    V.write_video(video, [_scene(seed=i) for i in range(4)], fps=2)
    rc, _, err = run_cli(["calibrate", video, "--tag-size", "0.04", "--out", tmp_path / "camera.json", "--quiet"],
                         capsys)
    assert rc == 2 and len(err) == 1 and "usable photo" in err[0], err
    assert sorted(os.listdir(tmp_path)) == ["walk.mp4"], "a failed calibration left files behind"
    rc, _, err = run_cli(["calibrate", video, tmp_path / "more.jpg", "--tag-size", "0.04",
                          "--out", tmp_path / "camera.json"], capsys)
    assert rc == 2 and "calibrate: give one video alone" in err[0], err
