"""Exports: marching-cubes meshes against a sphere whose surface is known in closed form, point clouds
against the rays' true hits, every file format read back, and the ``toolkit export`` command.

Ground truth: a sphere of radius ``R`` with density ``BIG * sigmoid((R - |x|) / EDGE)`` has its
level set ``sigma = L`` on the sphere of radius ``R - EDGE * ln(L / (BIG - L))``; a hard sphere
(``BIG`` inside, 0 outside) has its surface at ``R``, and a ray meets it where the ray's distance
to the centre is ``R`` (closed form). The ray model renders the hard sphere by midpoint quadrature
with ``BIG`` so large that the first sample inside is opaque: its depth is the hit within a sample.
"""

from __future__ import annotations

import math
import os

import numpy as np
import pytest
import pyvista
import torch

from pipeline_fixtures import run_toolkit, tiny_dataset
from toolkit.cameras import Cameras, orbit_poses
from toolkit.cli import main
from toolkit.errors import ToolkitError
from toolkit.models import Model
from toolkit.export import (camera_scene, default_level, extract_mesh, extract_points, save_mesh, save_scene,
                            scene_polydata)

pyvista.OFF_SCREEN = True

R, EDGE, BIG = 0.6, 0.05, 2000.0
BOX = [-1.0, -1.0, -1.0, 1.0, 1.0, 1.0]


def smooth_sphere(x: torch.Tensor) -> torch.Tensor:
    return BIG * torch.sigmoid((R - x.norm(dim=-1)) / EDGE)


def hard_sphere(x: torch.Tensor) -> torch.Tensor:
    return BIG * (x.norm(dim=-1) < R).to(x.dtype)


def sphere_colour(x: torch.Tensor) -> torch.Tensor:
    return (0.5 + 0.5 * x / R).clamp(0, 1)


def level_radius(level: float) -> float:
    return R - EDGE * math.log(level / (BIG - level))


class SphereRayModel(Model):
    """The hard sphere rendered by quadrature (midpoints of ``S`` equal intervals): the model contract."""

    def __init__(self, samples: int = 256):
        super().__init__()
        self.samples = samples

    def density(self, positions):
        return hard_sphere(positions)

    def forward(self, rays, outputs=("rgb",), background=None, generator=None):
        u = (torch.arange(self.samples, dtype=rays.origins.dtype) + 0.5) / self.samples
        t = rays.near + (rays.far - rays.near) * u  # (N, S)
        delta = (rays.far - rays.near) / self.samples
        x = rays.origins[:, None] + t[..., None] * rays.directions[:, None]
        alpha = 1 - torch.exp(-hard_sphere(x) * delta)
        trans = torch.cumprod(torch.cat([torch.ones_like(alpha[:, :1]), 1 - alpha[:, :-1] + 1e-10], 1), 1)
        w = alpha * trans
        acc = w.sum(1, keepdim=True)
        rgb = (w[..., None] * sphere_colour(x)).sum(1)
        if background is not None:
            rgb = rgb + (1 - acc) * background
        out = {"rgb": rgb, "depth": (w * t).sum(1, keepdim=True), "opacity": acc}
        return {k: out[k] for k in outputs}


def radial_error(mesh, radius: float) -> np.ndarray:
    return np.abs(np.linalg.norm(mesh.points, axis=1) - radius)


def sphere_points(n: int, radius: float) -> np.ndarray:
    """``n`` Fibonacci points on the sphere: evenly spread, for the surface-to-mesh half of Chamfer."""
    i = np.arange(n) + 0.5
    phi = np.arccos(1 - 2 * i / n)
    theta = math.pi * (1 + 5 ** 0.5) * i
    return radius * np.stack([np.cos(theta) * np.sin(phi), np.sin(theta) * np.sin(phi), np.cos(phi)], -1)


def chamfer(mesh, radius: float, n: int = 4000) -> float:
    """Symmetric mean distance: mesh vertices to the sphere (closed form) and sphere points to the mesh."""
    to_surface = radial_error(mesh, radius).mean()
    truth = sphere_points(n, radius)
    _, closest = mesh.find_closest_cell(truth, return_closest_point=True)
    to_mesh = np.linalg.norm(closest - truth, axis=1).mean()
    return 0.5 * (to_surface + to_mesh)


