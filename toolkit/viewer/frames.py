"""Rendering a model from a browser's camera, coarse while it moves and finer while it stands still.

:class:`FrameRenderer` turns a pinhole camera given the way a browser gives it (pose, vertical
field of view, aspect) into an image of the model, at a height chosen per frame. :class:`Levels`
picks that height: the lowest level is sized from the measured cost of a ray so that a frame of it
takes ``frame_budget`` seconds on this machine (so a slow laptop gets a coarser first image, not a
slower one), and each still frame after it doubles the height up to the full one.

Example:
    >>> import torch
    >>> from toolkit.models import build_model
    >>> model = build_model({"model": "vanilla", "width": 8, "depth": 2, "skips": [], "num_samples": 4})
    >>> r = FrameRenderer(model, near=2.0, far=6.0)
    >>> c2w = np.eye(4); c2w[2, 3] = -4.0
    >>> r.render(c2w, fov_y=0.7, aspect=1.5, height=8, output="rgb").shape
    (8, 12, 3)
    >>> Levels(full=200, lowest=50).heights
    [50, 100, 200]
"""

from __future__ import annotations

import time
from typing import Optional

import numpy as np
import torch

from ..cameras import Cameras
from ..errors import ToolkitError
from ..plots import colorize, to_uint8

__all__ = ["FrameRenderer", "Levels", "camera_K", "OUTPUTS"]

OUTPUTS = ("rgb", "depth", "opacity")


def camera_K(fov_y: float, height: int, width: int) -> np.ndarray:
    """The intrinsics of a ``height`` x ``width`` pinhole with vertical field of view ``fov_y`` (square pixels, centred).

    Example:
        >>> camera_K(2 * np.arctan(0.5), 100, 200).round(3).tolist()
        [[100.0, 0.0, 100.0], [0.0, 100.0, 50.0], [0.0, 0.0, 1.0]]
    """
    f = 0.5 * height / np.tan(0.5 * fov_y)
    return np.array([[f, 0.0, width / 2.0], [0.0, f, height / 2.0], [0.0, 0.0, 1.0]])


