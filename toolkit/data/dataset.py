"""The dataset types every loader returns: :class:`Split` and :class:`SceneDataset`."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Optional

import torch

from ..cameras import Cameras
from ..errors import ToolkitError

__all__ = ["Split", "SceneDataset"]


@dataclass
class Split:
    """One split of a dataset: its cameras and, except for pose-only splits, its images.

    Attributes:
        cameras: ``N`` cameras (OpenCV axes, pixel centres at +0.5).
        images: ``(N, H, W, 3)`` float32 in ``[0, 1]``, or ``None`` (e.g. CS180's test poses).

    Example:
        >>> from toolkit.cameras import orbit_poses
        >>> test = Split(Cameras.from_focal(20.0, orbit_poses(5, 4.0), 8, 8))   # poses only
        >>> len(test), test.images is None
        (5, True)
    """

    cameras: Cameras
    images: Optional[torch.Tensor] = None

    def __len__(self) -> int:
        return len(self.cameras)

    def __repr__(self) -> str:
        """A one-line summary: the cameras' and the images' shape, never their values.

        Example:
            >>> from toolkit.cameras import orbit_poses
            >>> Split(Cameras.from_focal(20.0, orbit_poses(3, 4.0), 8, 8), torch.zeros(3, 8, 8, 3))
            Split(cameras=Cameras(n=3, 8x8, fx=20, device=cpu), images=(3, 8, 8, 3) float32)
        """
        images = "None" if self.images is None else f"{tuple(self.images.shape)} {str(self.images.dtype).replace('torch.', '')}"
        return f"Split(cameras={self.cameras!r}, images={images})"

    def summary(self) -> str:
        """``"N views HxW"`` for a split with images, ``"N poses HxW"`` for a pose-only one.

        Example:
            >>> from toolkit.cameras import orbit_poses
            >>> Split(Cameras.from_focal(20.0, orbit_poses(5, 4.0), 8, 6)).summary()
            '5 poses 8x6'
        """
        kind = "poses" if self.images is None else "views"
        return f"{len(self)} {kind} {self.cameras.height}x{self.cameras.width}"


def _numbers(values) -> str:
    """``[-1.5, 0, 2]``: a box or a colour, each number in its shortest form."""
    return "[" + ", ".join(f"{float(v):g}" for v in values) + "]"


@dataclass
class SceneDataset:
    """Posed images of one scene, split into train / val / test.

    Attributes:
        train, val, test: the splits (any may be ``None``: a held-out file may hold only a test
            split; a job asks for the split it needs with :meth:`split`).
        near, far: the ray interval to render.
        background: the colour the images were composited on, ``(3,)`` floats, or ``None``.
        aabb: the scene box ``[xmin, ymin, zmin, xmax, ymax, zmax]`` in world units, or ``None``
            (unknown: models fall back to their preset's box).
        background_model: how a model should treat what lies outside the box: ``None`` (the
            images have a plain background, e.g. Lego's black) or one of
            :data:`toolkit.fields.BACKGROUND_MODELS`, e.g. ``"directional"`` (a colour by view
            direction) or ``"room"`` (a capture on a floor: a contracted 3D outside whose rays
            going down end on the floor ``z = 0``; see :class:`toolkit.fields.ContractedBackground`).
        view_dependence: whether a model should learn view-dependent colour from these photos:
            ``None`` (the model's default) or ``False`` (a phone capture: a view term there fits each
            photo's exposure and pose error, not the scene: it lowers the val PSNR there,
            benchmarks/results/capture_mouse_history.md). ``False`` turns the fast model's view
            grid off (``view_sh_degree = 0``).
        grid_lr_scale: the ``fast`` model's learning rate relative to its preset's, or ``None`` (the
            preset's). A phone capture asks for ``0.3``: its val PSNR peaks early and then falls as
            the grids fit what differs from photo to photo
            (benchmarks/results/capture_mouse_history.md).
        source: where it was loaded from.

    Example:
        >>> from toolkit.cameras import orbit_poses
        >>> cams = Cameras.from_focal(20.0, orbit_poses(3, 4.0), 8, 8)
        >>> ds = SceneDataset(train=Split(cams, torch.zeros(3, 8, 8, 3)), near=2.0, far=6.0)
        >>> ds.split("train").images.shape, ds.image_size
        (torch.Size([3, 8, 8, 3]), (8, 8))
    """

    train: Optional[Split] = None
    val: Optional[Split] = None
    test: Optional[Split] = None
    near: float = 2.0
    far: float = 6.0
    background: Optional[tuple] = None
    aabb: Optional[tuple] = None
    background_model: Optional[str] = None
    view_dependence: Optional[bool] = None
    grid_lr_scale: Optional[float] = None
    sparse_points: Optional[tuple] = None
    source: str = ""
    extras: dict = field(default_factory=dict)

    def __repr__(self) -> str:
        """A one-line summary: each split's size, the scene facts that are set, the source.

        Example:
            >>> from toolkit.cameras import orbit_poses
            >>> cams = Cameras.from_focal(20.0, orbit_poses(3, 4.0), 8, 8)
            >>> SceneDataset(train=Split(cams, torch.zeros(3, 8, 8, 3)), test=Split(cams), near=2.0, far=6.0,
            ...              aabb=(-1, -1, -1, 1, 1, 1), background=(1.0, 1.0, 1.0), source="lego.npz")
            SceneDataset(train=3 views 8x8, test=3 poses 8x8, near=2, far=6, aabb=[-1, -1, -1, 1, 1, 1], background=[1, 1, 1], source='lego.npz')
        """
        parts = [f"{name}={s.summary()}" for name, s in (("train", self.train), ("val", self.val), ("test", self.test))
                 if s is not None]
        parts += [f"near={float(self.near):g}", f"far={float(self.far):g}"]
        for name in ("aabb", "background"):
            if getattr(self, name) is not None:
                parts.append(f"{name}={_numbers(getattr(self, name))}")
        for name in ("background_model", "view_dependence", "grid_lr_scale"):
            if getattr(self, name) is not None:
                parts.append(f"{name}={getattr(self, name)!r}")
        if self.source:
            parts.append(f"source={self.source!r}")
        if self.extras:
            parts.append(f"extras={sorted(self.extras)}")
        return f"SceneDataset({', '.join(parts)})"

    def split(self, name: str) -> Split:
        s = getattr(self, name, None) if name in ("train", "val", "test") else None
        if s is None:
            raise ToolkitError(f"{self.source or 'dataset'} has no {name!r} split")
        return s

    def scene_config(self) -> dict:
        """The model settings this dataset knows (its box, how to treat its background, whether its
        photos support view-dependent colour): they fill a model's config where the config leaves
        them to the preset (a model takes the ones it knows).

        Example:
            >>> from toolkit.cameras import orbit_poses
            >>> cams = Cameras.from_focal(20.0, orbit_poses(3, 4.0), 8, 8)
            >>> SceneDataset(train=Split(cams), aabb=(-1, -1, -1, 1, 1, 1), background_model="directional").scene_config()
            {'aabb': [-1.0, -1.0, -1.0, 1.0, 1.0, 1.0], 'background_model': 'directional'}
            >>> SceneDataset(train=Split(cams), view_dependence=False, grid_lr_scale=0.3).scene_config()
            {'view_sh_degree': 0, 'grid_lr_scale': 0.3}
        """
        out = {}
        if self.aabb is not None:
            out["aabb"] = [float(v) for v in self.aabb]
        if self.background_model is not None:
            out["background_model"] = self.background_model
        if self.view_dependence is False:
            out["view_sh_degree"] = 0
        if self.grid_lr_scale is not None:
            out["grid_lr_scale"] = float(self.grid_lr_scale)
        return out

    @property
    def image_size(self) -> tuple[int, int]:
        """``(H, W)`` of the dataset's cameras (every split has the same)."""
        first = next(s for s in (self.train, self.val, self.test) if s is not None)
        return first.cameras.height, first.cameras.width
