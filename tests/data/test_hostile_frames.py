"""Hostile and unusual frames: nerfstudio / instant-ngp ``transforms.json`` intrinsics, a skewed K,
named pipes as frames, and images in CMYK, YCCK, palette, gray+alpha and 16-bit modes.

A table of bad command lines (exit 2, one ``error:`` line holding its words, no traceback, nothing
created, the fixture folder byte-for-byte as it was), then the honoured cases against ground truth:
a distorted nerfstudio camera rendered from known points, rays of a skewed K through the points it
projects, and every image mode read back as the RGB it was written from.
"""

from __future__ import annotations

import glob
import json
import os
from pathlib import Path

import cv2
import imageio.v3 as iio
import numpy as np
import pytest
import torch
from PIL import Image, ImageOps

from toolkit.calibration.photos import read_image as read_photo
from toolkit.cameras import Cameras
from toolkit.data import load_blender, load_dataset
from toolkit.data.images import read_image, to_rgb
from toolkit.errors import ToolkitError
from toolkit.rays import camera_rays, rays_from_pixels

from conftest import data_dir
from hostile_fixtures import TINY, assert_refused

POSE = [[1, 0, 0, 0], [0, 1, 0, 0], [0, 0, 1, 4], [0, 0, 0, 1]]
GL = np.diag([1.0, -1.0, -1.0, 1.0])  # OpenCV camera axes -> OpenGL (nerfstudio, Blender): y and z flipped


# ------------------------------------------------------------------------------------- fixtures
def _blender(folder: Path, frames, meta=None, name="transforms_train.json") -> Path:
    (folder / "train").mkdir(parents=True, exist_ok=True)
    for i in range(2):
        iio.imwrite(folder / "train" / f"r_{i}.png", np.full((4, 4, 4), 200, np.uint8))
    (folder / name).write_text(json.dumps({**({"camera_angle_x": 0.69} if meta is None else meta), "frames": frames}))
    return folder


def _frame(path="./train/r_0.png", **keys):
    return {"file_path": path, "transform_matrix": POSE, **keys}


NS = {"camera_angle_x": 0.69, "fl_x": 3.0, "fl_y": 3.0, "cx": 2.0, "cy": 2.0, "w": 4, "h": 4}  # instant-ngp writes both


@pytest.fixture(scope="module")
def F(tmp_path_factory):
    """Bad Blender / nerfstudio folders, a camera.json with skew, photos and a named pipe."""
    f = tmp_path_factory.mktemp("frames")
    _blender(f / "fifo", [_frame(), _frame("./train/r_1.png")])
    (f / "fifo" / "train" / "r_1.png").unlink()
    os.mkfifo(f / "fifo" / "train" / "r_1.png")
    _blender(f / "fifo_json", [_frame()], name="transforms_val.json")
    os.mkfifo(f / "fifo_json" / "transforms_train.json")
    _blender(f / "folder_frame", [_frame("./train/sub.png")])
    (f / "folder_frame" / "train" / "sub.png").mkdir()
    _blender(f / "fisheye", [_frame()], {**NS, "camera_model": "OPENCV_FISHEYE", "k1": 0.1})
    _blender(f / "equirect", [_frame()], {**NS, "camera_model": "EQUIRECTANGULAR"})
    _blender(f / "frame_fisheye", [_frame(), _frame("./train/r_1.png", camera_model="OPENCV_FISHEYE")], NS)
    _blender(f / "k4", [_frame()], {**NS, "camera_model": "OPENCV", "k4": 0.01})
    _blender(f / "wh", [_frame()], {**NS, "w": 8, "h": 6})
    _blender(f / "w_fraction", [_frame()], {**NS, "w": 4.5})
    _blender(f / "per_frame_differ", [_frame(fl_x=3.0), _frame("./train/r_1.png", fl_x=4.0)], NS)
    _blender(f / "per_frame_dist_differ", [_frame(k1=0.01), _frame("./train/r_1.png")], NS)
    _blender(f / "flx_string", [_frame()], {**NS, "fl_x": "wide"})
    _blender(f / "flx_nan", [_frame()], {**NS, "fl_x": float("nan")})
    _blender(f / "flx_negative", [_frame()], {**NS, "fl_x": -3.0})
    _blender(f / "pp_outside", [_frame()], {**NS, "cx": 40.0})
    _blender(f / "no_focal", [_frame()], {"w": 4, "h": 4})
    _blender(f / "ns_fisheye", [_frame("train/r_0.png")], {**NS, "camera_model": "OPENCV_FISHEYE"}, name="transforms.json")
    (f / "photos").mkdir()
    iio.imwrite(f / "photos" / "IMG_0001.jpg", np.full((16, 16, 3), 128, np.uint8))
    (f / "cam_skew.json").write_text(json.dumps({"K": [[50, 3, 32], [0, 50, 24], [0, 0, 1]], "dist": [0] * 5,
                                                 "image_size": [64, 48]}))
    return f


