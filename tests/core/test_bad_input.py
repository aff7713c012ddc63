"""Bad input: every public entry point rejects it with a ValueError/TypeError whose message names the
offending argument, and it does so before any work (the kornia / torch kernels behind the check are
replaced by tripwires that fail the test if reached)."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

import toolkit.cameras as cameras_mod
import toolkit.rays as rays_mod
import toolkit.rendering as rendering_mod
import toolkit.samplers as samplers_mod
from toolkit.cameras import Cameras, interpolate_poses, intrinsics_from_focal, look_at, orbit_poses, scale_intrinsics
from toolkit.encodings import SinusoidalEncoding
from toolkit.fields import MLP, NeRFField, NeuralField2D
from toolkit.data import PixelRaySampler
from toolkit.occupancy import intersect_aabb
from toolkit.rays import RayBundle, pixel_to_camera, pixel_to_ray, rays_from_pixels, transform
from toolkit.rendering import VolumeRenderer, render_depth, render_rgb, volume_weights
from toolkit.samplers import PDFSampler, StratifiedSampler, sample_pdf


def _tripwire(name):
    def boom(*args, **kwargs):
        raise AssertionError(f"{name} ran before the input check")

    return boom


@pytest.fixture
def no_work(monkeypatch):
    """Replace the kernels the library calls after its checks with tripwires."""
    monkeypatch.setattr(rays_mod, "pixel_to_camera", _tripwire("pixel_to_camera"))  # pixel_to_ray past its checks
    monkeypatch.setattr(rays_mod, "transform_points", _tripwire("transform_points"))
    monkeypatch.setattr(cameras_mod, "camtoworld_graphics_to_vision_4x4", _tripwire("graphics_to_vision"))
    monkeypatch.setattr(cameras_mod, "camtoworld_vision_to_graphics_4x4", _tripwire("vision_to_graphics"))
    monkeypatch.setattr(cameras_mod, "Se3", None)  # interpolate_poses must not reach kornia's Se3
    monkeypatch.setattr(samplers_mod.torch, "searchsorted", _tripwire("searchsorted"))
    yield


def test_tripwires_are_armed(no_work):
    """The tripwires do fire on valid input, so the tests below really check the order."""
    K = intrinsics_from_focal(10.0, 8, 8)
    with pytest.raises(AssertionError, match="ran before the input check"):
        pixel_to_ray(K, torch.eye(4), torch.zeros(2, 2))
    with pytest.raises(AssertionError, match="ran before the input check"):
        Cameras.from_focal(10.0, torch.eye(4), 8, 8, convention="opengl")
    with pytest.raises(AssertionError, match="ran before the input check"):
        sample_pdf(torch.linspace(0, 1, 5).expand(2, 5), torch.ones(2, 4), 3)
    with pytest.raises((TypeError, AttributeError)):
        interpolate_poses(torch.eye(4), torch.eye(4), torch.zeros(1))


def _good_c2w(n=2):
    return orbit_poses(n, 4.0)


# ---------------------------------------------------------------------------------------------
# wrong shapes / types


@pytest.mark.parametrize(
    "call, exc, pattern",
    [
        (lambda: pixel_to_ray(torch.eye(3), torch.eye(4), torch.zeros(5, 3)), ValueError, r"uv must have shape \(\.\.\., 2\)"),
        (lambda: pixel_to_ray(torch.eye(3), torch.eye(3), torch.zeros(5, 2)), ValueError, r"c2w must have shape \(\.\.\., 4, 4\)"),
        (lambda: pixel_to_ray(torch.eye(4), torch.eye(4), torch.zeros(5, 2)), ValueError, r"K must have shape \(\.\.\., 3, 3\)"),
        (lambda: pixel_to_ray(torch.eye(3), torch.eye(4), np.zeros((5, 2))), TypeError, r"uv must be a torch\.Tensor"),
        (lambda: pixel_to_camera(torch.eye(3), torch.zeros(4), 1.0), ValueError, r"uv must have shape"),
        (lambda: transform(torch.eye(4), torch.zeros(5, 4)), ValueError, r"x_c must have shape \(\.\.\., 3\)"),
        (lambda: transform(np.eye(4), torch.zeros(5, 3)), TypeError, r"c2w must be a torch\.Tensor"),
    ],
)
def test_ray_functions_reject_bad_shapes(no_work, call, exc, pattern):
    with pytest.raises(exc, match=pattern):
        call()


def test_cameras_reject_bad_shapes(no_work):
    c2w = _good_c2w()
    with pytest.raises(ValueError, match=r"K must have shape \(B, 3, 3\)"):
        Cameras(torch.zeros(2, 3, 4), c2w, 10, 10)
    with pytest.raises(ValueError, match=r"c2w must have shape \(B, 4, 4\)"):
        Cameras(torch.eye(3).expand(2, 3, 3), c2w[:, :3], 10, 10)
    with pytest.raises(ValueError, match=r"K and c2w must hold the same number"):
        Cameras(torch.eye(3).expand(3, 3, 3), c2w, 10, 10)
    with pytest.raises(TypeError, match=r"c2w must be a torch\.Tensor"):
        Cameras.from_focal(10.0, c2w.numpy(), 10, 10)
    with pytest.raises(ValueError, match=r"height must be a positive integer"):
        Cameras.from_focal(10.0, c2w, 0, 10)
    with pytest.raises(ValueError, match=r"width must be a positive integer"):
        Cameras.from_focal(10.0, c2w, 10, -3)
    with pytest.raises(ValueError, match=r"focal must be positive"):
        Cameras.from_focal(-1.0, c2w, 10, 10)
    with pytest.raises(ValueError, match=r"focal holds NaN"):
        intrinsics_from_focal(math.nan, 10, 10)
    with pytest.raises(ValueError, match=r"K holds NaN"):
        Cameras(torch.full((2, 3, 3), math.nan), c2w, 10, 10)
    with pytest.raises(ValueError, match=r"convention must be 'opencv' or 'opengl'"):
        Cameras.from_focal(10.0, c2w, 10, 10, convention="blender")
    with pytest.raises(ValueError, match=r"points must have shape \(\.\.\., 3\)"):
        Cameras.from_focal(10.0, c2w, 10, 10).project(torch.zeros(2, 5, 2))
    with pytest.raises(ValueError, match=r"height must be a positive integer"):
        Cameras.from_focal(10.0, c2w, 10, 10).resize(0, 5)
    with pytest.raises(ValueError, match=r"scale factors must be positive, got sx=-1"):
        scale_intrinsics(torch.eye(3), -1.0)


def test_raybundle_rejects_bad_shapes_and_bounds():
    o, d = torch.zeros(4, 3), torch.tensor([[0.0, 0, 1]]).expand(4, 3)
    with pytest.raises(ValueError, match=r"origins must have shape \(\.\.\., 3\)"):
        RayBundle.from_tensors(torch.zeros(4, 2), d, 0.0, 1.0)
    with pytest.raises(ValueError, match=r"origins .* and directions .* differ in shape"):
        RayBundle.from_tensors(o, d[:3], 0.0, 1.0)
    with pytest.raises(ValueError, match=r"near must have shape"):
        RayBundle(o, d, torch.zeros(4), torch.ones(4, 1))
    # near > far
    with pytest.raises(ValueError, match=r"near must not exceed far"):
        RayBundle.from_tensors(o, d, 6.0, 2.0)
    with pytest.raises(ValueError, match=r"near must not exceed far"):
        RayBundle.from_tensors(o, d, torch.tensor([1.0, 2.0, 5.0, 1.0]), torch.tensor([2.0, 3.0, 4.0, 2.0]))
    with pytest.raises(ValueError, match=r"near must be non-negative"):
        RayBundle.from_tensors(o, d, -1.0, 2.0)
    with pytest.raises(ValueError, match=r"near holds NaN"):
        RayBundle.from_tensors(o, d, math.nan, 2.0)
    with pytest.raises(ValueError, match=r"far holds NaN or inf"):
        RayBundle.from_tensors(o, d, 0.0, math.inf)
    rays = RayBundle.from_tensors(o, d, 0.0, 1.0)
    with pytest.raises(ValueError, match=r"aabb must have shape \(6,\)"):
        intersect_aabb(rays, torch.zeros(2, 3))
    with pytest.raises(ValueError, match=r"chunk_size must be a positive integer"):
        list(rays.split(0))


def test_rays_from_pixels_and_sampler_reject_bad_input(no_work):
    cams = Cameras.from_focal(10.0, _good_c2w(2), 8, 8)
    with pytest.raises(ValueError, match=r"uv must have shape \(\.\.\., 2\)"):
        rays_from_pixels(cams, torch.tensor([0]), torch.zeros(1, 3), 0.0, 1.0)
    with pytest.raises(TypeError, match=r"camera_indices must be a torch\.Tensor"):
        rays_from_pixels(cams, [0], torch.zeros(1, 2), 0.0, 1.0)
    with pytest.raises(ValueError, match=r"images must have shape \(N, H, W, C\)"):
        PixelRaySampler(torch.rand(2, 8, 8), cams, 0.0, 1.0)
    with pytest.raises(ValueError, match=r"got 3 images but 2 cameras"):
        PixelRaySampler(torch.rand(3, 8, 8, 3), cams, 0.0, 1.0)
    with pytest.raises(ValueError, match=r"images are 8x9 but cameras are 8x8"):
        PixelRaySampler(torch.rand(2, 8, 9, 3), cams, 0.0, 1.0)
    with pytest.raises(ValueError, match=r"\bn must be a positive integer"):
        PixelRaySampler(torch.rand(2, 8, 8, 3), cams, 0.0, 1.0).sample(0)


# ---------------------------------------------------------------------------------------------
# poses: non-finite and non-rigid


def _bad_poses():
    base = _good_c2w(1)[0].double()
    scaled = base.clone()
    scaled[:3, :3] *= 1.05
    sheared = base.clone()
    sheared[:3, :3] = sheared[:3, :3] @ torch.tensor([[1.0, 0.2, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]], dtype=torch.float64)
    reflected = base.clone()
    reflected[:3, 0] *= -1
    last_row = base.clone()
    last_row[3] = torch.tensor([0.0, 0.0, 0.1, 1.0])
    homog = base.clone() * 2.0  # a scaled homogeneous matrix: last row [0, 0, 0, 2]
    nan = base.clone()
    nan[0, 3] = math.nan
    inf = base.clone()
    inf[1, 1] = math.inf
    return [
        ("scaled", scaled, r"c2w is not a rigid transform: its rotation block is not orthonormal"),
        ("sheared", sheared, r"c2w is not a rigid transform: its rotation block is not orthonormal"),
        ("reflected", reflected, r"c2w is not a rigid transform: its rotation block is a reflection"),
        ("last_row", last_row, r"c2w is not a rigid transform: last row must be \[0, 0, 0, 1\]"),
        ("homogeneous_scale", homog, r"c2w is not a rigid transform: last row"),
        ("nan", nan, r"c2w holds NaN or inf"),
        ("inf", inf, r"c2w holds NaN or inf"),
    ]


@pytest.mark.parametrize("kind, pose, pattern", _bad_poses(), ids=[p[0] for p in _bad_poses()])
@pytest.mark.parametrize("convention", ["opencv", "opengl"])
def test_cameras_reject_bad_poses(no_work, kind, pose, pattern, convention):
    good = _good_c2w(3).double()
    batch = torch.stack([good[0], pose, good[2]])  # one bad pose in a batch
    with pytest.raises(ValueError, match=pattern):
        Cameras.from_focal(50.0, batch, 20, 20, convention=convention)
    with pytest.raises(ValueError, match=pattern):
        Cameras.from_K(intrinsics_from_focal(50.0, 20, 20, dtype=torch.float64), pose, 20, 20, convention=convention)


@pytest.mark.parametrize("kind, pose, pattern", _bad_poses(), ids=[p[0] for p in _bad_poses()])
def test_interpolate_poses_rejects_bad_poses(no_work, kind, pose, pattern):
    good = _good_c2w(1)[0].double()
    with pytest.raises(ValueError, match=pattern.replace("c2w", "c2w_a")):
        interpolate_poses(pose, good, torch.linspace(0, 1, 3))
    with pytest.raises(ValueError, match=pattern.replace("c2w", "c2w_b")):
        interpolate_poses(good, pose, torch.linspace(0, 1, 3))


def test_interpolate_poses_rejects_bad_shapes_and_ts(no_work):
    good = _good_c2w(2)
    with pytest.raises(ValueError, match=r"c2w_a and c2w_b must each have shape \(4, 4\)"):
        interpolate_poses(good, good, torch.linspace(0, 1, 3))
    with pytest.raises(TypeError, match=r"ts must be a torch\.Tensor"):
        interpolate_poses(good[0], good[1], [0.0, 1.0])


def test_look_at_and_orbit_reject_bad_input():
    z = torch.zeros(3)
    up = torch.tensor([0.0, 0.0, 1.0])
    with pytest.raises(ValueError, match=r"eye holds NaN"):
        look_at(torch.tensor([math.nan, 0.0, 1.0]), z, up)
    with pytest.raises(ValueError, match=r"target must have shape \(\.\.\., 3\)"):
        look_at(torch.ones(3), torch.zeros(2), up)
    with pytest.raises(ValueError, match=r"eye and target must differ"):
        look_at(z, z, up)
    with pytest.raises(ValueError, match=r"up must not be parallel"):
        look_at(torch.tensor([0.0, 0.0, 3.0]), z, up)
    with pytest.raises(ValueError, match=r"radius must be positive"):
        orbit_poses(4, 0.0)
    with pytest.raises(ValueError, match=r"elevation_deg must lie in \(-90, 90\)"):
        orbit_poses(4, 1.0, elevation_deg=90.0)
    with pytest.raises(ValueError, match=r"\bn must be a positive integer"):
        orbit_poses(0, 1.0)


# ---------------------------------------------------------------------------------------------
# samplers, rendering, encodings, fields


def _flat_rays(n=3):
    return RayBundle.from_tensors(torch.zeros(n, 3), torch.tensor([[0.0, 0, 1]]).expand(n, 3), 2.0, 6.0)


def test_samplers_reject_bad_input(no_work):
    with pytest.raises(ValueError, match=r"num_samples must be a non-negative integer"):
        StratifiedSampler(-1)
    with pytest.raises(ValueError, match=r"num_samples must be a positive integer"):
        PDFSampler(0)
    with pytest.raises(TypeError, match=r"rays must be a RayBundle"):
        StratifiedSampler(4)(torch.zeros(3, 3))
    with pytest.raises(ValueError, match=r"flat RayBundle.*rays\.flatten\(\)"):
        StratifiedSampler(4)(_flat_rays(6).reshape(2, 3))
    bins = torch.linspace(0, 1, 5).expand(2, 5)
    with pytest.raises(ValueError, match=r"bins must have shape \(N, S \+ 1\) for weights \(N, S\)"):
        sample_pdf(bins, torch.ones(2, 5), 4)
    with pytest.raises(ValueError, match=r"bins must have shape"):
        sample_pdf(bins, torch.ones(3, 4), 4)
    with pytest.raises(ValueError, match=r"num_samples must be a non-negative integer"):
        sample_pdf(bins, torch.ones(2, 4), -2)
    with pytest.raises(TypeError, match=r"weights must be a torch\.Tensor"):
        sample_pdf(bins, np.ones((2, 4)), 4)


def test_rendering_rejects_bad_shapes():
    with pytest.raises(ValueError, match=r"sigmas and deltas must have the same shape"):
        volume_weights(torch.ones(2, 4), torch.ones(2, 5))
    with pytest.raises(TypeError, match=r"sigmas must be a torch\.Tensor"):
        volume_weights(np.ones((2, 4)), torch.ones(2, 4))
    w = torch.full((2, 4), 0.1)
    with pytest.raises(ValueError, match=r"rgbs must have shape \(\.\.\., S, C\)"):
        render_rgb(w, torch.ones(2, 5, 3))
    with pytest.raises(ValueError, match=r"t_mids must have the shape of weights"):
        render_depth(w, torch.ones(2, 3))
    samples = StratifiedSampler(4, jitter=False)(_flat_rays(2))
    with pytest.raises(ValueError, match=r"unknown outputs \['normal'\]"):
        VolumeRenderer()(torch.ones(2, 4), None, samples, outputs=("depth", "normal"))


def test_rendering_checks_before_work(monkeypatch):
    monkeypatch.setattr(rendering_mod.torch, "cumsum", _tripwire("cumsum"))
    with pytest.raises(AssertionError, match="ran before"):  # armed
        volume_weights(torch.ones(2, 4), torch.ones(2, 4))
    with pytest.raises(ValueError, match=r"sigmas and deltas"):
        volume_weights(torch.ones(2, 4), torch.ones(2, 5))


@pytest.mark.parametrize("L", [-1, -5])
def test_negative_frequencies_raise(L):
    with pytest.raises(ValueError, match=r"num_frequencies \(L\) must be >= 0"):
        SinusoidalEncoding(3, L)
    with pytest.raises(ValueError, match=r"num_frequencies"):
        NeRFField(position_frequencies=L)
    with pytest.raises(ValueError, match=r"num_frequencies"):
        NeRFField(direction_frequencies=L)
    with pytest.raises(ValueError, match=r"num_frequencies"):
        NeuralField2D(num_frequencies=L)


def test_fields_reject_bad_shapes():
    f = NeRFField(width=16, depth=2, skips=())
    with pytest.raises(ValueError, match=r"positions must have shape \(\.\.\., 3\)"):
        f(torch.zeros(4, 2), torch.zeros(4, 3))
    with pytest.raises(ValueError, match=r"directions must have shape \(\.\.\., 3\)"):
        f(torch.zeros(4, 3), torch.zeros(4, 2))
    with pytest.raises(ValueError, match=r"positions must have shape"):
        f.density(torch.zeros(4, 4))
    with pytest.raises(ValueError, match=r"uv must have shape \(\.\.\., 2\)"):
        NeuralField2D(width=8)(torch.zeros(4, 3))
    with pytest.raises(ValueError, match=r"in_dim must be a positive integer"):
        SinusoidalEncoding(0, 4)
    with pytest.raises(ValueError, match=r"width must be a positive integer"):
        MLP(3, 0, 2)
    with pytest.raises(ValueError, match=r"density activation must be 'relu' or 'softplus'"):
        NeRFField(density_activation="exp")