# ---------------------------------------------------------------- the mesh against the known surface
@pytest.mark.parametrize("resolution", [32, 64])
def test_smooth_sphere_level_set_is_within_a_small_fraction_of_a_voxel(resolution):
    mesh = extract_mesh(smooth_sphere, BOX, resolution)
    h = 2.0 / (resolution - 1)
    assert float(mesh.field_data["voxel"][0]) == pytest.approx(h)
    assert float(mesh.field_data["level"][0]) == pytest.approx(default_level(h))  # the default level
    r_true = level_radius(default_level(h))
    # measured: Chamfer 0.054 h at 32^3, 0.025 h at 64^3, max radial error 0.15 h and 0.08 h
    assert chamfer(mesh, r_true) < 0.1 * h
    assert radial_error(mesh, r_true).max() < 0.25 * h
    # outward normals: along the radius
    radial = mesh.points / np.linalg.norm(mesh.points, axis=1, keepdims=True)
    assert (np.sum(mesh.point_data["Normals"] * radial, axis=1) > 0.9).all()


def test_hard_sphere_surface_is_within_half_a_voxel():
    resolution = 64
    h = 2.0 / (resolution - 1)
    mesh = extract_mesh(hard_sphere, BOX, resolution)
    # a step has no sub-voxel information: the vertices sit on the first sample outside (measured: mean
    # distance 0.37 h, Chamfer 0.39 h)
    assert radial_error(mesh, R).mean() < 0.5 * h
    assert chamfer(mesh, R) < 0.5 * h


def test_explicit_level_moves_the_surface_where_the_formula_says():
    level = 0.9 * BIG
    mesh = extract_mesh(smooth_sphere, BOX, 48, level=level)
    h = 2.0 / 47
    assert float(mesh.field_data["level"][0]) == level
    assert radial_error(mesh, level_radius(level)).mean() < 0.1 * h
    assert level_radius(level) < R - 0.02  # inside the default level's sphere: a real move, not noise


def test_default_level_is_a_tenth_of_opacity_over_a_voxel():
    for h in (0.1, 0.01, 1e-3):
        assert 1 - math.exp(-default_level(h) * h) == pytest.approx(0.1)
        assert 1 - math.exp(-default_level(h, 0.5) * h) == pytest.approx(0.5)


def test_box_sampling_is_offset_and_cubic():
    """An off-centre sphere in a non-cubic box: the mesh lands where the sphere is, in world units."""
    centre = torch.tensor([2.0, -1.0, 0.5])
    mesh = extract_mesh(lambda x: smooth_sphere(x - centre), [1.0, -2.0, -0.2, 3.0, 0.0, 1.2], 48)
    h = 2.0 / 47
    err = np.abs(np.linalg.norm(mesh.points - centre.numpy(), axis=1) - level_radius(default_level(h)))
    assert err.mean() < 0.15 * h


def test_chunked_sampling_gives_the_same_mesh():
    a = extract_mesh(smooth_sphere, BOX, 24, chunk=997)
    b = extract_mesh(smooth_sphere, BOX, 24, chunk=1 << 20)
    assert a.n_points == b.n_points and np.allclose(a.points, b.points)


def test_one_volume_several_levels():
    """Sampling once and meshing at several levels gives what extract_mesh gives at each."""
    from toolkit.export import mesh_from_volume, sample_density

    vol, h = sample_density(smooth_sphere, BOX, 32)
    for level in (None, 0.5 * BIG):
        a = mesh_from_volume(vol, BOX[:3], h, level)
        b = extract_mesh(smooth_sphere, BOX, 32, level=level)
        assert np.allclose(a.points, b.points)
    assert radial_error(mesh_from_volume(vol, BOX[:3], h, 0.5 * BIG), R).mean() < 0.1 * h  # sigmoid midpoint: R


def test_vertex_colours_from_the_ray_model_match_the_field_colour():
    model = SphereRayModel()
    mesh = extract_mesh(model.density, BOX, 48, color_model=model)
    truth = np.round(sphere_colour(torch.as_tensor(mesh.points, dtype=torch.float32)).numpy() * 255)
    err = np.abs(mesh.point_data["rgb"].astype(float) - truth) / 255
    assert mesh.point_data["rgb"].shape == (mesh.n_points, 3)
    assert err.mean() < 0.02 and np.percentile(err, 99) < 0.06
    by_fn = extract_mesh(model.density, BOX, 48, color_fn=sphere_colour)
    assert np.abs(by_fn.point_data["rgb"].astype(float) - truth).max() <= 1


