"""Tagless captures (``toolkit capture --poses sfm`` where no photo has a usable tag): the world frame
from the reconstruction alone (:mod:`toolkit.calibration.sfm_frame`).

The frame is checked on synthetic cameras and points (no pycolmap needed); the capture on 10
capture_mouse object photos at half size with the tag blacked out, SfM at 512 px, against the
tagged SfM capture of the same photos (skipped when pycolmap or the data is absent).
"""

from __future__ import annotations

import contextlib
import io
import json

import numpy as np
import pytest
import torch

from sfm_fixtures import ROOT, half_size_copies, need_pycolmap_and_data
from toolkit.calibration.sfm_align import Similarity, align_similarity, apply_similarity
from toolkit.calibration.sfm_frame import TAGLESS_UNIT, floor_plane, tagless_frame
from toolkit.cameras import look_at

OBJECT_PHOTOS = slice(4, 14)  # IMG_4533..IMG_4542: the tag is seen in each (it is blacked out here)


def _arc_cameras(n=10, arc_deg=70.0, radius=0.33, height=0.2):
    """Cameras on an arc around an object at (0, 0, 0.03), looking at it (OpenCV c2w, z up)."""
    out = []
    for a in np.radians(np.linspace(0.0, arc_deg, n)):
        eye = torch.tensor([[radius * np.cos(a), radius * np.sin(a), height]], dtype=torch.float64)
        out.append(look_at(eye, torch.tensor([[0.0, 0.0, 0.03]], dtype=torch.float64),
                           torch.tensor([[0.0, 0.0, 1.0]], dtype=torch.float64)).numpy()[0])
    return np.stack(out)


def _scene_points(rng):
    """A textured floor (z = 0, 60 % of the points), an object on it, and a wall far behind."""
    floor = np.c_[rng.uniform(-0.3, 0.3, (600, 2)), rng.normal(scale=5e-4, size=600)]
    obj = rng.uniform([-0.04, -0.03, 0.0], [0.04, 0.03, 0.06], (250, 3))
    wall = np.c_[rng.uniform(-1, 1, 150), np.full(150, -0.8), rng.uniform(0, 0.8, 150)]
    return np.r_[floor, obj, wall]


def test_tagless_frame_puts_the_floor_at_z0_and_the_median_camera_distance_at_1():
    rng = np.random.default_rng(0)
    truth, pts = _arc_cameras(), _scene_points(rng)
    R = np.linalg.qr(rng.normal(size=(3, 3)))[0]
    R *= np.linalg.det(R)  # a rotation
    into_recon = Similarity(4.2, R, np.array([1.0, -2.0, 0.5]), np.ones(3, bool), 0.0)
    sim, info = tagless_frame(apply_similarity(into_recon, truth), into_recon(pts))
    world_cams = apply_similarity(sim, apply_similarity(into_recon, truth))
    back = align_similarity(truth[:, :3, 3], world_cams[:, :3, 3], robust=False)
    up = back.R @ [0.0, 0.0, 1.0]
    assert np.degrees(np.arccos(np.clip(up[2], -1, 1))) < 0.5  # the floor's normal, not the cameras' leaning up
    assert "floor" in info["up_from"] and info["camera_up_vs_floor_deg"] > 10  # the arc's mean up leans
    assert np.median(np.abs(sim(into_recon(pts[:600]))[:, 2])) < 0.005  # the floor at z = 0
    centre = sim(into_recon(np.array([0.0, 0.0, 0.03])))
    assert np.median(np.linalg.norm(world_cams[:, :3, 3] - centre, axis=1)) == pytest.approx(1.0, rel=0.02)
    assert info["unit"] == TAGLESS_UNIT


def test_floor_plane_refuses_a_plane_the_cameras_are_not_above():
    rng = np.random.default_rng(1)
    wall = np.c_[rng.uniform(-1, 1, 300), np.zeros(300), rng.uniform(0, 1, 300)]  # normal along y
    cams = np.c_[np.zeros(5), np.full(5, 2.0), np.ones(5)]
    assert floor_plane(wall, [0.0, 0.9, 0.45], tol=0.01, above=cams) is not None
    assert floor_plane(wall, [0.0, 0.9, 0.45], tol=0.01, above=-cams) is None


# -- pycolmap on real photos ---------------------------------------------------------------------


