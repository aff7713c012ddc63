"""A browser's camera as the toolkit's poses: viser's camera (OpenCV axes, as the toolkit's) to a
camera-to-world matrix, and a pose set into the browser. Shared by the server and its panel."""

from __future__ import annotations

import numpy as np

from ..camera_path import quaternion_to_rotation

__all__ = ["client_c2w", "look_through"]


def client_c2w(camera) -> np.ndarray:
    """A viser camera's pose as a camera-to-world matrix (OpenCV axes, as viser's own).

    Example:
        >>> from types import SimpleNamespace
        >>> client_c2w(SimpleNamespace(wxyz=np.array([1.0, 0, 0, 0]), position=np.array([0, 0, -4.0])))[:3, 3].tolist()
        [0.0, 0.0, -4.0]
    """
    c2w = np.eye(4)
    c2w[:3, :3] = quaternion_to_rotation(camera.wxyz)
    c2w[:3, 3] = camera.position
    return c2w


def look_through(client, c2w: np.ndarray, fov_y: float, pivot=None) -> None:
    """Set a browser's camera to ``c2w`` (OpenCV axes) and ``fov_y``: position, then look-at and up, so
    the roll is exact. The look-at point (what the mouse orbits) is the point of the optical axis
    nearest to ``pivot`` (the scene's centre), else one unit ahead."""
    c2w = np.asarray(c2w, dtype=np.float64)
    ahead = 1.0 if pivot is None else float((np.asarray(pivot) - c2w[:3, 3]) @ c2w[:3, 2])
    with client.atomic():
        client.camera.fov = float(fov_y)
        client.camera.position = c2w[:3, 3]
        client.camera.look_at = c2w[:3, 3] + c2w[:3, 2] * (ahead if ahead > 1e-6 else 1.0)
        client.camera.up_direction = -c2w[:3, 1]
