"""Camera corrections: the exp map and its side, gradients from the rendered colour to the poses, Umeyama."""

from __future__ import annotations

import math

import pytest
import torch
from kornia.geometry.liegroup import So3
from torch.func import functional_call

from toolkit.camera_opt import (CameraCorrection, align_cameras, align_umeyama, perturb_poses, pose_errors,
                                refined_frame_alignment, rotation_angle_deg)
from toolkit.cameras import Cameras, orbit_poses
from toolkit.models import build_model
from toolkit.rays import rays_from_pixels


def _cams(n=4, size=12, dtype=torch.float64):
    return Cameras.from_focal(14.0, orbit_poses(n, 3.0, dtype=dtype), size, size)


def _rays(cams, n=6, seed=0):
    g = torch.Generator().manual_seed(seed)
    idx = torch.randint(0, len(cams), (n,), generator=g)
    uv = torch.rand(n, 2, generator=g, dtype=cams.c2w.dtype) * (cams.width - 2) + 1
    return rays_from_pixels(cams, idx, uv, 1.0, 5.0)


def test_correction_multiplies_on_the_right_in_the_camera_frame():
    c2w = orbit_poses(3, 4.0, dtype=torch.float64)
    corr = CameraCorrection(3, translation_scale=2.0).double()
    with torch.no_grad():
        corr.tangent[0, :3] = torch.tensor([0.0, 0.0, 0.05])  # forward along the camera's own z
        corr.tangent[2, 3:] = torch.tensor([0.02, -0.01, 0.03])
    out = corr.corrected(c2w).detach()
    # frame 0 moved forward by 0.05 * 2.0 along its optical axis; orientation unchanged
    assert torch.allclose(out[0, :3, 3], c2w[0, :3, 3] + 0.1 * c2w[0, :3, 2], atol=1e-12)
    assert torch.allclose(out[0, :3, :3], c2w[0, :3, :3], atol=1e-12)
    # frame 2 turned about its own centre by |ω| (the centre stays)
    assert torch.allclose(out[2, :3, 3], c2w[2, :3, 3], atol=1e-12)
    expected = math.degrees(math.sqrt(0.02 ** 2 + 0.01 ** 2 + 0.03 ** 2))
    assert float(rotation_angle_deg(c2w[2, :3, :3], out[2, :3, :3])) == pytest.approx(expected, rel=1e-6)
    assert torch.equal(out[1], c2w[1])


def test_pivot_turns_each_camera_about_its_point_on_the_optical_axis():
    c2w = orbit_poses(3, 4.0, dtype=torch.float64)
    corr = CameraCorrection(3, translation_scale=2.0, pivot_depths=[4.0, 2.0, 0.0]).double()
    with torch.no_grad():
        corr.tangent[:, 3:] = torch.tensor([0.03, -0.02, 0.01])
    out = corr.corrected(c2w).detach()
    for i, depth in enumerate((4.0, 2.0, 0.0)):
        pivot = c2w[i, :3, 3] + depth * c2w[i, :3, 2]  # the world point at that depth on the axis
        # the pivot keeps its camera coordinates (0, 0, depth): the camera orbits it
        cam = torch.linalg.inv(out[i]) @ torch.cat([pivot, pivot.new_ones(1)])
        assert torch.allclose(cam[:3], torch.tensor([0.0, 0.0, depth], dtype=torch.float64), atol=1e-12)
        # the orientation turns by |ω| whatever the pivot
        assert float(rotation_angle_deg(c2w[i, :3, :3], out[i, :3, :3])) == pytest.approx(
            math.degrees(math.sqrt(0.03 ** 2 + 0.02 ** 2 + 0.01 ** 2)), rel=1e-6)
    # the centre moves by depth * |ω| (to first order); depth 0 keeps it
    shift = (out[:, :3, 3] - c2w[:, :3, 3]).norm(dim=-1)
    assert float(shift[0]) == pytest.approx(4.0 * math.sqrt(0.03 ** 2 + 0.02 ** 2), rel=1e-3)
    assert float(shift[2]) < 1e-12
    assert torch.allclose(corr.translation().double(), shift, atol=1e-6)
    # the pivots travel with the settings (a checkpoint rebuilds the same correction)
    again = CameraCorrection(**corr.settings()).double()
    again.load_state_dict(corr.state_dict())
    assert torch.allclose(again.corrected(c2w), out, atol=1e-12)
    with pytest.raises(ValueError, match="pivot_depths"):
        CameraCorrection(3, pivot_depths=[1.0, 2.0])


