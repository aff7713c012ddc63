"""Rays: transforms and back-projection over leading shapes, RayBundle bookkeeping, AABB clipping
against brute force, and PixelRaySampler (colours at the rays' pixels, uniform coverage)."""

from __future__ import annotations

import math

import cv2
import numpy as np
import pytest
import torch

from toolkit.cameras import Cameras, orbit_poses
from toolkit.data import PixelRaySampler
from toolkit.occupancy import intersect_aabb
from toolkit.rays import (
    broadcast_shapes,
    RayBundle,
    camera_rays,
    image_coordinates,
    pixel_centers,
    pixel_to_camera,
    pixel_to_ray,
    rays_from_pixels,
    transform,
)

D64 = torch.float64


def _rand_c2w(gen, *lead):
    """Random rigid poses of leading shape ``lead`` (rotation from QR, det +1)."""
    A = torch.randn(*lead, 3, 3, generator=gen, dtype=D64)
    Q, R = torch.linalg.qr(A)
    Q = Q * torch.sign(torch.diagonal(R, dim1=-2, dim2=-1))[..., None, :]
    Q = torch.where(torch.linalg.det(Q)[..., None, None] < 0, -Q, Q)
    T = torch.zeros(*lead, 4, 4, dtype=D64)
    T[..., :3, :3] = Q
    T[..., :3, 3] = torch.randn(*lead, 3, generator=gen, dtype=D64)
    T[..., 3, 3] = 1.0
    return T


# ---------------------------------------------------------------------------------------------
# transform / pixel_to_camera / pixel_to_ray broadcasting


def test_transform_by_hand_and_broadcasting():
    g = torch.Generator().manual_seed(0)
    c2w = _rand_c2w(g, 4)  # (4, 4, 4)
    x = torch.randn(5, 4, 3, generator=g, dtype=D64)  # (5, 4, 3): broadcasts to (5, 4)
    y = transform(c2w, x)
    assert y.shape == (5, 4, 3)
    ref = torch.einsum("bij,abj->abi", c2w[:, :3, :3], x) + c2w[:, :3, 3]
    torch.testing.assert_close(y, ref)
    # one pose, many points; many poses, one point
    torch.testing.assert_close(transform(c2w[0], x), x @ c2w[0, :3, :3].T + c2w[0, :3, 3])
    p = torch.tensor([0.1, 0.2, 0.3], dtype=D64)
    torch.testing.assert_close(transform(c2w, p), c2w[:, :3, :3] @ p + c2w[:, :3, 3])
    y2 = transform(c2w[:, None], x[:2, 0])  # (4, 1) poses x (2,) points -> (4, 2)
    assert y2.shape == (4, 2, 3)
    torch.testing.assert_close(y2[3, 1], c2w[3, :3, :3] @ x[1, 0] + c2w[3, :3, 3])


def test_pixel_to_camera_by_hand_and_broadcasting():
    K = torch.tensor([[[100.0, 0, 50], [0, 80.0, 40], [0, 0, 1]], [[60.0, 0, 30], [0, 60.0, 20], [0, 0, 1]]], dtype=D64)
    uv = torch.tensor([[[50.0, 40.0], [150.0, 0.0]], [[30.0, 20.0], [0.0, 80.0]], [[1.0, 2.0], [3.0, 4.0]]], dtype=D64)
    # K (2, 3, 3) with uv (3, 2, 2) -> (3, 2); depths per point
    s = torch.tensor([[1.0, 2.0], [3.0, 4.0], [5.0, 6.0]], dtype=D64)
    x = pixel_to_camera(K, uv, s)
    assert x.shape == (3, 2, 3)
    fx, fy, cx, cy = K[:, 0, 0], K[:, 1, 1], K[:, 0, 2], K[:, 1, 2]
    ref = torch.stack([(uv[..., 0] - cx) / fx * s, (uv[..., 1] - cy) / fy * s, s], dim=-1)
    torch.testing.assert_close(x, ref)
    # a scalar depth, a single K
    x1 = pixel_to_camera(K[0], uv, 2.0)
    torch.testing.assert_close(x1[..., 2], torch.full((3, 2), 2.0, dtype=D64))


