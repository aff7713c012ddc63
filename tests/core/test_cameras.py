"""Cameras against independent ground truth: OpenCV's projectPoints, hand-built poses, geometry.

Pixel convention (checked here, see ``test_opencv_integer_centres_vs_ours``): the toolkit puts pixel
centres at +0.5 (pixel column j covers [j, j+1], centre j + 0.5), OpenCV puts them at integers
(centre j). The pinhole projection itself is the same linear map in both, so
``cv2.projectPoints`` with the toolkit's own ``K`` returns exactly the toolkit's ``uv``; for the same
physical camera described with an OpenCV-calibrated matrix ``K_cv`` (``cx_cv = cx - 0.5``,
``cy_cv = cy - 0.5``) the coordinates satisfy ``uv_ours = uv_cv + 0.5``.
"""

from __future__ import annotations

import math

import cv2
import numpy as np
import pytest
import torch

from toolkit.cameras import (
    Cameras,
    interpolate_poses,
    intrinsics_from_focal,
    look_at,
    opencv_to_opengl,
    opengl_to_opencv,
    orbit_poses,
    scale_intrinsics,
)
from toolkit.rays import camera_rays, pixel_centers, pixel_to_ray

D64 = torch.float64


def _rot(axis, angle):
    axis = np.asarray(axis, dtype=np.float64)
    axis = axis / np.linalg.norm(axis)
    R, _ = cv2.Rodrigues(axis * angle)
    return R


def _random_c2w(rng):
    """A random rigid camera-to-world pose (OpenCV axes) built with cv2.Rodrigues."""
    R = _rot(rng.normal(size=3), rng.uniform(0.1, 3.0))
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = rng.normal(size=3) * 2.0
    return T


def _points_in_front(rng, c2w, n, zmin=1.0, zmax=5.0):
    """World points that lie in front of the camera (camera-space z in [zmin, zmax])."""
    xc = np.stack([rng.uniform(-1, 1, n), rng.uniform(-1, 1, n), rng.uniform(zmin, zmax, n)], -1)
    return xc @ c2w[:3, :3].T + c2w[:3, 3]


def _cv_project(points_w, c2w, K):
    w2c = np.linalg.inv(c2w)
    rvec, _ = cv2.Rodrigues(w2c[:3, :3])
    uv, _ = cv2.projectPoints(points_w.reshape(-1, 1, 3), rvec, w2c[:3, 3].copy(), K, None)
    return uv[:, 0, :]


def _point_ray_distance(p, o, d):
    """Distance from points p to the lines o + t d (d unit), all (..., 3) float64 tensors."""
    v = p - o
    return torch.linalg.cross(v, d).norm(dim=-1)


# ---------------------------------------------------------------------------------------------
# projection against OpenCV and back-projection with pixel_to_ray


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_project_matches_cv2_and_rays_pass_through_points(seed):
    rng = np.random.default_rng(seed)
    c2w = _random_c2w(rng)
    H, W, f = 48, 64, 55.0
    K = np.array([[f, 0, W / 2], [0, f * 1.1, H / 2], [0, 0, 1.0]])
    pts = _points_in_front(rng, c2w, 50)

    uv_cv = _cv_project(pts, c2w, K)  # the same K: the projection is the same linear map
    cams = Cameras.from_K(torch.from_numpy(K), torch.from_numpy(c2w)[None], H, W)
    uv = cams.project(torch.from_numpy(pts)[None])[0]
    np.testing.assert_allclose(uv.numpy(), uv_cv, atol=1e-9)

    # and back: the ray through each projected pixel passes through the 3D point
    o, d = pixel_to_ray(torch.from_numpy(K), torch.from_numpy(c2w), torch.from_numpy(uv_cv))
    assert o.dtype == D64 and d.dtype == D64
    torch.testing.assert_close(d.norm(dim=-1), torch.ones(len(pts), dtype=D64))
    dist = _point_ray_distance(torch.from_numpy(pts), o, d)
    assert float(dist.max()) < 1e-5
    # and the point lies in front of the camera (positive t along the ray)
    assert bool((((torch.from_numpy(pts) - o) * d).sum(-1) > 0).all())