def test_remove_common_motion_keeps_only_what_frames_do_differently():
    corr = CameraCorrection(4).double()
    g = torch.Generator().manual_seed(0)
    with torch.no_grad():
        corr.tangent.copy_(torch.randn(4, 6, generator=g, dtype=torch.float64) * 0.01 + torch.tensor([0.02, 0, 0, 0, -0.01, 0]))
    before = corr.tangent.detach().clone()
    corr.remove_common_motion_()
    assert torch.allclose(corr.tangent.mean(0), torch.zeros(6, dtype=torch.float64), atol=1e-15)
    assert torch.allclose(corr.tangent[1:] - corr.tangent[:1], before[1:] - before[:1], atol=1e-15)


def test_focal_scale_changes_only_fx_fy():
    corr = CameraCorrection(2, refine_focal=True).double()
    with torch.no_grad():
        corr.log_focal.fill_(math.log(1.1))
    K = _cams().K[:2]
    Kc = corr.corrected_K(K).detach()
    assert torch.allclose(Kc[:, 0, 0], 1.1 * K[:, 0, 0]) and torch.allclose(Kc[:, 1, 1], 1.1 * K[:, 1, 1])
    assert torch.equal(Kc[:, :, 2], K[:, :, 2])


MODELS = {
    "vanilla": {"model": "vanilla", "width": 16, "depth": 2, "skips": [], "num_samples": 12, "position_frequencies": 2,
                "direction_frequencies": 1},
    "hierarchical": {"model": "hierarchical", "width": 16, "depth": 2, "skips": [], "num_samples": 8,
                     "num_fine_samples": 8, "position_frequencies": 2, "direction_frequencies": 1},
    "fast": {"model": "fast", "resolution": 8, "occupancy_resolution": 4, "num_samples": 24, "sh_degree": 1,
             "aabb": [-1, -1, -1, 1, 1, 1], "early_stop_eps": 0.0},
}


def _model(name):
    torch.manual_seed(0)
    model = build_model(dict(MODELS[name])).double().eval()
    if name == "fast":
        with torch.no_grad():
            model.field.density_grid.table.normal_(0.0, 1.0)
            model.field.color_grid.table.normal_(0.0, 1.0)
    return model


@pytest.mark.parametrize("name", sorted(MODELS))
def test_gradcheck_from_rendered_colour_to_pose_and_focal(name):
    """float64 gradcheck: rendered colour -> samples -> rays -> corrected pose tangent (and focal scale)."""
    model = _model(name)
    cams = _cams()
    rays = _rays(cams)
    corr = CameraCorrection(len(cams), refine_focal=True).double()
    g = torch.Generator().manual_seed(1)
    tangent0 = (torch.randn(len(cams), 6, generator=g, dtype=torch.float64) * 0.01)
    log_f0 = torch.tensor(0.02, dtype=torch.float64)

    def render(tangent, log_focal):
        bundle = functional_call(corr, {"tangent": tangent, "log_focal": log_focal}, (rays, cams))
        return model(bundle, outputs=("rgb", "depth"))["rgb"]

    t = tangent0.clone().requires_grad_()
    f = log_f0.clone().requires_grad_()
    rgb = render(t, f)
    rgb.sum().backward()
    # nonzero and finite for every frame a ray comes from; zero for the others
    used = torch.zeros(len(cams), dtype=torch.bool)
    used[rays.camera_indices.flatten()] = True
    assert torch.isfinite(t.grad).all() and torch.isfinite(f.grad)
    assert (t.grad[used].abs().sum(-1) > 0).all() and (t.grad[~used] == 0).all()
    assert float(f.grad.abs()) > 0
    if name == "hierarchical":
        # the fine samples are placed by the coarse weights, detached (as NeRF does): finite
        # differences see the placement move with the pose, the analytic gradient leaves it out by
        # design, so only nonzero and finite is asked here; the MLP path itself is checked by "vanilla"
        return
    assert torch.autograd.gradcheck(render, (tangent0.clone().requires_grad_(), log_f0.clone().requires_grad_()),
                                    eps=1e-6, atol=1e-6, rtol=1e-4)


def test_voxel_training_step_gives_the_pose_a_gradient_in_float32():
    """The trainer's path (float32, training mode with jitter, occupancy filter, early termination on)."""
    torch.manual_seed(0)
    model = build_model({"model": "fast", "resolution": 16, "occupancy_resolution": 8, "num_samples": 32,
                         "aabb": [-1, -1, -1, 1, 1, 1]}).train()
    with torch.no_grad():
        model.field.density_grid.table.normal_(0.0, 1.0)
        model.field.color_grid.table.normal_(0.0, 1.0)
    cams = _cams(dtype=torch.float32)
    corr = CameraCorrection(len(cams))
    rays = corr.correct_rays(_rays(cams, n=64), cams)
    out = model(rays, generator=torch.Generator().manual_seed(0))
    sum(model.loss_dict(out, torch.rand(64, 3)).values()).backward()
    grad = corr.tangent.grad
    assert grad is not None and torch.isfinite(grad).all() and float(grad.abs().sum()) > 0