def test_pixel_to_ray_broadcasting_matches_loop():
    g = torch.Generator().manual_seed(1)
    c2w = _rand_c2w(g, 3)
    K = torch.tensor([[40.0, 0, 20], [0, 40.0, 15], [0, 0, 1]], dtype=D64)
    uv = torch.rand(7, 1, 2, generator=g, dtype=D64) * 30  # (7, 1) x (3,) -> (7, 3)
    o, d = pixel_to_ray(K, c2w, uv)
    assert o.shape == d.shape == (7, 3, 3)
    for a in range(7):
        for b in range(3):
            xc = torch.tensor([(uv[a, 0, 0] - 20) / 40, (uv[a, 0, 1] - 15) / 40, 1.0], dtype=D64)
            dw = c2w[b, :3, :3] @ xc
            torch.testing.assert_close(d[a, b], dw / dw.norm())
            torch.testing.assert_close(o[a, b], c2w[b, :3, 3])


def test_rays_from_pixels_and_camera_rays_agree():
    cams = Cameras.from_focal(30.0, orbit_poses(4, 4.0, dtype=D64), 12, 16)
    full = camera_rays(cams, 2, 2.0, 6.0)
    assert full.shape == (12, 16) and full.pixels.shape == (12, 16, 2)
    uv = torch.tensor([[0.5, 0.5], [15.5, 11.5], [7.5, 3.5]], dtype=D64)
    r = rays_from_pixels(cams, torch.tensor([2, 2, 2]), uv, 2.0, 6.0)
    # pixel (row, col) = (v - .5, u - .5)
    for k, (u, v) in enumerate(uv.tolist()):
        i, j = int(v - 0.5), int(u - 0.5)
        torch.testing.assert_close(r.directions[k], full.directions[i, j])
        torch.testing.assert_close(full.pixels[i, j], uv[k])
    assert r.camera_indices.flatten().tolist() == [2, 2, 2]
    assert camera_rays(cams, -1, 2.0, 6.0).camera_indices.flatten()[0].item() == 3


# ---------------------------------------------------------------------------------------------
# RayBundle bookkeeping


def _bundle(shape, gen):
    n = int(np.prod(shape))
    o = torch.randn(n, 3, generator=gen)
    d = torch.nn.functional.normalize(torch.randn(n, 3, generator=gen), dim=-1)
    near = torch.rand(n, generator=gen)
    far = near + 1 + torch.rand(n, generator=gen)
    cam = torch.randint(0, 5, (n, 1), generator=gen)
    pix = torch.rand(n, 2, generator=gen) * 10
    return RayBundle.from_tensors(o, d, near, far, camera_indices=cam, pixels=pix).reshape(*shape)


def _fields(b):
    return [b.origins, b.directions, b.near, b.far, b.camera_indices, b.pixels]


def test_image_coordinates_are_normalised_pixel_centres_in_reshape_order():
    H, W = 3, 5
    coords = image_coordinates(H, W, dtype=D64)
    assert coords.shape == (H * W, 2) and coords.dtype == D64
    # row r * W + c of image.reshape(-1, C) is pixel (row r, column c): x = (c + 0.5) / W, y = (r + 0.5) / H
    r, c = 2, 3
    assert coords[r * W + c].tolist() == [(c + 0.5) / W, (r + 0.5) / H]
    assert torch.allclose(coords, (pixel_centers(H, W, dtype=D64) / torch.tensor([W, H], dtype=D64)).reshape(-1, 2))
    assert 0 < float(coords.min()) and float(coords.max()) < 1


def test_image_coordinates_keep_their_old_import():
    from toolkit.pipelines.fit_image import image_coordinates as old

    assert old is image_coordinates