def train(name):
    return ["train", "{F}/" + name, "--out", "{T}/o", "--steps", "1", *TINY]


# ------------------------------------------------------------------------------------- the table
CASES = [
    # a named pipe or a folder where a file must be: refused before it is opened (a pipe would block)
    ("frame-fifo", train("fifo"), ["frame 1 image", "r_1.png", "named pipe (FIFO), not a regular file"]),
    ("transforms-fifo", train("fifo_json"), ["transforms file", "transforms_train.json", "named pipe"]),
    ("frame-folder", train("folder_frame"), ["frame 0 image", "sub.png", "is a folder, not a regular file"]),
    # camera models the loader cannot undistort
    ("camera-model-fisheye", train("fisheye"), ["camera_model 'OPENCV_FISHEYE' cannot be loaded", "OPENCV, PINHOLE"]),
    ("camera-model-equirect", train("equirect"), ["camera_model 'EQUIRECTANGULAR' cannot be loaded"]),
    ("camera-model-per-frame", train("frame_fisheye"), ["frame 1", "camera_model 'OPENCV_FISHEYE'"]),
    ("nerfstudio-fisheye", train("ns_fisheye"), ["transforms.json", "camera_model 'OPENCV_FISHEYE'"]),
    ("k4-r8-term", train("k4"), ["k4 = 0.01", "not in OpenCV's model"]),
    # intrinsics that do not fit the images, or frames that disagree
    ("w-h-not-image-size", train("wh"), ["w, h say 8x6", "r_0.png is 4x4"]),
    ("w-fraction", train("w_fraction"), ["w must be the image's size in pixels", "4.5"]),
    ("per-frame-fl-x-differ", train("per_frame_differ"), ["frames 0 and 1 have different intrinsics", "fl_x 3.0 vs 4.0"]),
    ("per-frame-k1-differ", train("per_frame_dist_differ"), ["frames 0 and 1", "k1 0.01 vs unset"]),
    ("fl-x-string", train("flx_string"), ["fl_x must be a number, got 'wide'"]),
    ("fl-x-nan", train("flx_nan"), ["fl_x must be a finite number"]),
    ("fl-x-negative", train("flx_negative"), ["K from fl_x, fl_y, cx, cy", "focal lengths fx, fy must be positive"]),
    ("cx-outside", train("pp_outside"), ["principal point (40, 2) lies outside the 4x4 image"]),
    ("no-focal", train("no_focal"), ["has no camera_angle_x (nor fl_x)"]),
    # a skewed camera.json: capture's OpenCV calls would drop the skew
    ("camera-json-skew", ["capture", "{F}/photos", "--camera", "{F}/cam_skew.json", "--tag-size", "0.06", "--out",
                          "{T}/d.npz"], ["cam_skew.json", "K has skew K[0][1] = 3"]),
]


@pytest.mark.parametrize("argv, words", [pytest.param(a, w, id=i) for i, a, w in CASES])
def test_bad_frame_gets_one_line_and_changes_nothing(F, tmp_path, monkeypatch, capsys, argv, words):
    assert_refused(F, argv, words, tmp_path, monkeypatch, capsys, "{F}")