def test_correct_rays_at_zero_is_the_samplers_rays():
    cams = _cams(dtype=torch.float32)
    rays = _rays(cams, n=50)
    out = CameraCorrection(len(cams)).correct_rays(rays, cams)
    assert torch.allclose(out.origins, rays.origins, atol=1e-6) and torch.allclose(out.directions, rays.directions, atol=1e-6)
    assert torch.equal(out.near, rays.near) and torch.equal(out.camera_indices, rays.camera_indices)


def test_correct_rays_needs_indices_and_pixels():
    cams = _cams(dtype=torch.float32)
    rays = _rays(cams)
    bare = type(rays).from_tensors(rays.origins, rays.directions, 1.0, 5.0)
    with pytest.raises(ValueError, match="camera_indices and pixels"):
        CameraCorrection(len(cams)).correct_rays(bare, cams)
    with pytest.raises(ValueError, match="frames"):
        CameraCorrection(len(cams) + 1).correct_rays(rays, cams)


def test_umeyama_recovers_a_known_similarity():
    g = torch.Generator().manual_seed(3)
    R0 = So3.exp(torch.tensor([[0.4, 1.1, -0.7]], dtype=torch.float64)).matrix()[0]
    t0 = torch.tensor([0.3, -1.2, 2.0], dtype=torch.float64)
    src = torch.randn(20, 3, generator=g, dtype=torch.float64)
    dst = 0.7 * src @ R0.T + t0
    s, R, t = align_umeyama(src, dst)
    assert s == pytest.approx(0.7, rel=1e-12)
    assert torch.allclose(R, R0, atol=1e-12) and torch.allclose(t, t0, atol=1e-12)
    # rigid fit: s = 1, and the residual is what the scale leaves
    s1, R1, _ = align_umeyama(src, dst, with_scale=False)
    assert s1 == 1.0 and torch.allclose(R1, R0, atol=1e-10)
    # noisy points: the fit is the least-squares one (a perturbed solution is no better)
    noisy = dst + 0.01 * torch.randn(20, 3, generator=g, dtype=torch.float64)
    s, R, t = align_umeyama(src, noisy)
    best = ((s * src @ R.T + t - noisy) ** 2).sum()
    for ds in (1.01, 0.99):
        assert ((ds * s * src @ R.T + t - noisy) ** 2).sum() > best


def test_umeyama_refuses_degenerate_points():
    line = torch.linspace(0, 1, 5, dtype=torch.float64)[:, None] * torch.tensor([[1.0, 2.0, 3.0]], dtype=torch.float64)
    with pytest.raises(ValueError, match="degenerate"):
        align_umeyama(line, line)
    with pytest.raises(ValueError, match="at least 3"):
        align_umeyama(torch.zeros(2, 3), torch.zeros(2, 3))


def test_alignment_maps_given_cameras_into_the_refined_frame():
    given = orbit_poses(10, 4.0, dtype=torch.float64)
    R0 = So3.exp(torch.tensor([[0.05, -0.02, 0.1]], dtype=torch.float64)).matrix()[0]
    refined = align_cameras(given, 1.02, R0, torch.tensor([0.1, 0.2, -0.1], dtype=torch.float64))
    s, R, t = refined_frame_alignment(given, refined)
    moved = align_cameras(given, s, R, t)
    assert torch.allclose(moved, refined, atol=1e-10)
    err = pose_errors(refined, given)
    assert float(err["rotation_deg"].max()) < 1e-6 and float(err["translation"].max()) < 1e-9


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_pose_errors_keep_the_input_dtype(dtype):
    c2w = orbit_poses(6, 4.0, dtype=dtype)
    noisy = perturb_poses(c2w, 2.0, 0.02, seed=0)
    for align in (False, True):
        err = pose_errors(noisy, c2w, align=align)
        assert err["rotation_deg"].dtype == dtype and err["translation"].dtype == dtype
    # computed in float64 either way: the float32 answer is the float64 one, rounded
    exact = pose_errors(noisy.double(), c2w.double(), align=False)
    err = pose_errors(noisy, c2w, align=False)
    assert torch.equal(err["rotation_deg"], exact["rotation_deg"].to(dtype))
    assert torch.equal(err["translation"], exact["translation"].to(dtype))