def test_raybundle_from_tensors_broadcasts_bounds():
    rays = RayBundle.from_tensors(torch.zeros(4, 3), torch.tensor([[0.0, 0, 1]]).expand(4, 3), 2.0, torch.arange(4.0) + 3)
    assert rays.near.shape == rays.far.shape == (4, 1)
    assert rays.near.flatten().tolist() == [2.0] * 4 and rays.far.flatten().tolist() == [3.0, 4.0, 5.0, 6.0]


def test_raybundle_reshape_index_keep_fields_together():
    g = torch.Generator().manual_seed(2)
    b = _bundle((6, 5), g)
    assert b.shape == (6, 5) and len(b) == 6 and b.numel() == 30
    flat = b.flatten()
    assert flat.shape == (30,)
    for fb, ff in zip(_fields(b), _fields(flat)):
        torch.testing.assert_close(fb.reshape(30, -1), ff, rtol=0, atol=0)
    sub = b[2:4, 1]
    assert sub.shape == (2,)
    for fs, fb in zip(_fields(sub), _fields(b)):
        torch.testing.assert_close(fs, fb[2:4, 1], rtol=0, atol=0)
    one = flat[7]
    assert one.shape == () and one.near.shape == (1,)
    torch.testing.assert_close(one.far, b.far[1, 2], rtol=0, atol=0)
    mask = flat.near[:, 0] > 0.5
    picked = flat[mask]
    assert picked.numel() == int(mask.sum())
    torch.testing.assert_close(picked.pixels, flat.pixels[mask], rtol=0, atol=0)
    back = flat.reshape(3, 10)
    torch.testing.assert_close(back.origins.reshape(30, 3), flat.origins, rtol=0, atol=0)


@pytest.mark.parametrize("chunk", [1, 7, 30, 64])
def test_raybundle_split_concatenates_back(chunk):
    g = torch.Generator().manual_seed(3)
    b = _bundle((6, 5), g)
    chunks = list(b.split(chunk))
    assert [c.numel() for c in chunks] == [min(chunk, 30 - s) for s in range(0, 30, chunk)]
    cat = RayBundle.cat(chunks)
    for fc, ff in zip(_fields(cat), _fields(b.flatten())):
        torch.testing.assert_close(fc, ff, rtol=0, atol=0)


def test_raybundle_cat_drops_missing_optional_fields():
    g = torch.Generator().manual_seed(4)
    a = _bundle((3,), g)
    b = RayBundle.from_tensors(torch.zeros(2, 3), torch.tensor([[0.0, 0, 1]]).expand(2, 3), 0.0, 1.0)
    c = RayBundle.cat([a, b])
    assert c.shape == (5,) and c.pixels is None and c.camera_indices is None


# ---------------------------------------------------------------------------------------------
# intersect_aabb against brute force


