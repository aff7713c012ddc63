"""The live browser viewer: a viser server showing a scene and, given a model, rendering it from each browser's camera.

The server runs in its own threads; rendering happens only in :meth:`Viewer.poll`, called by
whoever owns the model: ``toolkit view`` in a loop (:meth:`Viewer.serve_forever`), a training run
between its steps (:class:`toolkit.viewer.training.ViewerCallback`). Each poll renders at most one
frame per connected browser: the lowest level (:class:`~toolkit.viewer.frames.Levels`) when its
camera moved, the next level up while it stands still, and the current level again when the
model's weights changed (``model_version``).

Example (no browser needed to build one):
    >>> import torch
    >>> from toolkit.cameras import Cameras, orbit_poses
    >>> from toolkit.data import SceneDataset, Split
    >>> from toolkit.viewer.content import content_from_dataset
    >>> ds = SceneDataset(Split(Cameras.from_focal(10.0, orbit_poses(3, 4.0), 8, 8), torch.rand(3, 8, 8, 3)))
    >>> v = Viewer(content_from_dataset(ds), port=0)
    >>> len(v.handles["cameras"]), v.url.startswith("http://127.0.0.1:")
    (3, True)
    >>> v.poll()   # no browser connected: nothing rendered
    0.0
    >>> v.close()
"""

from __future__ import annotations

import contextlib
import io
import time
from dataclasses import dataclass
from typing import Optional

import numpy as np

from .browser_camera import client_c2w, look_through
from .content import ViewContent
from .controls import Controls
from .frames import FrameRenderer, Levels
from .scene_nodes import add_content

__all__ = ["Viewer", "client_c2w", "look_through"]

STILL_SECONDS = 0.12  # a camera unmoved this long gets the next level up
REFRESH_SECONDS = 2.0  # a still view of a training model gets the new weights this often


@dataclass
class ClientView:
    """What was last sent to one browser: the camera and settings it was rendered for, its height, the weights."""

    key: Optional[tuple] = None
    height: Optional[int] = None
    version: int = -1
    moved_at: float = 0.0
    sent_at: float = 0.0
    frames: int = 0


class Viewer:
    """A viser server for ``content``; with ``renderer`` (:class:`FrameRenderer`) it renders the model too.

    ``full_height`` is the refined image's height (default: the first camera's); ``training`` adds
    the run's status, curve and pause button.
    """

    def __init__(self, content: ViewContent, renderer: Optional[FrameRenderer] = None, host: str = "127.0.0.1",
                 port: int = 8080, full_height: Optional[int] = None, training: bool = False, path_file=None,
                 title: str = "toolkit"):
        import viser

        self.content, self.renderer, self.model_version = content, renderer, 0
        with contextlib.redirect_stdout(io.StringIO()):  # viser prints a banner; the command prints its own URL line
            self.server = viser.ViserServer(host=host, port=port, label=title, verbose=False)
        self.server.gui.configure_theme(control_width="medium")
        self.render_seconds, self.frames_sent = 0.0, 0
        self._views: dict = {}
        self._hidden: Optional[int] = None  # the frustum looked through
        self.handles = add_content(self.server.scene, content, self.jump_to)
        height = full_height or (content.cameras[0].height if content.cameras else 200)
        self.levels = Levels(height)
        self.controls = Controls(self, height, renderer, training, path_file)
        self.server.on_client_connect(self._on_connect)

    @property
    def url(self) -> str:
        host = self.server.get_host()
        return f"http://{'127.0.0.1' if host in ('0.0.0.0', '') else host}:{self.server.get_port()}"

    def has_clients(self) -> bool:
        return bool(self.server.get_clients())

    def _on_connect(self, client) -> None:
        """A new browser starts outside the cameras, looking at the scene's centre."""
        fov = self.content.cameras[0].fov_y if self.content.cameras else 0.8
        look_through(client, self.content.overview(), fov, self.content.centre())

    def jump_to(self, event, camera) -> None:
        """A clicked frustum: look through that camera (its own frustum hidden, the last one's shown again)."""
        index = self.content.cameras.index(camera)
        if self._hidden is not None:
            self.handles["cameras"][self._hidden].visible = self.controls.show_cameras.value
        self.handles["cameras"][index].visible = False
        self._hidden = index
        look_through(event.client, camera.c2w, camera.fov_y, self.content.centre())
        self.controls.said(f"looking through {camera.name}")

    def poll(self) -> float:
        """Render at most one frame for each browser that needs one; returns the seconds spent."""
        if self.renderer is None:
            return 0.0
        spent = 0.0
        for client in list(self.server.get_clients().values()):
            spent += self._serve(client)
        return spent

    def _serve(self, client) -> float:
        state = self._camera_state(client)
        if state is None:
            return 0.0
        view = self._views.setdefault(client.client_id, ClientView())
        height = self._height_for(view, state)
        if height is None:
            return 0.0
        c2w, fov, aspect = state[0], state[1], state[2]
        t0 = time.perf_counter()
        img = self.renderer.render(c2w, fov, aspect, height, self.controls.output)
        full = height >= self.levels.full
        client.scene.set_background_image(img, format="png" if full else "jpeg", jpeg_quality=85)
        dt = time.perf_counter() - t0
        view.height, view.version, view.frames, view.sent_at = height, self.model_version, view.frames + 1, time.monotonic()
        self.render_seconds += dt
        self.frames_sent += 1
        self.levels.fit(self.renderer.cost_model() or self.renderer.seconds_per_ray, aspect)
        return dt

    def _camera_state(self, client):
        cam = client.camera
        try:
            c2w, fov, aspect = client_c2w(cam), float(cam.fov), float(cam.aspect)
        except (AssertionError, ZeroDivisionError):  # no camera message from this browser yet
            return None
        if not (np.isfinite(c2w).all() and 0 < fov < np.pi and aspect > 0):
            return None
        return c2w, fov, aspect

    def _height_for(self, view: ClientView, state) -> Optional[int]:
        """The height of the frame this browser needs now, or ``None`` (it has the best there is)."""
        c2w, fov, aspect = state
        key = (tuple(np.round(c2w[:3].ravel(), 5)), round(fov, 5), round(aspect, 4), self.controls.settings_key())
        now = time.monotonic()
        if key != view.key:
            view.key, view.moved_at, view.height = key, now, None
            return self.levels.heights[0]
        if now - view.moved_at < STILL_SECONDS:
            return None
        higher = self.levels.next(view.height)
        if higher is not None:
            return higher
        if view.version != self.model_version and now - view.sent_at >= REFRESH_SECONDS:
            return view.height  # new weights, at most every REFRESH_SECONDS (each image costs the browser a frame)
        return None

    def serve_forever(self, idle: float = 0.01) -> None:
        """Poll until Ctrl-C (a KeyboardInterrupt leaves it)."""
        while True:
            if self.poll() == 0.0:
                time.sleep(idle)

    def close(self) -> None:
        with contextlib.redirect_stdout(io.StringIO()):
            self.server.stop()