# ------------------------------------------------------------------------ nerfstudio, ground truth
W, H = 96, 72
K_TRUE = np.array([[70.0, 0.0, 49.3], [0.0, 74.0, 35.6], [0.0, 0.0, 1.0]])  # toolkit / COLMAP convention
DIST = np.array([-0.18, 0.04, 0.002, -0.003, 0.0])                           # OpenCV k1, k2, p1, p2, k3


def _scene_points():
    """A grid of world points spread over the middle of the view of a camera at the origin (OpenCV axes)."""
    xs, ys = np.meshgrid(np.linspace(-0.42, 0.42, 5), np.linspace(-0.3, 0.3, 4))
    z = 3.0 + 0.3 * xs
    return np.stack([xs.ravel() * z.ravel(), ys.ravel() * z.ravel(), z.ravel()], -1)


def _render_dots(points_cam, sigma=1.2):
    """A gray image with one Gaussian dot where each point lands in the distorted camera (cv2's
    projection: its own model, integer pixel centres, shifted to +0.5)."""
    K_cv = K_TRUE.copy()
    K_cv[:2, 2] -= 0.5
    uv, _ = cv2.projectPoints(points_cam, np.zeros(3), np.zeros(3), K_cv, DIST)
    uv = uv.reshape(-1, 2) + 0.5
    jj, ii = np.meshgrid(np.arange(W) + 0.5, np.arange(H) + 0.5)
    img = np.zeros((H, W))
    for u, v in uv:
        img += np.exp(-((jj - u) ** 2 + (ii - v) ** 2) / (2 * sigma**2))
    return (np.clip(img, 0, 1) * 65535).round().astype(np.uint16)


def _centroid(img, u, v, r=4):
    """Intensity-weighted centre (toolkit pixel coordinates) of the dot near ``(u, v)``."""
    i0, j0 = int(v) - r, int(u) - r
    patch = img[i0:i0 + 2 * r + 1, j0:j0 + 2 * r + 1]
    jj, ii = np.meshgrid(np.arange(j0, j0 + 2 * r + 1) + 0.5, np.arange(i0, i0 + 2 * r + 1) + 0.5)
    return np.array([(patch * jj).sum(), (patch * ii).sum()]) / patch.sum()


def _write_nerfstudio(folder: Path, c2w_cv: np.ndarray, image: np.ndarray, per_frame=False):
    """nerfstudio's layout (``ns-process-data``'s colmap_to_json): one transforms.json next to
    ``images/``, ``file_path`` relative to it, OpenGL camera-to-world poses, COLMAP's OPENCV model."""
    (folder / "images").mkdir(parents=True)
    cv2.imwrite(str(folder / "images" / "frame_00001.png"), image)
    cam = {"w": W, "h": H, "fl_x": K_TRUE[0, 0], "fl_y": K_TRUE[1, 1], "cx": K_TRUE[0, 2], "cy": K_TRUE[1, 2],
           "k1": DIST[0], "k2": DIST[1], "p1": DIST[2], "p2": DIST[3], "camera_model": "OPENCV"}
    frame = {"file_path": "images/frame_00001.png", "transform_matrix": (c2w_cv @ GL).tolist(), "colmap_im_id": 1}
    meta = {"camera_model": "OPENCV", "frames": [{**frame, **cam}] if per_frame else [frame],
            "applied_transform": np.eye(4)[:3].tolist(), **({} if per_frame else cam)}
    (folder / "transforms.json").write_text(json.dumps(meta, indent=4))
    return folder