def test_keep_drops_the_smaller_piece_and_decimation_keeps_the_shape():
    big_c, small_c = torch.tensor([-0.35, 0.0, 0.0]), torch.tensor([0.65, 0.0, 0.0])

    def both(x):  # two hard spheres 0.4 apart: radius 0.45 and 0.15
        return BIG * (((x - big_c).norm(dim=-1) < 0.45) | ((x - small_c).norm(dim=-1) < 0.15)).to(x.dtype)

    h = 2.0 / 47
    whole = extract_mesh(both, BOX, 48)
    kept = extract_mesh(both, BOX, 48, keep=1)
    assert whole.connectivity("all").cell_data["RegionId"].max() == 1  # two pieces
    assert 0 < kept.n_cells < whole.n_cells
    assert np.abs(np.linalg.norm(kept.points - big_c.numpy(), axis=1) - 0.45).max() < h  # only the big one
    assert np.abs(np.linalg.norm(whole.points - small_c.numpy(), axis=1) - 0.15).min() < h  # it had the small one
    r_big = level_radius(default_level(h))
    dec = extract_mesh(smooth_sphere, BOX, 48, target_faces=500)
    assert 400 <= dec.n_cells <= 550
    assert radial_error(dec, r_big).mean() < h


def test_empty_level_set_is_a_toolkit_error():
    with pytest.raises(ToolkitError, match="empty surface"):
        extract_mesh(lambda x: torch.zeros(x.shape[:-1]), BOX, 8)
    with pytest.raises(ToolkitError, match="never crosses level 1e"):
        extract_mesh(smooth_sphere, BOX, 8, level=1e6)


# ---------------------------------------------------------------- points against the rays' true hits
def test_points_lie_on_the_surface_and_count_the_pixels_that_hit_it():
    cams = Cameras.from_focal(24.0, orbit_poses(3, 4.0, elevation_deg=20.0), 24, 24)
    cloud = extract_points(SphereRayModel(512), cams, 2.0, 6.0, acc_thresh=0.5)
    delta = 4.0 / 512  # the quadrature's sample spacing: the depth is the first sample inside
    err = np.linalg.norm(cloud.points, axis=1) - R
    assert (err > -delta).all() and (err < delta).all() and np.abs(err).mean() < 0.5 * delta
    # pixels whose ray passes within R of the centre (closed form)
    hits = 0
    from toolkit.rays import camera_rays

    for i in range(len(cams)):
        rays = camera_rays(cams, i, 2.0, 6.0).flatten()
        o, d = rays.origins.double(), rays.directions.double()
        miss = (o - (o * d).sum(-1, keepdim=True) * d).norm(dim=-1)
        hits += int((miss < R).sum())
    assert abs(cloud.n_points - hits) <= 0.03 * hits, (cloud.n_points, hits)
    # the colour is the surface's, not mixed with the (black) background
    truth = sphere_colour(torch.as_tensor(cloud.points, dtype=torch.float32)).numpy()
    assert np.abs(cloud.point_data["rgb"] / 255.0 - truth).mean() < 0.03
    sub = extract_points(SphereRayModel(512), cams, 2.0, 6.0, acc_thresh=0.5, max_points=100)
    assert sub.n_points == 100
    assert np.isin(sub.points.view("f8,f8,f8"), cloud.points.view("f8,f8,f8")).all()  # a subset of the same points


# ---------------------------------------------------------------- formats, read back
@pytest.fixture(scope="module")
def coloured_mesh():
    model = SphereRayModel(64)
    return extract_mesh(model.density, BOX, 20, color_model=model)