@pytest.fixture(scope="module")
def mouse(tmp_path_factory):
    """The tagged SfM capture of 10 half-size photos (camera from every fourth calibration photo)
    and the tagless capture of the same photos with the tag blacked out, through the CLI."""
    need_pycolmap_and_data()
    from toolkit.calibration import calibrate_photos, list_images, save_camera
    from toolkit.calibration.capture import (ImageSettings, PoseSettings, SplitSettings, TagSettings,
                                             capture_with_settings)
    from toolkit.cli import main

    d = tmp_path_factory.mktemp("sfm_tagless")
    calib = half_size_copies(list_images(str(ROOT / "calibration"))[::4], d / "calibration")
    photos = list_images(str(ROOT / "object"))[OBJECT_PHOTOS]
    cam = calibrate_photos(str(calib), tag_size=0.06)
    save_camera(d / "cam.json", cam)
    tagged = capture_with_settings(str(half_size_copies(photos, d / "object")), cam, TagSettings(tag_size=0.1),
                                   ImageSettings(width=64), SplitSettings(n_test=4, min_frames=5),
                                   poses=PoseSettings(source="sfm", max_size=512))
    dark = half_size_copies(photos, d / "tagless", black_tag=True)
    out = io.StringIO()
    with contextlib.redirect_stdout(out):
        rc = main(["capture", str(dark), "--camera", str(d / "cam.json"), "--poses", "sfm",  # no tag: no --tag-size
                   "--sfm-max-size", "512", "--width", "64", "--n-test", "4", "--out", str(d / "out" / "t.npz"),
                   "--quiet"])
    tagless = (dict(np.load(d / "out" / "t.npz")), json.load(open(d / "out" / "t.report.json")))
    return {"tagged": tagged, "tagless": tagless, "rc": rc, "stdout": out.getvalue()}


def _c2ws(report):
    return {f["file"]: np.array(f["c2w_opencv"]) for f in report["frames"]}


def _tagged_to_tagless(mouse):
    """The similarity from the tagged capture's world to the tagless one, by the camera centres."""
    a, b = _c2ws(mouse["tagged"][1]), _c2ws(mouse["tagless"][1])
    both = [n for n in a if n in b]
    return align_similarity(np.stack([a[n][:3, 3] for n in both]), np.stack([b[n][:3, 3] for n in both])), a, b


def test_tagless_capture_succeeds_and_says_tagless_and_the_unit(mouse):
    data, report = mouse["tagless"]
    assert mouse["rc"] == 0
    assert report["tagless"] is True and report["unit"] == TAGLESS_UNIT and report["poses"] == "sfm"
    assert report["sfm"]["alignment"]["method"] == "tagless" and TAGLESS_UNIT in report["conventions"]["world"]
    assert report["sfm"]["registered"] >= 9 and report["n_frames"] == report["sfm"]["registered"]
    assert report["sfm"]["tag_vs_sfm"]["n"] == 0
    assert "tagless" in mouse["stdout"] and TAGLESS_UNIT in mouse["stdout"]
    assert len(data["images_train"]) >= 8 and len(data["images_val"]) >= 1 and data["c2ws_test"].shape == (4, 4, 4)
    assert 0 < report["near"] < report["far"]
    assert mouse["tagged"][1]["tagless"] is False and mouse["tagged"][1]["unit"] == "metres"


def test_tagless_median_camera_distance_is_one(mouse):
    _, report = mouse["tagless"]
    cams = np.stack([c[:3, 3] for c in _c2ws(report).values()])
    centre = np.array(report["scene_box"]["center_of_view"])
    assert np.median(np.linalg.norm(cams - centre, axis=1)) == pytest.approx(1.0, abs=1e-3)


def test_tagless_up_agrees_with_the_tag_frame(mouse):
    sim, a, b = _tagged_to_tagless(mouse)
    up = sim.R @ [0.0, 0.0, 1.0]  # the tag's z axis in the tagless world
    assert np.degrees(np.arccos(np.clip(up[2], -1.0, 1.0))) < 3.0
    turn = [b[n][:3, :3] @ a[n][:3, :3].T for n in a if n in b]  # the same, per camera's rotation
    assert max(np.degrees(np.arccos(np.clip((t @ [0, 0, 1.0])[2], -1, 1))) for t in turn) < 3.0


def test_tagless_floor_is_z0_like_the_tags_plane(mouse):
    sim, _, _ = _tagged_to_tagless(mouse)
    tag_points = mouse["tagged"][0]["points_xyz"]
    floor = tag_points[np.abs(tag_points[:, 2]) < 0.003]  # the tagged capture's points on the tag's plane
    assert len(floor) > 100
    z = sim(floor)[:, 2]
    assert abs(np.median(z)) < 0.02 and np.percentile(np.abs(z), 90) < 0.05


def test_tagless_box_holds_the_object(mouse):
    """The tagged capture's sparse points above the tag's plane inside its box (the object), mapped
    into the tagless world, lie in the tagless box. (The two boxes themselves differ by a turn
    about z where a short arc of photos leaves them at the search cube's sides.)"""
    sim, _, _ = _tagged_to_tagless(mouse)
    data, report = mouse["tagged"]
    box, pts = np.array(report["scene_box"]["aabb"]), data["points_xyz"]
    obj = pts[(pts[:, 2] > 0.005) & np.all((pts >= box[:3]) & (pts <= box[3:]), axis=1)]
    assert len(obj) >= 20
    q = sim(obj)
    tbox = np.array(mouse["tagless"][1]["scene_box"]["aabb"])
    assert np.mean(np.all((q >= tbox[:3]) & (q <= tbox[3:]), axis=1)) > 0.95
    assert sim(box[:3] / 2 + box[3:] / 2)[2] > tbox[2]  # the tagged box's centre is above the tagless floor
    assert "points_aabb" in mouse["tagless"][1]["scene_box"]