@pytest.mark.parametrize("per_frame", [False, True], ids=["global-intrinsics", "per-frame-intrinsics"])
def test_nerfstudio_distorted_camera_loads_as_pinhole_through_the_true_points(tmp_path, per_frame):
    c2w = np.eye(4)
    c2w[:3, :3] = cv2.Rodrigues(np.array([0.1, -0.2, 0.05]))[0]
    c2w[:3, 3] = [0.3, -0.2, 1.0]
    pts_cam = _scene_points()
    pts_world = pts_cam @ c2w[:3, :3].T + c2w[:3, 3]
    folder = _write_nerfstudio(tmp_path / "scene", c2w, _render_dots(pts_cam), per_frame)
    ds = load_dataset(folder)
    cams, img = ds.train.cameras, ds.train.images[0, ..., 0].numpy()
    K = cams.K[0].double().numpy()
    assert ds.image_size == (H, W) and ds.val is None
    assert K[0, 1] == 0 and abs(K[0, 0] / K[1, 1] - K_TRUE[0, 0] / K_TRUE[1, 1]) < 1e-6   # pinhole, fx / fy kept
    assert abs(K[0, 0] - K_TRUE[0, 0]) / K_TRUE[0, 0] < 0.3   # a zoom of the undistortion, not another camera
    np.testing.assert_allclose(cams.c2w[0].double().numpy(), c2w, atol=1e-6)   # OpenGL pose back to OpenCV
    uv = cams.project(torch.from_numpy(pts_world).float()[None])[0].double().numpy()
    found = np.stack([_centroid(img, u, v) for u, v in uv])
    assert np.abs(found - uv).max() < 0.3, np.abs(found - uv).max()          # each dot where the pinhole puts it
    # the same dots seen without undistortion lie pixels away: the test can tell
    raw = np.stack([_centroid(cv2.imread(str(folder / "images" / "frame_00001.png"), -1) / 65535.0, u, v) for u, v in
                    (pts_cam @ K_TRUE.T)[:, :2] / pts_cam[:, 2:]])
    pinhole_uv = (pts_cam @ K_TRUE.T)[:, :2] / pts_cam[:, 2:]
    assert np.abs(raw - pinhole_uv).max() > 1.0


def test_per_frame_intrinsics_override_the_files_and_camera_angle_x(tmp_path):
    folder = tmp_path / "ngp"
    (folder / "train").mkdir(parents=True)
    iio.imwrite(folder / "train" / "a.png", np.full((6, 8, 3), 10, np.uint8))
    frames = [{"file_path": "train/a", "transform_matrix": POSE, "fl_x": 9.0, "cy": 2.5}] * 2   # no extension: .png
    (folder / "transforms_train.json").write_text(json.dumps({"camera_angle_x": 0.69, "fl_x": 4.0, "cx": 3.5,
                                                              "frames": frames}))
    K = load_blender(folder).train.cameras.K
    assert K.shape == (2, 3, 3)
    assert K[0].tolist() == [[9.0, 0.0, 3.5], [0.0, 9.0, 2.5], [0.0, 0.0, 1.0]]   # fl_y defaults to fl_x
    half = load_blender(folder, downscale=2).train.cameras.K[0]
    assert half.tolist() == [[4.5, 0.0, 1.75], [0.0, 4.5, 1.25], [0.0, 0.0, 1.0]]  # scaled exactly


def test_blender_camera_angle_x_alone_keeps_its_focal(tmp_path):
    folder = _blender(tmp_path / "bl", [_frame()])
    K = load_blender(folder).train.cameras.K[0]
    f = float(2.0 / np.tan(0.345))
    assert torch.allclose(K, torch.tensor([[f, 0, 2], [0, f, 2], [0, 0, 1]]))