class FrameRenderer:
    """Renders ``model`` on ``background``; keeps the measured seconds per ray.

    ``near`` and ``far`` are the training cameras' ray interval. A browser camera closer to or
    farther from the scene than they were gets the interval moved by the difference
    (:meth:`ray_range`), given ``centre`` (the scene's) and ``distance`` (the training cameras'
    mean distance from it); without them the interval is used as it is.
    """

    def __init__(self, model, near: float, far: float, background=None, chunk: int = 16384, centre=None,
                 distance: Optional[float] = None):
        self.model, self.near, self.far, self.chunk = model, float(near), float(far), int(chunk)
        self.background = None if background is None else torch.as_tensor(background, dtype=torch.float32)
        self.centre = None if centre is None else np.asarray(centre, dtype=np.float64)
        self.distance = distance
        self.seconds_per_ray: Optional[float] = None
        self.timings: list = []  # (rays, seconds) of the recent frames

    def ray_range(self, c2w) -> tuple[float, float]:
        """The ray interval for a camera at ``c2w``: ``(near, far)`` moved by its distance to the
        centre less the training cameras' (never nearer than 1 % of the interval).

        Example:
            >>> r = FrameRenderer(None, 2.0, 6.0, centre=[0, 0, 0], distance=4.0)
            >>> pose = np.eye(4); pose[2, 3] = -6.0
            >>> r.ray_range(pose)
            (4.0, 8.0)
        """
        if self.centre is None or self.distance is None:
            return self.near, self.far
        shift = float(np.linalg.norm(np.asarray(c2w)[:3, 3] - self.centre)) - self.distance
        near = max(self.near + shift, 0.01 * (self.far - self.near))
        return near, max(self.far + shift, near + 1e-3)

    def render(self, c2w, fov_y: float, aspect: float, height: int, output: str = "rgb") -> np.ndarray:
        """A uint8 ``(height, round(height * aspect), 3)`` image of ``output`` (rgb, depth or opacity) from ``c2w``."""
        if output not in OUTPUTS:
            raise ToolkitError(f"the viewer renders {', '.join(OUTPUTS)}, not {output!r}")
        height = max(1, int(height))
        width = max(1, int(round(height * aspect)))
        K = torch.tensor(camera_K(fov_y, height, width), dtype=torch.float32)
        cams = Cameras.from_K(K, torch.as_tensor(np.asarray(c2w), dtype=torch.float32)[None], height, width)
        need = ("depth", "opacity") if output == "depth" else (output,)
        t0 = time.perf_counter()
        rng = torch.get_rng_state()
        try:
            with torch.no_grad():
                near, far = self.ray_range(c2w)
                out = self.model.render_image(cams, 0, near, far, need, self.chunk, self.background)
        finally:
            torch.set_rng_state(rng)  # a frame between training steps leaves the run's random stream alone
        self._measured(time.perf_counter() - t0, height * width)
        return self.to_image(out, output, near, far)

    def to_image(self, out: dict, output: str, near: float, far: float) -> np.ndarray:
        """The rendered tensors as a uint8 picture: depth coloured between ``near`` and ``far`` where opaque."""
        if output == "rgb":
            return to_uint8(out["rgb"])
        if output == "opacity":
            return to_uint8(out["opacity"].expand(*out["opacity"].shape[:-1], 3))
        acc = out["opacity"][..., 0]
        depth = out["depth"][..., 0] / acc.clamp_min(1e-6)
        return colorize(depth, near, far, (acc >= 0.05).numpy())

    def _measured(self, seconds: float, rays: int) -> None:
        self.timings = (self.timings + [(rays, seconds)])[-24:]
        per = seconds / max(rays, 1)
        self.seconds_per_ray = per if self.seconds_per_ray is None else 0.7 * self.seconds_per_ray + 0.3 * per

    def cost_model(self) -> Optional[tuple[float, float]]:
        """``(seconds a frame, seconds a ray)`` fitted to the recent frames (a line: small frames pay a
        fixed cost too), or ``None`` before two frames of different sizes."""
        t = np.array(self.timings, dtype=np.float64)
        if len(t) < 2 or np.ptp(t[:, 0]) == 0:
            return None
        b, a = np.polyfit(t[:, 0], t[:, 1], 1)
        if b <= 0:
            return None
        return max(float(a), 0.0), float(b)


class Levels:
    """The heights a still camera steps through: ``lowest``, then doubled, up to ``full``.

    ``lowest`` given or sized by :meth:`fit` so one frame of it costs ``frame_budget`` seconds.
    """

    def __init__(self, full: int, lowest: Optional[int] = None, frame_budget: float = 0.08, smallest: int = 24):
        self.full, self.frame_budget, self.smallest = int(full), float(frame_budget), int(smallest)
        self.lowest = min(int(lowest), self.full) if lowest else min(self.full, 64)

    @property
    def heights(self) -> list:
        h, out = self.lowest, []
        while h < self.full:
            out.append(h)
            h *= 2
        return out + [self.full]

    def fit(self, cost, aspect: float) -> None:
        """Size the lowest level so that its ``lowest^2 * aspect`` rays take ``frame_budget`` seconds.

        ``cost`` is seconds a ray, or ``(seconds a frame, seconds a ray)``
        (:meth:`FrameRenderer.cost_model`); a frame's fixed cost over the budget gives the smallest level.

        Example:
            >>> lv = Levels(full=200)
            >>> lv.fit((0.02, 1e-5), 1.0); lv.lowest     # (0.08 - 0.02) / 1e-5 rays
            77
        """
        if not cost:
            return
        fixed, per_ray = (0.0, cost) if np.isscalar(cost) else cost
        room = self.frame_budget - fixed
        h = int(np.sqrt(room / (per_ray * max(aspect, 1e-3)))) if room > 0 else 0
        self.lowest = int(np.clip(h, min(self.smallest, self.full), self.full))

    def next(self, rendered: Optional[int]) -> Optional[int]:
        """The height after ``rendered`` (``None``: nothing yet, the lowest); ``None`` once at full height."""
        if rendered is None:
            return self.heights[0]
        higher = [h for h in self.heights if h > rendered]
        return higher[0] if higher else None