def test_opencv_integer_centres_vs_ours():
    """A point seen at the centre of pixel (row i, col j): cv2 says (j, i) with K_cv, we say (j+.5, i+.5)."""
    rng = np.random.default_rng(3)
    c2w = _random_c2w(rng)
    H, W, f = 30, 40, 35.0
    K = intrinsics_from_focal(f, H, W, dtype=D64)
    K_cv = K.numpy().copy()
    K_cv[0, 2] -= 0.5  # the same physical camera in OpenCV's integer-centre convention
    K_cv[1, 2] -= 0.5
    uv_c = pixel_centers(H, W, dtype=D64)  # (H, W, 2) = (j + .5, i + .5)
    o, d = pixel_to_ray(K, torch.from_numpy(c2w), uv_c)
    pts = (o + 2.5 * d).reshape(-1, 3).numpy()  # a point on the ray through every pixel centre
    uv_cv = _cv_project(pts, c2w, K_cv).reshape(H, W, 2)
    jj, ii = np.meshgrid(np.arange(W), np.arange(H))
    np.testing.assert_allclose(uv_cv[..., 0], jj, atol=1e-8)  # integer centres in OpenCV
    np.testing.assert_allclose(uv_cv[..., 1], ii, atol=1e-8)
    np.testing.assert_allclose(uv_c.numpy(), uv_cv + 0.5, atol=1e-8)  # uv_ours = uv_cv + 0.5


def test_camera_rays_match_cv2_undistort():
    """Directions of camera_rays equal OpenCV's normalised coordinates (undistortPoints), rotated."""
    rng = np.random.default_rng(4)
    c2w = _random_c2w(rng)
    H, W = 12, 16
    K = np.array([[20.0, 0, 8.0], [0, 22.0, 6.0], [0, 0, 1]])
    cams = Cameras.from_K(torch.from_numpy(K), torch.from_numpy(c2w)[None], H, W)
    rays = camera_rays(cams, 0, 0.0, 1.0)
    uv = pixel_centers(H, W, dtype=D64).reshape(-1, 1, 2).numpy()
    xy = cv2.undistortPoints(uv, K, None)[:, 0, :]  # (x/z, y/z) in camera space
    dc = np.concatenate([xy, np.ones((len(xy), 1))], -1)
    dw = dc @ c2w[:3, :3].T
    dw /= np.linalg.norm(dw, axis=-1, keepdims=True)
    np.testing.assert_allclose(rays.directions.reshape(-1, 3).numpy(), dw, atol=1e-12)
    np.testing.assert_allclose(rays.origins.reshape(-1, 3).numpy(), np.broadcast_to(c2w[:3, 3], dw.shape), atol=0)


def test_w2c_is_inverse_and_centers():
    rng = np.random.default_rng(5)
    c2w = np.stack([_random_c2w(rng) for _ in range(3)])
    cams = Cameras.from_focal(30.0, torch.from_numpy(c2w), 20, 20)
    np.testing.assert_allclose(cams.w2c.numpy(), np.linalg.inv(c2w), atol=1e-12)
    np.testing.assert_allclose(cams.centers.numpy(), c2w[:, :3, 3], atol=0)
    assert len(cams[1]) == 1 and len(cams[-1]) == 1 and len(cams[0:2]) == 2
    np.testing.assert_allclose(cams[-1].c2w[0].numpy(), c2w[-1])


# ---------------------------------------------------------------------------------------------
# OpenGL <-> OpenCV


def test_opengl_opencv_round_trip_and_flip():
    rng = np.random.default_rng(6)
    c2w = torch.from_numpy(np.stack([_random_c2w(rng) for _ in range(5)])).reshape(5, 4, 4)
    gl = opencv_to_opengl(c2w)
    torch.testing.assert_close(opengl_to_opencv(gl), c2w, atol=0, rtol=0)
    torch.testing.assert_close(opencv_to_opengl(opengl_to_opencv(c2w)), c2w, atol=0, rtol=0)
    # by hand: the camera's y and z axes flip, x and the centre stay
    flip = torch.diag(torch.tensor([1.0, -1.0, -1.0, 1.0], dtype=D64))
    torch.testing.assert_close(gl, c2w @ flip)
    # leading shapes
    assert opengl_to_opencv(c2w.reshape(5, 1, 4, 4)).shape == (5, 1, 4, 4)


def test_blender_pose_looking_down_minus_z_becomes_plus_z_at_same_target():
    """A Blender camera at (0, -4, 1.5) looking at the origin: its -z points at the target."""
    eye = np.array([0.0, -4.0, 1.5])
    fwd = -eye / np.linalg.norm(eye)  # towards the target (origin)
    up_w = np.array([0.0, 0.0, 1.0])
    right = np.cross(fwd, up_w)
    right /= np.linalg.norm(right)
    up_cam = np.cross(right, fwd)
    gl = np.eye(4)
    gl[:3, 0], gl[:3, 1], gl[:3, 2], gl[:3, 3] = right, up_cam, -fwd, eye  # OpenGL: x right, y up, z back
    cv = opengl_to_opencv(torch.from_numpy(gl)).numpy()
    np.testing.assert_allclose(cv[:3, 2], fwd, atol=1e-12)  # now looks down +z at the target
    np.testing.assert_allclose(cv[:3, 3], eye, atol=0)
    np.testing.assert_allclose(cv[:3, 1], -up_cam, atol=1e-12)  # +y is down in the image
    # the target projects to the image centre through Cameras(convention="opengl")
    cams = Cameras.from_focal(40.0, torch.from_numpy(gl)[None], 30, 50, convention="opengl")
    uv = cams.project(torch.zeros(1, 1, 3, dtype=D64))[0, 0]
    np.testing.assert_allclose(uv.numpy(), [25.0, 15.0], atol=1e-9)
    # a point above the target (world +z) appears above the centre (smaller v)
    uv_up = cams.project(torch.tensor([[[0.0, 0.0, 0.3]]], dtype=D64))[0, 0]
    assert float(uv_up[1]) < 15.0 - 1.0