# ------------------------------------------------------------------------------------ skewed K
def test_rays_of_a_skewed_K_pass_through_the_points_it_projects():
    g = torch.Generator().manual_seed(3)
    K = torch.tensor([[80.0, 12.0, 33.0], [0.0, 75.0, 27.0], [0.0, 0.0, 1.0]], dtype=torch.float64)
    c2w = torch.eye(4, dtype=torch.float64)
    c2w[:3, :3] = torch.from_numpy(cv2.Rodrigues(np.array([0.3, 0.1, -0.2]))[0])
    c2w[:3, 3] = torch.tensor([0.5, -1.0, 2.0])
    pts_cam = torch.rand(50, 3, generator=g, dtype=torch.float64) * torch.tensor([2.0, 2.0, 3.0]) + torch.tensor([-1, -1, 2.0])
    pts = pts_cam @ c2w[:3, :3].T + c2w[:3, 3]
    uv = (pts_cam @ K.T)[:, :2] / pts_cam[:, 2:]                    # the skewed projection, by hand
    cams = Cameras.from_K(K, c2w[None], 60, 70)
    assert torch.allclose(cams.project(pts[None])[0], uv, atol=1e-9)
    rays = rays_from_pixels(cams, torch.zeros(50, dtype=torch.long), uv, 0.1, 10.0)
    off = pts - rays.origins
    miss = (off - (off * rays.directions).sum(-1, keepdim=True) * rays.directions).norm(dim=-1)
    assert miss.max() < 1e-9, miss.max()
    K0 = K.clone()
    K0[0, 1] = 0                                                     # the skew dropped: rays miss by far
    rays0 = rays_from_pixels(Cameras.from_K(K0, c2w[None], 60, 70), torch.zeros(50, dtype=torch.long), uv, 0.1, 10.0)
    off0 = pts - rays0.origins
    assert (off0 - (off0 * rays0.directions).sum(-1, keepdim=True) * rays0.directions).norm(dim=-1).max() > 0.05
    centre = camera_rays(cams, 0, 0.1, 10.0)[27, 30]                 # a whole image's rays use the same inverse
    d_expected = c2w[:3, :3] @ torch.linalg.solve(K, torch.tensor([30.5, 27.5, 1.0], dtype=torch.float64))
    assert torch.allclose(centre.directions, d_expected / d_expected.norm(), atol=1e-12)


# ------------------------------------------------------------------------------ image modes
RGB = np.zeros((16, 16, 3), np.uint8)
RGB[:8] = (200, 50, 120)
RGB[8:] = (20, 180, 90)


def _ycck_jpeg(path):
    """A YCCK JPEG (Adobe transform 2) of ``RGB``: PIL writes CMYK (Adobe-inverted) unchanged, so
    YCC-K values of the CMYK image are written as its components and the Adobe marker says YCCK."""
    c = np.asarray(Image.fromarray(RGB).convert("CMYK")).astype(np.float64)
    y = 0.299 * c[..., 0] + 0.587 * c[..., 1] + 0.114 * c[..., 2]
    cb = 128 - 0.168736 * c[..., 0] - 0.331264 * c[..., 1] + 0.5 * c[..., 2]
    cr = 128 + 0.5 * c[..., 0] - 0.418688 * c[..., 1] - 0.081312 * c[..., 2]
    stored = np.stack([y, cb, cr, 255 - c[..., 3]], -1)
    Image.fromarray(np.clip(np.round(255 - stored), 0, 255).astype(np.uint8), "CMYK").save(path, quality=100)
    data = bytearray(path.read_bytes())
    at = data.find(b"Adobe")
    assert at > 0 and data[at + 11] == 0
    data[at + 11] = 2
    path.write_bytes(bytes(data))
    with Image.open(path) as im:
        assert im.mode == "CMYK" and im.info.get("adobe_transform") == 2
    return path


def _image_files(d: Path):
    """``(path, expected RGB uint8, tolerance)`` for each mode, each written by PIL (16-bit RGB by OpenCV)."""
    Image.fromarray(RGB).convert("CMYK").save(d / "cmyk.jpg", quality=95)
    pal = Image.fromarray(RGB).convert("P", palette=Image.Palette.ADAPTIVE, colors=2)
    pal.save(d / "palette.png")
    gray = np.asarray(Image.fromarray(RGB).convert("L"))
    Image.fromarray(RGB).convert("LA").save(d / "la.png")
    Image.fromarray(gray.astype(np.uint16) * 257).save(d / "gray16.png")
    cv2.imwrite(str(d / "rgb16.png"), RGB[..., ::-1].astype(np.uint16) * 257)
    g3 = np.repeat(gray[..., None], 3, -1)
    return [(d / "cmyk.jpg", RGB, 4), (_ycck_jpeg(d / "ycck.jpg"), RGB, 4), (d / "palette.png", RGB, 0),
            (d / "la.png", g3, 0), (d / "gray16.png", g3, 0), (d / "rgb16.png", RGB, 0)]