@pytest.mark.parametrize("ext", [".ply", ".obj", ".stl", ".vtk", ".glb"])
def test_mesh_formats_read_back(tmp_path, coloured_mesh, ext):
    path = save_mesh(coloured_mesh, tmp_path / f"mesh{ext}")
    back = pyvista.read(path)
    if ext == ".glb":
        leaves = list(back.recursive_iterator(skip_empty=True))
        assert len(leaves) == 1
        back = leaves[0]
        assert back.n_points == coloured_mesh.n_points and back.n_cells == coloured_mesh.n_cells
        # glTF is y-up: the exporter turns the z-up scene, so the z extent becomes the y extent
        assert np.allclose(np.ptp(back.points, axis=0)[[0, 2, 1]], np.ptp(coloured_mesh.points, axis=0), atol=1e-5)
        assert back.point_data["COLOR_0"].shape[0] == coloured_mesh.n_points  # vertex colours travel
    else:
        assert back.n_points == coloured_mesh.n_points and back.n_cells == coloured_mesh.n_cells
        assert np.allclose(np.sort(back.points, axis=0), np.sort(coloured_mesh.points, axis=0), atol=1e-5)
    if ext == ".ply":
        assert np.array_equal(back.point_data["RGB"], coloured_mesh.point_data["rgb"])
    assert sorted(os.listdir(tmp_path)) == [f"mesh{ext}"]  # no temporary file left


def test_a_glb_is_the_binary_container(tmp_path, coloured_mesh):
    import json
    import struct

    raw = (save_mesh(coloured_mesh, tmp_path / "mesh.glb")).read_bytes()
    magic, version, length = struct.unpack("<4sII", raw[:12])
    assert (magic, version, length) == (b"glTF", 2, len(raw))
    size, kind = struct.unpack("<I4s", raw[12:20])
    gltf = json.loads(raw[20:20 + size])
    bin_size, bin_kind = struct.unpack("<I4s", raw[20 + size:28 + size])
    assert kind == b"JSON" and bin_kind == b"BIN\0" and 28 + size + bin_size == len(raw)
    assert gltf["buffers"] == [{"byteLength": bin_size}]  # no data URI left: the buffers are in the BIN chunk
    positions = gltf["accessors"][gltf["meshes"][0]["primitives"][0]["attributes"]["POSITION"]]
    assert positions["count"] == coloured_mesh.n_points


def test_point_cloud_ply_keeps_every_point_and_colour(tmp_path):
    cams = Cameras.from_focal(12.0, orbit_poses(2, 4.0), 12, 12)
    cloud = extract_points(SphereRayModel(128), cams, 2.0, 6.0, acc_thresh=0.5)
    back = pyvista.read(save_mesh(cloud, tmp_path / "points.ply"))
    assert back.n_points == cloud.n_points > 0
    assert np.allclose(back.points, cloud.points, atol=1e-5)
    assert np.array_equal(back.point_data["RGB"], cloud.point_data["rgb"])
    with pytest.raises(ToolkitError, match="point cloud"):
        save_mesh(cloud, tmp_path / "points.stl")
    assert sorted(os.listdir(tmp_path)) == ["points.ply"]


def test_camera_scene_formats_read_back(tmp_path):
    n, H, W = 3, 6, 8
    c2w = orbit_poses(n, 3.0).numpy()
    K = np.array([[10.0, 0, 4], [0, 10, 3], [0, 0, 1]])
    images = np.random.default_rng(0).random((n, H, W, 3))
    pl = camera_scene(c2w, K, H, W, images=images, aabb=BOX, tag_size=0.2)
    glb = pyvista.read(save_scene(pl, tmp_path / "cams.glb"))
    leaves = list(glb.recursive_iterator(skip_empty=True))
    # per camera a frustum (apex + 4 corners) and its image quad; the tag's square and top edge; the box
    assert sorted(b.n_points for b in leaves) == sorted([5] * n + [4] * n + [4, 2, 8])
    merged = scene_polydata(pl)
    ply = pyvista.read(save_scene(pl, tmp_path / "cams.ply"))
    pl.close()
    assert ply.n_points == merged.n_points and ply.n_cells == merged.n_cells and merged.n_lines == 0
    b = np.array(ply.bounds)
    centres = c2w[:, :3, 3]
    assert (b[0::2] <= np.minimum(centres.min(0), -1.0) + 1e-3).all() and (b[1::2] >= np.maximum(centres.max(0), 1.0) - 1e-3).all()
    assert "RGB" in ply.point_data
    assert sorted(os.listdir(tmp_path)) == ["cams.glb", "cams.ply"]


