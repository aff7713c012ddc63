"""Camera paths: keyframes in a JSON file, interpolated into the poses a render follows.

The browser viewer (``toolkit view``) writes the file, ``toolkit render --path path.json`` reads it:
one format both ways. Each keyframe is a camera-to-world pose in OpenCV axes (x right, y down,
z forward) and a vertical field of view; between keyframes the position moves on a Catmull-Rom
spline through them and the rotation turns by spherical interpolation, each segment getting frames
in proportion to its length (a still camera that only turns gets its share by angle).

.. code-block:: json

    {"format": "toolkit-camera-path", "version": 1, "frames": 60, "fps": 15, "loop": false,
     "keyframes": [{"c2w": [[1, 0, 0, 0], [0, 1, 0, 0], [0, 0, 1, -4], [0, 0, 0, 1]], "fov_y": 0.69}, ...]}

Example:
    >>> from toolkit.cameras import orbit_poses
    >>> path = CameraPath([Keyframe(c.numpy(), 0.7) for c in orbit_poses(4, 4.0)], frames=9)
    >>> c2w, fov = path.poses()
    >>> c2w.shape, fov.shape, bool(np.allclose(c2w[0], path.keyframes[0].c2w))
    ((9, 4, 4), (9,), True)
    >>> CameraPath.from_json(path.to_json()).frames
    9
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from .errors import ToolkitError

__all__ = ["Keyframe", "CameraPath", "load_path", "save_path", "rotation_to_quaternion", "quaternion_to_rotation"]

FORMAT = "toolkit-camera-path"


@dataclass
class Keyframe:
    """A camera on the path: ``c2w`` ``(4, 4)`` (OpenCV axes) and the vertical field of view ``fov_y`` in radians."""

    c2w: np.ndarray
    fov_y: float

    def __post_init__(self):
        self.c2w = np.asarray(self.c2w, dtype=np.float64)
        if self.c2w.shape != (4, 4) or not np.isfinite(self.c2w).all():
            raise ToolkitError(f"a keyframe's c2w must be a finite 4x4 matrix, got shape {self.c2w.shape}")
        R = self.c2w[:3, :3]
        if np.abs(R.T @ R - np.eye(3)).max() > 1e-3 or np.linalg.det(R) < 0:
            raise ToolkitError("a keyframe's c2w rotation is not a rotation (R^T R != I or det < 0)")
        if not 0.0 < float(self.fov_y) < np.pi:
            raise ToolkitError(f"a keyframe's fov_y must lie in (0, pi) radians, got {self.fov_y}")
        self.fov_y = float(self.fov_y)


@dataclass
class CameraPath:
    """Keyframes and how to play them: ``frames`` in all at ``fps``; ``loop`` returns to the first keyframe."""

    keyframes: list = field(default_factory=list)
    frames: int = 60
    fps: int = 15
    loop: bool = False

    def poses(self) -> tuple[np.ndarray, np.ndarray]:
        """The path's ``frames`` poses ``(N, 4, 4)`` and fields of view ``(N,)``, through every keyframe."""
        if not self.keyframes:
            raise ToolkitError("the camera path has no keyframes")
        if self.frames < 1:
            raise ToolkitError(f"a camera path needs frames >= 1, got {self.frames}")
        keys = list(self.keyframes) + ([self.keyframes[0]] if self.loop and len(self.keyframes) > 1 else [])
        if len(keys) == 1:
            return np.repeat(keys[0].c2w[None], self.frames, 0), np.full(self.frames, keys[0].fov_y)
        s = _key_times(keys, self.frames)
        c2w = np.zeros((self.frames, 4, 4))
        c2w[:, 3, 3] = 1.0
        fov = np.zeros(self.frames)
        pos = np.stack([k.c2w[:3, 3] for k in keys])
        for n, t in enumerate(np.linspace(0.0, s[-1], self.frames)):
            i = min(int(np.searchsorted(s, t, side="right")) - 1, len(keys) - 2)
            u = (t - s[i]) / max(s[i + 1] - s[i], 1e-12)
            c2w[n, :3, 3] = _catmull_rom(pos, i, u)
            c2w[n, :3, :3] = quaternion_to_rotation(_slerp(rotation_to_quaternion(keys[i].c2w[:3, :3]),
                                                            rotation_to_quaternion(keys[i + 1].c2w[:3, :3]), u))
            fov[n] = (1 - u) * keys[i].fov_y + u * keys[i + 1].fov_y
        return c2w, fov

    def to_json(self) -> str:
        keys = [{"c2w": k.c2w.round(9).tolist(), "fov_y": round(k.fov_y, 9)} for k in self.keyframes]
        return json.dumps({"format": FORMAT, "version": 1, "frames": self.frames, "fps": self.fps, "loop": self.loop,
                           "keyframes": keys}, indent=1)

    @classmethod
    def from_json(cls, text: str, source: str = "the camera path") -> "CameraPath":
        try:
            d = json.loads(text)
        except ValueError as e:
            raise ToolkitError(f"{source} is not JSON: {e}") from None
        if not isinstance(d, dict) or d.get("format") != FORMAT:
            raise ToolkitError(f"{source} is not a toolkit camera path (no \"format\": \"{FORMAT}\")")
        keys = d.get("keyframes")
        if not isinstance(keys, list) or not keys:
            raise ToolkitError(f"{source} has no keyframes")
        try:
            frames, fps = int(d.get("frames", 60)), int(d.get("fps", 15))
            keyframes = [Keyframe(k["c2w"], k["fov_y"]) for k in keys]
        except (KeyError, TypeError, ValueError) as e:
            raise ToolkitError(f"{source}: a keyframe needs \"c2w\" (4x4) and \"fov_y\" (radians): {e}") from None
        except ToolkitError as e:
            raise ToolkitError(f"{source}: {e}") from None
        if frames < 1 or fps < 1:
            raise ToolkitError(f"{source}: frames and fps must be >= 1, got {frames}, {fps}")
        return cls(keyframes, frames, fps, bool(d.get("loop", False)))