# ---------------------------------------------------------------------------------------------
# intrinsics and resize


def test_intrinsics_from_focal_by_hand():
    K = intrinsics_from_focal(torch.tensor([10.0, 20.0]), 30, 50)
    assert K.shape == (2, 3, 3)
    expect = torch.tensor([[[10.0, 0, 25], [0, 10, 15], [0, 0, 1]], [[20.0, 0, 25], [0, 20, 15], [0, 0, 1]]])
    torch.testing.assert_close(K, expect, atol=0, rtol=0)


def test_scale_intrinsics_by_hand():
    K = torch.tensor([[100.0, 0.0, 40.0], [0.0, 90.0, 30.0], [0.0, 0.0, 1.0]], dtype=D64)
    Ks = scale_intrinsics(K, 0.5, 0.25)
    torch.testing.assert_close(Ks, torch.tensor([[50.0, 0, 20], [0, 22.5, 7.5], [0, 0, 1]], dtype=D64))


@pytest.mark.parametrize("factor", [2, 4])
def test_resize_ray_through_small_pixel_is_ray_through_block_centre(factor):
    """The ray through pixel (i, j) of a factor-x downsampled image goes through the centre of the
    factor x factor block of full-resolution pixels it averages, i.e. full-res uv = factor * (j+.5, i+.5)."""
    rng = np.random.default_rng(7)
    c2w = torch.from_numpy(_random_c2w(rng))[None]
    H, W = 24, 32
    K = torch.tensor([[30.0, 0.0, 15.0], [0.0, 33.0, 13.0], [0.0, 0.0, 1.0]], dtype=D64)  # off-centre pp
    full = Cameras.from_K(K, c2w, H, W)
    small = full.resize(H // factor, W // factor)
    assert (small.height, small.width) == (H // factor, W // factor)
    rays_small = camera_rays(small, 0, 0.0, 1.0)
    # the centre of block (i, j): mean of the centres of the full-res pixels (factor*i + a, factor*j + b)
    centres = pixel_centers(H, W, dtype=D64).reshape(H // factor, factor, W // factor, factor, 2).mean(dim=(1, 3))
    o, d = pixel_to_ray(full.K[0], full.c2w[0], centres)
    torch.testing.assert_close(rays_small.directions, d, atol=1e-12, rtol=0)
    torch.testing.assert_close(rays_small.origins, o, atol=0, rtol=0)
    # and the same through cv2: projecting a point on the small ray with the full camera gives the block centre
    pts = (rays_small.origins + 3.0 * rays_small.directions).reshape(-1, 3).numpy()
    uv = _cv_project(pts, full.c2w[0].numpy(), full.K[0].numpy()).reshape(H // factor, W // factor, 2)
    np.testing.assert_allclose(uv, centres.numpy(), atol=1e-8)


# ---------------------------------------------------------------------------------------------
# look_at, orbits, interpolation


@pytest.mark.parametrize("seed", [0, 1, 2, 3])
def test_look_at_target_at_centre_and_up_is_up(seed):
    rng = np.random.default_rng(seed)
    eye = torch.from_numpy(rng.normal(size=3) * 4)
    target = torch.from_numpy(rng.normal(size=3) * 0.5)
    up = torch.tensor([0.0, 0.0, 1.0], dtype=D64)
    c2w = look_at(eye, target, up)
    R = c2w[:3, :3].numpy()
    np.testing.assert_allclose(R.T @ R, np.eye(3), atol=1e-12)
    assert np.linalg.det(R) == pytest.approx(1.0, abs=1e-12)
    np.testing.assert_allclose(c2w[3].numpy(), [0, 0, 0, 1], atol=0)
    H, W = 40, 60
    K = intrinsics_from_focal(50.0, H, W, dtype=D64).numpy()
    uv = _cv_project(target.numpy()[None], c2w.numpy(), K)[0]
    np.testing.assert_allclose(uv, [W / 2, H / 2], atol=1e-9)  # target at the image centre
    # a point displaced along +up from the target appears higher in the image (smaller v)
    uv_up = _cv_project((target + 0.2 * up).numpy()[None], c2w.numpy(), K)[0]
    assert uv_up[1] < H / 2 - 0.5
    # ... and not sideways (up is in the plane of the camera's y and z axes)
    assert abs(uv_up[0] - W / 2) < 1e-6


def test_look_at_broadcasts():
    eyes = torch.tensor([[4.0, 0, 0], [0, 4.0, 0], [0, 0, 4.0]])
    c2w = look_at(eyes, torch.zeros(3), torch.tensor([0.0, 1.0, 1.0]))
    assert c2w.shape == (3, 4, 4)
    torch.testing.assert_close(c2w[:, :3, 2], -eyes / 4)


@pytest.mark.parametrize("elev", [-45.0, 0.0, 30.0, 60.0])
def test_orbit_poses_radius_elevation_and_target(elev):
    n, r = 7, 3.5
    target = (0.3, -0.2, 0.5)
    c2w = orbit_poses(n, r, elevation_deg=elev, target=target, dtype=D64, start_azimuth_deg=10.0)
    assert c2w.shape == (n, 4, 4)
    tgt = torch.tensor(target, dtype=D64)
    off = c2w[:, :3, 3] - tgt
    torch.testing.assert_close(off.norm(dim=-1), torch.full((n,), r, dtype=D64))
    # elevation above the plane perpendicular to up = +z
    el = torch.rad2deg(torch.asin(off[:, 2] / r))
    torch.testing.assert_close(el, torch.full((n,), elev, dtype=D64))
    # every camera looks at the target
    torch.testing.assert_close(c2w[:, :3, 2], -off / r)
    # evenly spaced azimuths, starting at 10 degrees
    az = torch.rad2deg(torch.atan2(off[:, 1], off[:, 0]))
    want = (10.0 + torch.arange(n, dtype=D64) * 360.0 / n + 180.0) % 360.0 - 180.0
    torch.testing.assert_close(az, want)


def test_interpolate_poses_endpoints_and_midpoint_of_rotation_about_target():
    target = torch.tensor([0.5, -0.3, 0.2], dtype=D64)
    up = torch.tensor([0.0, 0.0, 1.0], dtype=D64)
    r, elev_z = 4.0, 1.0
    a_eye = target + torch.tensor([r, 0.0, elev_z], dtype=D64)
    ang = math.radians(100.0)
    b_eye = target + torch.tensor([r * math.cos(ang), r * math.sin(ang), elev_z], dtype=D64)
    a, b = look_at(a_eye, target, up), look_at(b_eye, target, up)
    path = interpolate_poses(a, b, torch.tensor([0.0, 0.5, 1.0], dtype=D64))
    assert path.shape == (3, 4, 4)
    torch.testing.assert_close(path[0], a, atol=1e-10, rtol=0)
    torch.testing.assert_close(path[2], b, atol=1e-10, rtol=0)
    # b is a rotated about the vertical axis through the target by 100 deg: the midpoint is the
    # rotation by 50 deg (screw motion with zero pitch), still looking at the target
    mid_eye = target + torch.tensor([r * math.cos(ang / 2), r * math.sin(ang / 2), elev_z], dtype=D64)
    torch.testing.assert_close(path[1], look_at(mid_eye, target, up), atol=1e-10, rtol=0)
    assert interpolate_poses(a, b, torch.zeros(0)).shape == (0, 4, 4)


def test_repr_is_one_short_line_whatever_the_count():
    cams = Cameras.from_focal(138.0, orbit_poses(100, 4.0), 200, 200)
    text = repr(cams)
    assert text == "Cameras(n=100, 200x200, fx=138, device=cpu)"
    assert repr(cams[:0]) == "Cameras(n=0, 200x200, device=cpu)"


# ---------------------------------------------------------------------------------------------
# real data


def test_lego_central_rays_pass_near_origin(lego_npz):
    c2w = torch.from_numpy(lego_npz["c2ws_train"]).to(D64)
    f = float(lego_npz["focal"])
    H, W = lego_npz["images_train"].shape[1:3]
    cams = Cameras.from_focal(f, c2w, H, W)  # OpenCV axes, as the file stores them
    uv = torch.tensor([W / 2.0, H / 2.0], dtype=D64).expand(len(cams), 2)
    o, d = pixel_to_ray(cams.K, cams.c2w, uv)
    dist = _point_ray_distance(torch.zeros(3, dtype=D64), o, d)
    assert len(dist) == 100
    assert float(dist.max()) < 0.5, f"worst central ray misses the origin by {float(dist.max()):.3f}"
    # and the origin is in front of every camera
    assert bool(((-o * d).sum(-1) > 0).all())
