"""``toolkit train --viewer``: the browser viewer fed by a training callback.

:class:`ViewerCallback` renders the latest weights between steps, in the training process (no
copy of the model, no thread racing the optimiser), under two rules:

* nobody connected: a step pays one dictionary lookup;
* someone connected: frames are rendered only while the viewer's share of the run's wall clock
  stays under ``share`` (default 8 %), so a watched run makes at most that share fewer steps.

The pause button holds the run between steps while the viewer keeps rendering; paused time is
kept out of the run's training seconds (``state.idle``), so a time budget is not spent by a pause.

Example:
    >>> cb = ViewerCallback(viewer=None)
    >>> cb.share
    0.08
"""

from __future__ import annotations

import time
from typing import Optional

from ..pipelines.callbacks import TrainingCallback

__all__ = ["ViewerCallback", "viewer_for_run"]


class ViewerCallback(TrainingCallback):
    """Show a training run in a :class:`~toolkit.viewer.server.Viewer` (made at ``setup`` by ``make_viewer(state)``
    when no ``viewer`` is given)."""

    description = "the browser viewer"

    def __init__(self, viewer=None, make_viewer=None, share: float = 0.08):
        self.viewer, self.make_viewer, self.share = viewer, make_viewer, float(share)
        self.started = time.monotonic()

    def setup(self, state, checkpoint: Optional[dict]) -> None:
        if self.viewer is None and self.make_viewer is not None:
            self.viewer = self.make_viewer(state)
        self.started = time.monotonic()

    def after_step(self, state) -> None:
        v = self.viewer
        if v is None or not v.server.get_clients():
            return
        v.model_version += 1
        if v.controls.paused:
            state.idle += self._hold(v)
        elif v.render_seconds <= self.share * (time.monotonic() - self.started):
            v.poll()

    def _hold(self, v) -> float:
        """Serve the viewer until the pause button is pressed again; returns the seconds held."""
        t0 = time.monotonic()
        while v.controls.paused and v.server.get_clients():
            if v.poll() == 0.0:
                time.sleep(0.02)
        held = time.monotonic() - t0
        self.started += held  # a pause is not wall clock the share is counted against
        return held

    def on_log(self, state, row: dict) -> None:
        if self.viewer is not None and self.viewer.controls.train is not None:
            self.viewer.controls.train.update(row)

    def on_end(self, state) -> None:
        v = self.viewer
        if v is None:
            return
        v.controls.said(f"training ended at step {state.step}; the last weights stay on view")
        wall = max(time.monotonic() - self.started, 1e-9)
        print(f"viewer: {v.frames_sent} frames rendered during the run, {v.render_seconds:.1f} s "
              f"({100 * v.render_seconds / wall:.1f} % of its wall clock)", flush=True)


def viewer_for_run(host: str, port: int, tag=None):
    """A ``make_viewer(state)`` for :class:`ViewerCallback`: the run's dataset, its model, its scene's near/far."""
    def make(state):
        from .content import content_from_dataset
        from .server import Viewer
        from .targets import model_renderer

        content = content_from_dataset(state.dataset, tag=tag)
        if state.cfg.get("aabb") is not None:
            content.aabb = tuple(float(v) for v in state.cfg["aabb"])
        renderer = model_renderer(state.model, content, state.dataset.near, state.dataset.far, state.background)
        viewer = Viewer(content, renderer, host=host, port=port, training=True, path_file=state.out_dir / "camera_path.json")
        print(f"viewer: {viewer.url} (training continues; open it in a browser)", flush=True)
        return viewer

    return make