# ---------------------------------------------------------------- the command, on a tiny trained checkpoint
@pytest.fixture(scope="module")
def trained(tmp_path_factory):
    """The fast preset trained 20 steps on a 12 px demo dataset (its config records the box)."""
    from toolkit.data import load_dataset
    from toolkit.models import model_config
    from toolkit.pipelines.train_nerf import train_nerf

    base = tmp_path_factory.mktemp("export_run")
    data = tiny_dataset(base)
    cfg = model_config("fast", resolution=16, occupancy_resolution=8, num_samples=32, batch_rays=128,
                       aabb=[-1.2, -1.2, -1.2, 1.2, 1.2, 1.2])
    train_nerf(load_dataset(data), cfg, base / "run", steps=20, val_every=20, progress=False, data_path=str(data))
    return data, base / "run" / "checkpoint.pt"


def _cli(capsys, *args):
    rc = main([str(a) for a in args])
    cap = capsys.readouterr()
    return rc, cap.out, cap.err


def test_cli_mesh_separates_dense_from_empty(tmp_path, trained, capsys):
    from toolkit.export import sample_density
    from toolkit.pipelines.render import model_from_checkpoint

    _, ckpt = trained
    model, _ = model_from_checkpoint(ckpt)
    vol, h = sample_density(model.density, [-1.2] * 3 + [1.2] * 3, 24)
    level = float(np.percentile(vol, 80))  # a level the briefly trained field surely crosses
    out = tmp_path / "mesh.ply"
    rc, stdout, err = _cli(capsys, "export", "mesh", ckpt, "--out", out, "--resolution", 24, "--level", level)
    assert rc == 0, err
    assert "box -1.2,-1.2,-1.2,1.2,1.2,1.2" in stdout  # the config's box
    mesh = pyvista.read(out)
    assert mesh.n_points > 0 and "RGB" in mesh.point_data
    assert (mesh.points >= -1.2 - 1e-6).all() and (mesh.points <= 1.2 + 1e-6).all()
    # the surface separates: half a voxel out along the normal the density is below the level, in it above
    mesh = mesh.compute_normals(point_normals=True, cell_normals=False, split_vertices=False)
    p = torch.as_tensor(mesh.points, dtype=torch.float32)
    nrm = torch.as_tensor(mesh.point_data["Normals"], dtype=torch.float32)
    with torch.no_grad():
        outside = model.density(p + 0.5 * h * nrm) < level
        inside = model.density(p - 0.5 * h * nrm) > level
    assert float((outside & inside).float().mean()) > 0.8
    rc, _, err = _cli(capsys, "export", "mesh", ckpt, "--out", tmp_path / "m.glb", "--resolution", 16, "--level", level,
                      "--keep", 1, "--aabb=-1,-1,-1,1,1,1")
    assert rc == 0, err
    glb = list(pyvista.read(tmp_path / "m.glb").recursive_iterator(skip_empty=True))
    assert len(glb) == 1 and glb[0].n_points > 0


def test_cli_points_one_per_pixel_at_the_rendered_depth(tmp_path, trained, capsys):
    from toolkit.pipelines.render import model_from_checkpoint
    from toolkit.rays import camera_rays

    _, ckpt = trained
    model, c = model_from_checkpoint(ckpt)
    s = c["scene"]
    cams = Cameras.from_K(s["K"], s["train_c2ws"], s["height"], s["width"])
    out = tmp_path / "points.ply"
    rc, _, err = _cli(capsys, "export", "points", ckpt, "--out", out, "--acc-thresh", 0)
    assert rc == 0, err
    cloud = pyvista.read(out)
    assert cloud.n_points == len(cams) * s["height"] * s["width"]  # threshold 0: every training pixel
    rays = camera_rays(cams, 0, s["near"], s["far"]).flatten()
    r = model.render_rays(rays, ("depth", "opacity"))
    expect = rays.origins + (r["depth"] / r["opacity"].clamp_min(1e-6)) * rays.directions
    assert np.allclose(cloud.points[: len(expect)], expect.numpy(), atol=1e-4)
    rc, _, err = _cli(capsys, "export", "points", ckpt, "--out", tmp_path / "few.ply", "--acc-thresh", 0, "--max-points", 50)
    assert rc == 0 and pyvista.read(tmp_path / "few.ply").n_points == 50