def test_intersect_aabb_against_brute_force():
    g = torch.Generator().manual_seed(5)
    n = 300
    o = torch.randn(n, 3, generator=g, dtype=D64) * 2.5
    d = torch.nn.functional.normalize(torch.randn(n, 3, generator=g, dtype=D64), dim=-1)
    # aim half of the rays at random points around the box, so both hits and misses are common
    aim = torch.randn(n // 2, 3, generator=g, dtype=D64) * 1.2
    d[n // 2:] = torch.nn.functional.normalize(aim - o[n // 2:], dim=-1)
    # include axis-parallel directions (zero components) and an origin inside the box
    d[:20] = torch.tensor([1.0, 0.0, 0.0], dtype=D64)
    d[20:40] = torch.tensor([0.0, -1.0, 0.0], dtype=D64)
    o[40] = 0.0
    near = torch.rand(n, generator=g, dtype=D64) * 0.5
    far = near + 1.0 + 4.0 * torch.rand(n, generator=g, dtype=D64)
    rays = RayBundle.from_tensors(o, d, near, far)
    lo = torch.tensor([-1.0, -0.5, -0.8], dtype=D64)
    hi = torch.tensor([1.2, 0.7, 0.9], dtype=D64)
    clipped, hit = intersect_aabb(rays, torch.cat([lo, hi]))
    assert hit.shape == (n, 1) and clipped.near.shape == (n, 1)

    # brute force: dense points on [near, far], which are inside the box
    m = 20001
    ts = near[:, None] + (far - near)[:, None] * torch.linspace(0, 1, m, dtype=D64)
    p = o[:, None] + d[:, None] * ts[..., None]
    inside = ((p >= lo) & (p <= hi)).all(-1)
    step = ((far - near) / (m - 1))
    any_in = inside.any(-1)
    # rays that graze the box within a step are ambiguous: skip them in the hit comparison
    length = torch.where(hit[:, 0], clipped.far[:, 0] - clipped.near[:, 0], torch.zeros(n, dtype=D64))
    unambiguous = (length > 3 * step) | ~hit[:, 0]
    assert bool((hit[:, 0][unambiguous] == any_in[unambiguous]).all())
    assert int(hit.sum()) > 30 and int((~hit).sum()) > 30  # both cases exercised
    t_in = torch.where(inside, ts, torch.full_like(ts, math.inf)).amin(-1)
    t_out = torch.where(inside, ts, torch.full_like(ts, -math.inf)).amax(-1)
    h = hit[:, 0] & any_in
    assert bool(((clipped.near[h, 0] - t_in[h]).abs() <= step[h] * 1.01).all())
    assert bool(((clipped.far[h, 0] - t_out[h]).abs() <= step[h] * 1.01).all())
    # misses get a zero-length interval inside [near, far]
    miss = ~hit[:, 0]
    torch.testing.assert_close(clipped.near[miss], clipped.far[miss])
    assert bool((clipped.near >= near[:, None] - 1e-12).all() and (clipped.far <= far[:, None] + 1e-12).all())
    # the ray from inside the box starts at its own near
    assert bool(hit[40]) and float(clipped.near[40]) == pytest.approx(float(near[40]))


# ---------------------------------------------------------------------------------------------
# PixelRaySampler


def _small_scene(n_img=6, H=10, W=14, seed=0):
    g = torch.Generator().manual_seed(seed)
    images = torch.rand(n_img, H, W, 3, generator=g)
    cams = Cameras.from_focal(15.0, orbit_poses(n_img, 4.0, dtype=D64), H, W)
    return images, cams


def test_pixel_ray_sampler_colours_match_pixels_and_rays_go_through_them():
    images, cams = _small_scene()
    sampler = PixelRaySampler(images, cams, 2.0, 6.0, generator=torch.Generator().manual_seed(1))
    rays, rgb = sampler.sample(500)
    assert rays.shape == (500,) and rgb.shape == (500, 3)
    cam = rays.camera_indices[:, 0]
    uv = rays.pixels
    # pixel centres
    torch.testing.assert_close(uv - uv.floor(), torch.full_like(uv, 0.5))
    col, row = uv[:, 0].floor().long(), uv[:, 1].floor().long()
    torch.testing.assert_close(rgb, images[cam, row, col], rtol=0, atol=0)
    # each ray really passes through that pixel: re-project a point on it with OpenCV
    for k in range(0, 500, 25):
        c2w = cams.c2w[cam[k]].numpy()
        w2c = np.linalg.inv(c2w)
        rvec, _ = cv2.Rodrigues(w2c[:3, :3])
        p = (rays.origins[k] + 3.0 * rays.directions[k]).numpy().reshape(1, 1, 3)
        uv_cv, _ = cv2.projectPoints(p, rvec, w2c[:3, 3].copy(), cams.K[cam[k]].numpy(), None)
        np.testing.assert_allclose(uv_cv[0, 0], uv[k].numpy(), atol=1e-8)
    assert bool((rays.near == 2.0).all() and (rays.far == 6.0).all())


def test_pixel_ray_sampler_is_reproducible_with_generator():
    images, cams = _small_scene()
    a = PixelRaySampler(images, cams, 2.0, 6.0, generator=torch.Generator().manual_seed(9)).sample(64)
    b = PixelRaySampler(images, cams, 2.0, 6.0, generator=torch.Generator().manual_seed(9)).sample(64)
    torch.testing.assert_close(a[0].pixels, b[0].pixels, rtol=0, atol=0)
    torch.testing.assert_close(a[1], b[1], rtol=0, atol=0)


def test_pixel_ray_sampler_global_sampling_is_uniform_over_images_and_pixels():
    images, cams = _small_scene(n_img=8, H=6, W=5)
    sampler = PixelRaySampler(images, cams, 2.0, 6.0, generator=torch.Generator().manual_seed(2))
    n = 40000
    rays, _ = sampler.sample(n)
    cam = rays.camera_indices[:, 0]
    counts = torch.bincount(cam, minlength=8).double()
    exp = n / 8
    chi2 = float(((counts - exp) ** 2 / exp).sum())
    # chi-square, 7 degrees of freedom: the 0.999 quantile is 24.32 (tables); a wrong sampler
    # (e.g. one image over-weighted by 10%) gives chi2 ~ 60
    assert chi2 < 24.32, (chi2, counts.tolist())
    # pixels within images too: 30 cells, 29 dof, 0.999 quantile 58.30
    pix = (rays.pixels[:, 1].floor() * 5 + rays.pixels[:, 0].floor()).long()
    pc = torch.bincount(pix, minlength=30).double()
    e2 = n / 30
    assert float(((pc - e2) ** 2 / e2).sum()) < 58.30
    # per-image mode: the same number from every image
    r2, _ = sampler.sample(40, per_image=True)
    assert torch.bincount(r2.camera_indices[:, 0], minlength=8).tolist() == [5] * 8
    r3, c3 = sampler.sample_image(3, 20)
    assert r3.camera_indices.flatten().tolist() == [3] * 20
    col, row = r3.pixels[:, 0].floor().long(), r3.pixels[:, 1].floor().long()
    torch.testing.assert_close(c3, images[3, row, col], rtol=0, atol=0)


def test_pixel_ray_sampler_on_lego(lego_npz):
    """Real data: colours come from the stored images at the rays' pixels; rays start at the camera centres."""
    images = torch.from_numpy(lego_npz["images_train"][:5]).float() / 255.0
    c2w = torch.from_numpy(lego_npz["c2ws_train"][:5])
    H, W = images.shape[1:3]
    cams = Cameras.from_focal(float(lego_npz["focal"]), c2w, H, W)
    rays, rgb = PixelRaySampler(images, cams, 2.0, 6.0, generator=torch.Generator().manual_seed(0)).sample(2000)
    cam = rays.camera_indices[:, 0]
    col, row = rays.pixels[:, 0].floor().long(), rays.pixels[:, 1].floor().long()
    raw = torch.from_numpy(lego_npz["images_train"][:5])[cam, row, col].float() / 255.0
    torch.testing.assert_close(rgb, raw, rtol=0, atol=0)
    torch.testing.assert_close(rays.origins, c2w[cam, :3, 3])
    assert set(cam.tolist()) == {0, 1, 2, 3, 4}


@pytest.mark.parametrize("shapes", [((5, 1), (3,)), ((), (2, 2)), ((2, 1, 4), (3, 1), (1,)), ((0,), (1,)), ((7,),)])
def test_broadcast_shapes_matches_torch(shapes):
    assert broadcast_shapes(*shapes) == torch.broadcast_shapes(*shapes)


def test_broadcast_shapes_rejects_mismatch():
    with pytest.raises(ValueError, match="do not broadcast"):
        broadcast_shapes((2, 3), (4,))
