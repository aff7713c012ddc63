"""
Exporting a field as a mesh
===========================

A radiance field is a density and a colour at every point; other 3D tools want triangles. This
example takes the toolkit's generated demo scene (:class:`toolkit.data.demo_scene.AnalyticScene`,
soft spheres whose density is known in closed form, so no training is needed) and:

1. samples its density on a grid over the scene box and runs marching cubes at the default
   level, the density at which one voxel absorbs a tenth of the light (``-ln(0.9) / voxel``), with vertex colours
   from the field (:func:`toolkit.export.extract_mesh`);
2. writes it as a PLY file any 3D tool opens, reads it back, and renders it with pyvista from one
   of the dataset's cameras (:func:`toolkit.export.render_mesh`), next to the volume rendering of
   the field from the same camera;
3. draws the mesh with the cameras around it (:func:`toolkit.export.camera_scene`).

With a trained run the same is one command: ``toolkit export mesh run/checkpoint.pt --out mesh.ply``.
Outputs: ``demo_mesh.ply``, ``mesh_vs_volume.png``, ``mesh_and_cameras.png``.
"""

import argparse
import os
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import imageio.v3 as iio
import matplotlib.pyplot as plt
import pyvista
import torch

pyvista.OFF_SCREEN = True

from toolkit.cameras import Cameras, orbit_poses
from toolkit.data.demo_scene import AnalyticScene, render_analytic
from toolkit.export import camera_scene, extract_mesh, render_mesh, save_mesh
from toolkit.viz import save_scene_png

NAME = "export_mesh"
parser = argparse.ArgumentParser(description=f"gallery example: {NAME}")
parser.add_argument("--out", default=os.path.join(os.environ.get("TOOLKIT_EXAMPLES_OUT", "examples_out"), NAME))
parser.add_argument("--smoke", action="store_true", help="tiny settings (a few seconds)")
args, _ = parser.parse_known_args()
smoke = args.smoke or os.environ.get("TOOLKIT_EXAMPLES_SMOKE") == "1"
out = Path(args.out)
out.mkdir(parents=True, exist_ok=True)
resolution = 48 if smoke else 160
size = 96 if smoke else 320

# %%
# Marching cubes of the density
# -----------------------------
# The box holds the four spheres; ``resolution`` samples span its longest side. The density is
# queried in chunks, so memory is the float32 volume plus one chunk of points. Each vertex takes
# the field's colour at its position.
scene = AnalyticScene()
box = [-1.2, -1.2, -1.2, 1.2, 1.2, 1.2]
with torch.no_grad():
    mesh = extract_mesh(scene.density, box, resolution, color_fn=lambda x: scene(x).rgb)
level, voxel = float(mesh.field_data["level"][0]), float(mesh.field_data["voxel"][0])
print(f"{mesh.n_points} vertices, {mesh.n_cells} triangles at density {level:.1f} (voxel {voxel:.4f}; "
      f"the spheres' density peaks at {scene.sigma_max})")
path = save_mesh(mesh, out / "demo_mesh.ply")
mesh = pyvista.read(path)  # what another tool would open
mesh.point_data["rgb"] = mesh.point_data["RGB"]
print(f"wrote {path} ({path.stat().st_size // 1024} KiB); read back {mesh.n_points} vertices")

# %%
# The mesh against the volume rendering
# -------------------------------------
# The same camera (radius 4, 30 degrees up, the demo dataset's field of view) renders the field
# by volume rendering and the mesh by rasterisation. Their depths agree to a fraction of a voxel
# on the surfaces; the mesh has no soft edges.
c2w = orbit_poses(8, 4.0, elevation_deg=30.0)[1:2]
cams = Cameras.from_focal(1.5 * size, c2w, size, size)
volume = render_analytic(scene, cams, 2.0, 6.0, num_samples=64 if smoke else 192)[0].numpy()
image, depth = render_mesh(mesh, cams.c2w[0].numpy(), cams.K[0].numpy(), size, size)
fig, axes = plt.subplots(1, 3, figsize=(13, 4.4))
axes[0].imshow(volume)
axes[0].set_title("volume rendering of the field")
axes[1].imshow(image)
axes[1].set_title(f"the exported mesh ({mesh.n_cells} triangles)")
im = axes[2].imshow(depth, cmap="viridis")
axes[2].set_title("the mesh's depth along each ray")
fig.colorbar(im, ax=axes[2], fraction=0.046)
for ax in axes:
    ax.axis("off")
fig.tight_layout()
fig.savefig(out / "mesh_vs_volume.png", dpi=100)

# %%
# The mesh among the cameras
# --------------------------
# The frustums of a ring of cameras, the scene box and the mesh, in one pyvista scene (which
# ``toolkit.export.save_scene`` writes as GLB for a browser or Blender).
ring = orbit_poses(12, 4.0, elevation_deg=30.0).numpy()
pl = camera_scene(ring, cams.K[0].numpy(), size, size, aabb=box, mesh=mesh, window_size=(640, 480) if smoke else (1024, 768))
png = save_scene_png(out / "mesh_and_cameras.png", pl, view_from=(7.0, -7.0, 5.0))
fig, ax = plt.subplots(figsize=(8, 6))
ax.imshow(iio.imread(png))
ax.axis("off")
fig.tight_layout()
print(f"wrote {out}")
