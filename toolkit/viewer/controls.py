"""The viewer's panel: what to render (output, resolution, near/far), what to show, the camera
path (keyframes from the current view, play, save for ``toolkit render --path``) and, while
training, the run's step, PSNR curve and a pause button. Needs viser."""

from __future__ import annotations

import threading
import time
from pathlib import Path
from typing import Optional

import numpy as np

from ..camera_path import CameraPath, Keyframe, rotation_to_quaternion, save_path
from .browser_camera import client_c2w, look_through
from .frames import OUTPUTS

__all__ = ["Controls"]


class Controls:
    """The GUI of one :class:`~toolkit.viewer.server.Viewer`; its values are read by the viewer's poll."""

    def __init__(self, viewer, full_height: int, renderer, training: bool, path_file=None):
        gui = viewer.server.gui
        self.viewer, self.renderer = viewer, renderer
        self.path = CameraPath([], frames=60)
        self.path_file = Path(path_file) if path_file else Path("camera_path.json")
        self.paused = False
        self.status = gui.add_markdown(self._intro())
        self._render_controls(gui, full_height, renderer)
        self._show_controls(gui)
        self._path_controls(gui)
        self.train = _TrainPanel(gui, self) if training else None

    def _intro(self) -> str:
        c = self.viewer.content
        splits = sorted({cam.split for cam in c.cameras})
        counts = ", ".join(f"{sum(cam.split == s for cam in c.cameras)} {s}" for s in splits)
        return f"**{len(c.cameras)} cameras** ({counts or 'none'}). Click a frustum to look through it."

    def said(self, text: str) -> None:
        self.status.content = f"{self._intro()}\n\n{text}"

    # ------------------------------------------------------------------ render settings
    def _render_controls(self, gui, full_height: int, renderer) -> None:
        self.output = "rgb"
        if renderer is None:
            return
        with gui.add_folder("Render"):
            out = gui.add_dropdown("Output", OUTPUTS, initial_value="rgb")
            res = gui.add_slider("Resolution", min=min(32, full_height), max=max(4 * full_height, 800), step=8, initial_value=full_height,
                                 hint="height of the refined image, pixels")
            near = gui.add_number("Near", initial_value=renderer.near, min=0.0, step=0.01)
            far = gui.add_number("Far", initial_value=renderer.far, min=0.001, step=0.01)

        @out.on_update
        def _(_):
            self.output = out.value

        @res.on_update
        def _(_):
            self.viewer.levels.full = int(res.value)
            self.viewer.levels.lowest = min(self.viewer.levels.lowest, int(res.value))

        @near.on_update
        def _(_):
            if 0 <= near.value < renderer.far:
                renderer.near = float(near.value)

        @far.on_update
        def _(_):
            if far.value > renderer.near:
                renderer.far = float(far.value)

    def settings_key(self) -> tuple:
        r = self.renderer
        return (self.output, self.viewer.levels.full, None if r is None else (r.near, r.far))

    def _show_controls(self, gui) -> None:
        with gui.add_folder("Show"):
            cams = gui.add_checkbox("Cameras", initial_value=True)

        @cams.on_update
        def _(_):
            for h in self.viewer.handles["cameras"]:
                h.visible = cams.value

        self.show_cameras = cams

    # ------------------------------------------------------------------ camera path
    def _path_controls(self, gui) -> None:
        with gui.add_folder("Camera path", expand_by_default=False):
            add = gui.add_button("Add keyframe (this view)")
            clear = gui.add_button("Clear keyframes")
            frames = gui.add_number("Frames", initial_value=60, min=1, step=1)
            play = gui.add_button("Play")
            save = gui.add_button(f"Save {self.path_file.name}")
        add.on_click(lambda e: self.add_keyframe(e.client))
        clear.on_click(lambda e: self.clear_keyframes())
        play.on_click(lambda e: threading.Thread(target=self.play, args=(e.client,), daemon=True).start())
        save.on_click(lambda e: self.save_path())

        @frames.on_update
        def _(_):
            self.path.frames = max(1, int(frames.value))

    def add_keyframe(self, client) -> None:
        c2w = client_c2w(client.camera)
        self.path.keyframes.append(Keyframe(c2w, float(client.camera.fov)))
        n = len(self.path.keyframes)
        self.viewer.server.scene.add_camera_frustum(f"/path/{n:03d}", fov=float(client.camera.fov), aspect=client.camera.aspect,
                                                    scale=self.viewer.handles["frustum_scale"], color=(250, 200, 0),
                                                    wxyz=rotation_to_quaternion(c2w[:3, :3]), position=c2w[:3, 3])
        self.said(f"{n} keyframe(s)")

    def clear_keyframes(self) -> None:
        self.path.keyframes.clear()
        self.viewer.server.scene.remove_by_name("/path")
        self.said("keyframes cleared")

    def play(self, client) -> None:
        """Fly the path in this browser at its fps (rendering follows the camera)."""
        if not self.path.keyframes:
            return self.said("add a keyframe first")
        c2w, fov = self.path.poses()
        for pose, f in zip(c2w, fov):
            look_through(client, pose, f, self.viewer.content.centre())
            time.sleep(1.0 / self.path.fps)

    def save_path(self) -> Optional[Path]:
        if not self.path.keyframes:
            self.said("add a keyframe first")
            return None
        p = save_path(self.path_file, self.path)
        self.said(f"wrote {p}: `toolkit render CHECKPOINT --path {p} --out DIR`")
        return p


class _TrainPanel:
    """Step, seconds and PSNR of a training run, its curve, and the pause button."""

    def __init__(self, gui, controls: Controls):
        from viser import uplot

        self.controls = controls
        with gui.add_folder("Training"):
            self.text = gui.add_markdown("waiting for the first step")
            self.pause = gui.add_button("Pause")
            self.seconds: list = []
            self.psnr: list = []
            self.plot = gui.add_uplot(data=(np.zeros(2), np.zeros(2)), series=(uplot.Series(label="seconds"),
                                      uplot.Series(label="val PSNR (dB)", stroke="red", width=2)),
                                      title="val PSNR against seconds", aspect=1.6,
                                      scales={"x": {"time": False, "auto": True}, "y": {"auto": True}})

        @self.pause.on_click
        def _(_):
            controls.paused = not controls.paused
            self.pause.label = "Resume" if controls.paused else "Pause"

    def update(self, row: dict) -> None:
        val = row.get("val_psnr")
        said = f"step **{row['step']}**, {row['seconds']:.1f} s, train PSNR {row['train_psnr']:.2f} dB"
        if val is not None:
            self.seconds.append(float(row["seconds"]))
            self.psnr.append(float(val))
            if len(self.psnr) >= 2:
                self.plot.data = (np.array(self.seconds), np.array(self.psnr))
        last = f", val {self.psnr[-1]:.2f} dB" if self.psnr else ""
        self.text.content = said + last + (" — **paused**" if self.controls.paused else "")