def test_cli_cameras_from_dataset_and_checkpoint(tmp_path, trained, capsys):
    data, ckpt = trained
    rc, stdout, err = _cli(capsys, "export", "cameras", data, "--out", tmp_path / "cams.glb", "--tag-size", 0.3)
    assert rc == 0, err
    leaves = list(pyvista.read(tmp_path / "cams.glb").recursive_iterator(skip_empty=True))
    assert sorted(b.n_points for b in leaves) == sorted([5] * 6 + [4] * 6 + [4, 2])  # 6 views + images, the tag
    rc, stdout, err = _cli(capsys, "export", "cameras", ckpt, "--out", tmp_path / "cams.ply")
    assert rc == 0, err
    assert "6 of 6 frustums with images, box" in stdout
    ply = pyvista.read(tmp_path / "cams.ply")
    assert ply.n_points > 0 and np.array(ply.bounds)[1] >= 1.2 - 1e-3


def test_cli_subprocess_exit_status_and_files(tmp_path, trained):
    """``python -m toolkit``: exit 0 and a file that opens; exit 2 with one ``error:`` line and no file."""
    from toolkit.export import sample_density
    from toolkit.pipelines.render import model_from_checkpoint

    _, ckpt = trained
    vol, _ = sample_density(model_from_checkpoint(ckpt)[0].density, [-1.2] * 3 + [1.2] * 3, 12)
    proc = run_toolkit("export", "mesh", ckpt, "--out", tmp_path / "m.stl", "--resolution", 12, "--level",
                       float(np.percentile(vol, 80)))
    assert "mesh:" in proc.stdout and pyvista.read(tmp_path / "m.stl").n_cells > 0
    proc = run_toolkit("export", "mesh", ckpt, "--out", tmp_path / "bad.xyz", check_rc=2)
    assert proc.stderr.count("error:") == 1 and len(proc.stderr.strip().splitlines()) == 1
    assert sorted(os.listdir(tmp_path)) == ["m.stl"]


# ---------------------------------------------------------------- bad input: exit 2, one line, no file
@pytest.mark.parametrize("case", ["extension", "missing", "empty", "no_box", "resolution", "level", "box"])
def test_cli_bad_input(tmp_path, trained, capsys, case):
    _, ckpt = trained
    if case == "no_box":  # an old MLP run: neither the scene nor the config records a box
        from toolkit.checkpoints import load_checkpoint, save_checkpoint
        from toolkit.models import build_model

        cfg = {"model": "vanilla", "width": 8, "depth": 2, "skips": [], "num_samples": 4}
        ckpt = save_checkpoint(tmp_path / "old.pt", {"config": cfg, "model": build_model(cfg).state_dict(),
                                                     "scene": dict(load_checkpoint(ckpt)["scene"], aabb=None)})
    out = tmp_path / ("mesh.xyz" if case == "extension" else "mesh.ply")
    args = {
        "extension": ["export", "mesh", ckpt, "--out", out],
        "missing": ["export", "mesh", tmp_path / "none.pt", "--out", out],
        "empty": ["export", "mesh", ckpt, "--out", out, "--resolution", 12, "--level", 1e12],
        "no_box": ["export", "mesh", ckpt, "--out", out, "--resolution", 12],
        "resolution": ["export", "mesh", ckpt, "--out", out, "--resolution", 1],
        "level": ["export", "mesh", ckpt, "--out", out, "--level", -3],
        "box": ["export", "mesh", ckpt, "--out", out, "--aabb=0,0,0,1,1"],
    }[case]
    before = set(os.listdir(tmp_path))
    rc, stdout, err = _cli(capsys, *args)
    assert rc == 2
    lines = err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: "), err
    expect = {"extension": "extension picks the format", "missing": "no such checkpoint", "empty": "empty surface",
              "no_box": "pass --aabb", "resolution": "--resolution", "level": "--level", "box": "--aabb"}[case]
    assert expect in lines[0]
    assert set(os.listdir(tmp_path)) == before  # nothing written