def test_every_image_mode_reads_back_as_its_rgb_in_both_readers(tmp_path):
    for path, expected, tol in _image_files(tmp_path):
        data = to_rgb(read_image(path), path.name)                    # datasets, fit-image
        assert data.shape == expected.shape, (path.name, data.shape)
        assert np.abs(data * 255 - expected).max() <= tol + 0.5, (path.name, data[0, 0] * 255)
        photo = read_photo(path)                                      # calibration, capture
        assert photo.dtype == np.uint8 and photo.shape == expected.shape, path.name
        assert np.abs(photo.astype(int) - expected).max() <= tol, (path.name, photo[0, 0])


def test_a_transparent_palette_entry_is_alpha_and_a_cmyk_frame_is_not_white(tmp_path):
    pal = Image.fromarray(RGB).convert("P", palette=Image.Palette.ADAPTIVE, colors=2)
    pal.info["transparency"] = pal.getpixel((0, 0))
    folder = tmp_path / "bl"
    (folder / "train").mkdir(parents=True)
    pal.save(folder / "train" / "r_0.png")
    Image.fromarray(RGB).convert("CMYK").save(folder / "train" / "r_1.jpg", quality=95)
    frames = [{"file_path": "./train/r_0.png", "transform_matrix": POSE}, {"file_path": "./train/r_1.jpg", "transform_matrix": POSE}]
    (folder / "transforms_train.json").write_text(json.dumps({"camera_angle_x": 0.69, "frames": frames}))
    images = load_blender(folder, background=(0.0, 0.0, 1.0)).train.images.numpy()
    assert np.allclose(images[0, :8], (0.0, 0.0, 1.0))                 # the transparent colour: the background
    assert np.abs(images[0, 8:] * 255 - RGB[8:]).max() < 0.5          # the opaque one kept
    assert np.abs(images[1] * 255 - RGB).max() <= 4.5                 # CMYK: its colours, not RGBA (all white)


@pytest.mark.parametrize("orientation", [3, 5, 6, 7, 8])
def test_exif_orientation_turns_8_and_16_bit_images_as_pillow_does(tmp_path, orientation):
    rng = np.random.default_rng(orientation)
    exif = Image.Exif()
    exif[0x0112] = orientation
    a8 = rng.integers(0, 256, (5, 7, 3), dtype=np.uint8)
    Image.fromarray(a8).save(tmp_path / "a.png", exif=exif)
    a16 = rng.integers(0, 65536, (5, 7), dtype=np.uint16)
    Image.fromarray(a16).save(tmp_path / "b.png", exif=exif)                 # 16 bits: read by OpenCV
    for name in ("a.png", "b.png"):
        with Image.open(tmp_path / name) as im:
            expected = np.asarray(ImageOps.exif_transpose(im))
        got = read_image(tmp_path / name, rotate=True)
        assert got.shape == expected.shape and (got.astype(np.int64) == expected.astype(np.int64)).all(), name
        assert read_image(tmp_path / name).shape[:2] == (5, 7)                # without rotate: as stored


def test_capture_photos_read_upright_as_before():
    files = sorted(glob.glob(str(data_dir() / "capture_mouse" / "object" / "*.[jJ][pP][gG]")))
    if not files:
        pytest.skip(f"real data {data_dir() / 'capture_mouse' / 'object'} not found (set TOOLKIT_DATA)")
    with Image.open(files[0]) as im:
        expected = np.asarray(ImageOps.exif_transpose(im).convert("RGB"))
    got = read_photo(files[0])
    assert got.shape == expected.shape and (got == expected).all()
    assert (read_image(files[0], rotate=True) == expected).all()


def test_a_named_pipe_is_refused_without_being_opened(tmp_path):
    os.mkfifo(tmp_path / "p.png")
    with pytest.raises(ToolkitError, match="named pipe"):
        read_image(tmp_path / "p.png")          # would block forever in open() if it were read
    with pytest.raises(ValueError, match="not a file"):
        read_photo(tmp_path / "p.png")