def load_path(path) -> CameraPath:
    """Read a camera path file (:class:`CameraPath`'s JSON)."""
    p = Path(path)
    if not p.is_file():
        raise ToolkitError(f"no such camera path: {path}")
    return CameraPath.from_json(p.read_text(), f"camera path {path}")


def save_path(path, camera_path: CameraPath) -> Path:
    """Write a camera path file atomically."""
    from ._atomic import atomic_open

    with atomic_open(Path(path), "w") as f:
        f.write(camera_path.to_json())
    return Path(path)


def _key_times(keys, frames: int) -> np.ndarray:
    """Cumulative path parameter at each keyframe: segment length, or turned angle where the camera stands still."""
    pos = np.stack([k.c2w[:3, 3] for k in keys])
    dist = np.linalg.norm(np.diff(pos, axis=0), axis=1)
    scale = max(float(np.linalg.norm(pos - pos.mean(0), axis=1).max()), 1e-9)
    turn = np.array([_angle(keys[i].c2w[:3, :3], keys[i + 1].c2w[:3, :3]) for i in range(len(keys) - 1)])
    seg = np.maximum(dist / scale, turn) + 1e-6
    return np.concatenate([[0.0], np.cumsum(seg)])


def _angle(Ra: np.ndarray, Rb: np.ndarray) -> float:
    return float(np.arccos(np.clip((np.trace(Ra.T @ Rb) - 1) / 2, -1.0, 1.0)))


def _catmull_rom(pos: np.ndarray, i: int, u: float) -> np.ndarray:
    """The point at ``u`` in [0, 1] between ``pos[i]`` and ``pos[i+1]`` on the Catmull-Rom spline through all of ``pos``."""
    p0, p1, p2 = pos[max(i - 1, 0)], pos[i], pos[i + 1]
    p3 = pos[min(i + 2, len(pos) - 1)]
    return 0.5 * ((2 * p1) + (-p0 + p2) * u + (2 * p0 - 5 * p1 + 4 * p2 - p3) * u ** 2 + (-p0 + 3 * p1 - 3 * p2 + p3) * u ** 3)


def _slerp(qa: np.ndarray, qb: np.ndarray, u: float) -> np.ndarray:
    if qa @ qb < 0:
        qb = -qb
    d = float(np.clip(qa @ qb, -1.0, 1.0))
    if d > 0.9995:
        q = qa + u * (qb - qa)
    else:
        th = np.arccos(d)
        q = (np.sin((1 - u) * th) * qa + np.sin(u * th) * qb) / np.sin(th)
    return q / np.linalg.norm(q)


def rotation_to_quaternion(R: np.ndarray) -> np.ndarray:
    """A rotation matrix as a unit quaternion ``(w, x, y, z)`` with ``w >= 0``.

    Example:
        >>> rotation_to_quaternion(np.eye(3)).tolist()
        [1.0, 0.0, 0.0, 0.0]
    """
    R = np.asarray(R, dtype=np.float64)
    t = np.trace(R)
    if t > 0:
        s = 2.0 * np.sqrt(1.0 + t)
        q = [0.25 * s, (R[2, 1] - R[1, 2]) / s, (R[0, 2] - R[2, 0]) / s, (R[1, 0] - R[0, 1]) / s]
    else:
        i = int(np.argmax(np.diag(R)))
        j, k = (i + 1) % 3, (i + 2) % 3
        s = 2.0 * np.sqrt(max(1.0 + R[i, i] - R[j, j] - R[k, k], 1e-12))
        q = [0.0] * 4
        q[0] = (R[k, j] - R[j, k]) / s
        q[1 + i] = 0.25 * s
        q[1 + j] = (R[j, i] + R[i, j]) / s
        q[1 + k] = (R[k, i] + R[i, k]) / s
    q = np.asarray(q)
    q = q / np.linalg.norm(q)
    return -q if q[0] < 0 else q


def quaternion_to_rotation(q) -> np.ndarray:
    """A unit quaternion ``(w, x, y, z)`` as a rotation matrix.

    Example:
        >>> R = quaternion_to_rotation(rotation_to_quaternion(np.array([[0., -1, 0], [1, 0, 0], [0, 0, 1]])))
        >>> R.round(6).tolist()
        [[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]]
    """
    w, x, y, z = np.asarray(q, dtype=np.float64) / np.linalg.norm(q)
    return np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
                     [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
                     [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)]])