@pytest.mark.parametrize("args,expect", [
    (["export", "points", "CKPT", "--out", "p.obj"], "extension picks the format"),
    (["export", "points", "CKPT", "--out", "p.ply", "--acc-thresh", "1.5"], "--acc-thresh"),
    (["export", "cameras", "nothing.npz", "--out", "c.glb"], "no such dataset or checkpoint"),
    (["export", "cameras", "CKPT", "--out", "c.png"], "extension picks the format"),
    (["export", "cameras", "CKPT", "--out", "c.glb", "--split", "val"], "training cameras only"),
])
def test_cli_bad_input_points_and_cameras(tmp_path, trained, capsys, args, expect):
    _, ckpt = trained
    args = [str(ckpt) if a == "CKPT" else (str(tmp_path / a) if a.endswith((".obj", ".ply", ".glb", ".png", ".npz")) else a)
            for a in args]
    rc, _, err = _cli(capsys, *args)
    lines = err.strip().splitlines()
    assert rc == 2 and len(lines) == 1 and lines[0].startswith("error: ") and expect in lines[0], err
    assert os.listdir(tmp_path) == []


def test_mesh_depth_render_matches_the_ray_sphere_intersection():
    """pyvista's z-buffer as depth along unit rays, against the closed-form hit of a unit sphere."""
    from toolkit.cameras import look_at
    from toolkit.export import render_mesh
    from toolkit.rays import camera_rays

    c2w = look_at(torch.tensor([0.3, 0.2, 4.0]), torch.zeros(3), torch.tensor([0.0, 1.0, 0.0]))
    H, W = 60, 80
    K = np.array([[80.0, 0, 46], [0, 80, 26], [0, 0, 1]])  # principal point off centre
    _, depth = render_mesh(pyvista.Sphere(radius=1.0, theta_resolution=200, phi_resolution=200), c2w.numpy(), K, H, W)
    rays = camera_rays(Cameras.from_K(torch.tensor(K, dtype=torch.float32), c2w[None], H, W), 0, 0.0, 10.0)
    o, d = rays.origins.double(), rays.directions.double()
    b = (o * d).sum(-1)
    disc = b * b - ((o * o).sum(-1) - 1.0)
    truth = torch.where(disc >= 0, -b - disc.clamp_min(0).sqrt(), torch.tensor(float("nan"), dtype=torch.float64)).numpy()
    hit = ~np.isnan(truth)
    # measured: the same pixels (0 of 4800 differ), median error 3e-5, mean 7e-5 (the polygons' chords)
    assert (np.isnan(depth) != ~hit).sum() <= 4
    assert np.nanmedian(np.abs(depth - truth)) < 1e-3 and np.nanmax(np.abs(depth - truth)) < 0.05


def test_mesh_render_camera_is_exact_on_a_quad():
    """A flat rectangle seen head-on, principal point off centre: the covered pixels are exactly those
    whose centre ray meets it, and the depth is the ray's distance to the plane."""
    from toolkit.cameras import look_at
    from toolkit.export import render_mesh
    from toolkit.rays import camera_rays

    c2w = look_at(torch.tensor([0.2, -0.1, 4.0]), torch.tensor([0.2, -0.1, 0.0]), torch.tensor([0.0, 1.0, 0.0]))
    H, W = 60, 80
    K = np.array([[80.0, 0, 37.3], [0, 80, 33.6], [0, 0, 1]])
    x0, x1, y0, y1 = 0.13, 1.07, 0.21, 0.74
    quad = pyvista.PolyData(np.array([[x0, y0, 0], [x1, y0, 0], [x1, y1, 0], [x0, y1, 0.0]]), faces=np.array([4, 0, 1, 2, 3]))
    _, depth = render_mesh(quad, c2w.numpy(), K, H, W, near=1.0, far=10.0)
    rays = camera_rays(Cameras.from_K(torch.tensor(K, dtype=torch.float32), c2w[None], H, W), 0, 0.0, 10.0)
    o, d = rays.origins.double(), rays.directions.double()
    t = -o[..., 2] / d[..., 2]
    p = o + t[..., None] * d
    inside = ((p[..., 0] > x0) & (p[..., 0] < x1) & (p[..., 1] > y0) & (p[..., 1] < y1)).numpy()
    assert inside.sum() > 150 and np.array_equal(np.isfinite(depth), inside)
    assert np.abs(depth[inside] - t.numpy()[inside]).max() < 1e-3