def test_perturbation_has_the_asked_size_and_the_correction_can_undo_it():
    c2w = orbit_poses(8, 4.0, dtype=torch.float64)
    noisy = perturb_poses(c2w, 3.0, 0.03, seed=0)
    err = pose_errors(noisy, c2w, align=False)
    assert torch.allclose(err["rotation_deg"], torch.full((8,), 3.0, dtype=torch.float64), atol=1e-9)
    assert torch.allclose(err["translation"], torch.full((8,), 0.12, dtype=torch.float64), atol=1e-9)
    # the exact correction exists: δ = log(noisy^-1 c2w); put it in and the poses come back
    from kornia.geometry.liegroup import Se3

    corr = CameraCorrection(8).double()
    with torch.no_grad():
        corr.tangent.copy_(Se3.from_matrix(torch.linalg.inv(noisy) @ c2w).log())
    assert torch.allclose(corr.corrected(noisy).detach(), c2w, atol=1e-9)


@pytest.mark.slow
def test_known_perturbation_converges_back_with_the_field_frozen():
    """Images of a known textured field from 6 cameras; the poses moved by 1.5 deg and 2 % of the camera
    distance (seeded); the correction alone, trained by Adam on the colour (3e-3 decaying 10x over
    250 steps, 1024 rays a step), brings them back.

    Measured (this seed): mean rotation error 1.5 -> 0.060 deg (max 0.17), mean centre error
    0.060 -> 0.0025 units. Tolerances: twice the measured errors.
    """
    from toolkit import value_checks
    from toolkit.data import PixelRaySampler

    torch.manual_seed(0)
    model = build_model({"model": "fast", "resolution": 12, "occupancy_resolution": 8, "num_samples": 32, "sh_degree": 0,
                         "aabb": [-1, -1, -1, 1, 1, 1]}).eval()
    with torch.no_grad():
        g = torch.Generator().manual_seed(0)
        model.field.density_grid.table.copy_(torch.randn(model.field.density_grid.table.shape, generator=g) * 2 - 1)
        model.field.color_grid.table.copy_(torch.randn(model.field.color_grid.table.shape, generator=g) * 2)
    for p in model.parameters():
        p.requires_grad_(False)
    clean = orbit_poses(6, 3.0, elevation_deg=25.0)
    cams = Cameras.from_focal(40.0, clean, 32, 32)
    images = torch.stack([model.render_image(cams, i, 1.0, 5.0)["rgb"] for i in range(6)])
    noisy = perturb_poses(clean, 1.5, 0.02, seed=0)
    before = pose_errors(noisy, clean, align=False)
    assert float(before["rotation_deg"].mean()) == pytest.approx(1.5)
    ncams = Cameras(cams.K, noisy, 32, 32)
    corr = CameraCorrection(6, translation_scale=3.0)
    opt = torch.optim.Adam(corr.parameters(), lr=3e-3)
    sampler = PixelRaySampler(images, ncams, 1.0, 5.0, torch.Generator().manual_seed(0))
    steps = 250
    for step in range(1, steps + 1):
        with value_checks(False):
            rays, target = sampler.sample(1024)
            rays = corr.correct_rays(rays, ncams)
        loss = torch.nn.functional.mse_loss(model(rays)["rgb"], target)
        opt.zero_grad()
        loss.backward()
        opt.step()
        for group in opt.param_groups:
            group["lr"] = 3e-3 * 0.1 ** (step / steps)
    after = pose_errors(corr.corrected(noisy).detach(), clean, align=False)
    assert float(after["rotation_deg"].mean()) < 0.12 and float(after["rotation_deg"].max()) < 0.35
    assert float(after["translation"].mean()) < 0.005


def test_pose_settings_name_a_known_pivot_and_a_boolean_zero_mean():
    from toolkit.pipelines.camera_refine import make_camera_correction

    cams = Cameras.from_focal(10.0, orbit_poses(3, 4.0), 8, 8)
    corr, cfg = make_camera_correction(cams, settings={"pivot": "camera"})
    assert corr.pivot_depths.tolist() == [0.0, 0.0, 0.0] and cfg["zero_mean"] is False
    with pytest.raises(ValueError, match="pivot must be one of"):
        make_camera_correction(cams, settings={"pivot": "world"})
    with pytest.raises(ValueError, match="zero_mean must be true or false"):
        make_camera_correction(cams, settings={"zero_mean": 1})


def test_train_help_names_the_pose_defaults():
    from toolkit.camera_opt import POSE_DEFAULTS
    from toolkit.cli import build_parser
    from toolkit.pipelines.commands import POSE_FLAGS

    train = build_parser()._subparsers._group_actions[0].choices["train"]
    helps = {a.dest: a.help for a in train._actions}

    def said(v):  # how a help text writes a default: 1e-3, 100, 0, on/off
        if isinstance(v, bool):
            return "on" if v else "off"
        if isinstance(v, float):
            return f"{v:.0e}".replace("e-0", "e-") if v else "0"
        return str(v)

    for flag, key in POSE_FLAGS.items():
        expected = "scene centre (default)" if key == "pivot" else f"default {said(POSE_DEFAULTS[key])}"
        assert expected in helps[flag], (flag, helps[flag])
