"""
Looking at a scene: the viewer's parts in code
==============================================

``toolkit view`` and ``toolkit train --viewer`` are built from parts you can use in your own code:

1. :class:`toolkit.viewer.content.ViewContent`: what is shown (cameras with thumbnails, the box,
   points, a mesh, the tag), built from any dataset by :func:`~toolkit.viewer.content.content_from_dataset`;
2. :class:`toolkit.viewer.frames.FrameRenderer`: a model rendered from a browser-style camera (pose,
   vertical field of view, aspect) at any height; :class:`~toolkit.viewer.frames.Levels` picks the
   heights a still camera steps through, the lowest sized by the measured cost of a ray;
3. :class:`toolkit.camera_path.CameraPath`: keyframes, interpolated (Catmull-Rom positions,
   spherical rotations) into the poses ``toolkit render --path`` follows;
4. :func:`toolkit.viewer.static_html.write_scene_html`: the whole scene as one HTML file that opens
   with no server.

The live server (:class:`toolkit.viewer.server.Viewer`) is left out of this page, since it serves until
stopped. Its three lines are at the end. Outputs: ``levels.png``, ``path.png``, ``scene.html``.
"""

import argparse
import os
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import numpy as np

from toolkit.camera_path import CameraPath, Keyframe, save_path
from toolkit.cameras import orbit_poses
from toolkit.data import load_dataset
from toolkit.data.demo_scene import make_demo_dataset
from toolkit.pipelines.train_nerf import train_nerf
from toolkit.viewer.content import content_from_dataset
from toolkit.viewer.frames import Levels
from toolkit.viewer.static_html import write_scene_html
from toolkit.viewer.targets import model_renderer

NAME = "viewer"
parser = argparse.ArgumentParser(description=f"gallery example: {NAME}")
parser.add_argument("--out", default=os.path.join(os.environ.get("TOOLKIT_EXAMPLES_OUT", "examples_out"), NAME))
parser.add_argument("--smoke", action="store_true", help="tiny settings (a few seconds)")
args, _ = parser.parse_known_args()
smoke = args.smoke or os.environ.get("TOOLKIT_EXAMPLES_SMOKE") == "1"
out = Path(args.out)
out.mkdir(parents=True, exist_ok=True)

# %%
# A scene and a briefly trained model
# -----------------------------------
size = 24 if smoke else 48
ds = load_dataset(make_demo_dataset(out / "demo.npz", size=size, n_train=12, n_val=2, n_test=2))
cfg = {"model": "fast", "resolution": 48 if smoke else 96}
result = train_nerf(ds, cfg, out / "run", steps=30 if smoke else 400, val_every=10 ** 6, progress=False, overwrite=True)
content = content_from_dataset(ds)
print(f"{len(content.cameras)} cameras, centre {content.centre().round(3)}, distance {content.camera_distance():.2f}")

# %%
# Coarse while moving, finer while still
# --------------------------------------
# The renderer times every frame; ``Levels.fit`` sizes the lowest level so that a frame of it takes
# ``frame_budget`` seconds on this machine, then each still frame doubles the height.
renderer = model_renderer(result.model, content, ds.near, ds.far)
cam = content.cameras[-1]  # a val camera
for h in (cam.height, cam.height // 2, cam.height):  # frames of two sizes: a fixed cost and a cost a ray
    renderer.render(cam.c2w, cam.fov_y, 1.0, h)
fixed, per_ray = renderer.cost_model()
fitted = Levels(full=cam.height, frame_budget=2 * fixed + 100 * per_ray)
fitted.fit((fixed, per_ray), 1.0)
print(f"{fixed * 1e3:.1f} ms a frame + {per_ray * 1e6:.1f} us a ray: a {fitted.frame_budget * 1e3:.0f} ms frame is "
      f"{fitted.lowest} px high here")
levels = Levels(full=cam.height, lowest=max(6, cam.height // 4))  # three levels, to show them
fig, axes = plt.subplots(1, len(levels.heights), figsize=(3 * len(levels.heights), 3))
for ax, h in zip(np.atleast_1d(axes), levels.heights):
    ax.imshow(renderer.render(cam.c2w, cam.fov_y, 1.0, h), interpolation="nearest")
    ax.set_title(f"{h} px high")
    ax.axis("off")
fig.suptitle("the levels a still view steps through")
fig.savefig(out / "levels.png", dpi=80, bbox_inches="tight")

# %%
# A camera path, as ``toolkit render --path`` reads it
# ----------------------------------------------------
# Four keyframes on a ring; the path passes through each, its frames spread by segment length.
keys = [Keyframe(p.numpy(), cam.fov_y) for p in orbit_poses(4, content.camera_distance(), elevation_deg=25.0)]
path = CameraPath(keys, frames=24, loop=True)
save_path(out / "camera_path.json", path)
c2w, fov = path.poses()
fig = plt.figure(figsize=(4, 4))
ax = fig.add_subplot(projection="3d")
ax.plot(*c2w[:, :3, 3].T, ".-", label="frames")
ax.scatter(*np.stack([k.c2w[:3, 3] for k in keys]).T, s=60, c="orange", label="keyframes")
ax.legend()
fig.savefig(out / "path.png", dpi=80, bbox_inches="tight")
print(f"wrote {out / 'camera_path.json'}: toolkit render {out / 'run' / 'checkpoint.pt'} --path {out / 'camera_path.json'}")

# %%
# A page to send: no server, no network
# -------------------------------------
content.views = [("val render", renderer.render(cam.c2w, cam.fov_y, 1.0, cam.height))]
page = write_scene_html(out / "scene.html", content, title="demo scene")
print(f"{page} ({page.stat().st_size // 1024} KiB)")

# %%
# The live viewer, in your own code
# ---------------------------------
# ``pip install 'toolkit[viewer]'``; then (not run here: it serves until stopped)::
#
#     from toolkit.viewer.server import Viewer
#     viewer = Viewer(content, renderer, port=8080)   # prints nothing; viewer.url is the page
#     viewer.serve_forever()                          # renders from each browser's camera until Ctrl-C
#
# During training, ``train_nerf(..., callbacks=[ViewerCallback(viewer)])`` renders between steps.
