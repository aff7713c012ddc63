"""What a model may put outside its scene box: a colour by direction, a floor, a contracted 3D outside.

:class:`DirectionalBackground` (an environment map), :class:`GroundBackground` (the floor plane of a
capture, and the room as a colour by direction) and :class:`ContractedBackground` (a voxel field in
mip-NeRF 360's contracted space, optionally ended by the floor); :func:`background_field` builds the
one a model's config names (:data:`BACKGROUND_MODELS`, sized by :data:`BACKGROUND_DEFAULTS`).
"""

from __future__ import annotations

import math
from typing import Optional, Sequence

import torch
from torch import nn
from torch.nn import functional as F

from .._checks import check_aabb, check_last_dims, check_nonnegative_int, check_positive_int, check_positive_number
from ..encodings import DenseGrid
from ..occupancy import ray_aabb_distances
from ..rendering import volume_weights
# the background settings every preset takes (background_field reads them) are declared with every
# other setting, their defaults, ranges and reasons, in toolkit.settings
from ..settings import BACKGROUND_DEFAULTS, BACKGROUND_MODEL_CHOICES
from .contraction import contract
from .voxel import VoxelField

__all__ = ["DirectionalBackground", "GroundBackground", "ContractedBackground", "background_field",
           "BACKGROUND_MODELS", "BACKGROUND_DEFAULTS"]

#: what a model may put outside its scene box (``background_model``): nothing (a colour), a colour by
#: direction, the floor plane + a colour by direction, a contracted 3D outside, or the contracted
#: outside ended by the floor plane (a capture on a floor: what ``toolkit capture`` asks for)
BACKGROUND_MODELS = BACKGROUND_MODEL_CHOICES


def _flat_rays(directions: torch.Tensor, origins: Optional[torch.Tensor], who: str):
    """``(lead shape, (N, 3) float directions, (N, 3) float origins)`` of a background field's rays."""
    check_last_dims("directions", directions, (3,))
    if origins is None:
        raise ValueError(f"{who} needs the rays' origins")
    check_last_dims("origins", origins, (3,))
    d = directions.reshape(-1, 3).float()
    return directions.shape[:-1], d, origins.reshape(-1, 3).float().expand_as(d)


class DirectionalBackground(nn.Module):
    """What lies outside the scene box, as a colour by view direction: a learned environment map.

    A real capture sees the floor and the room beyond any box; with nothing to explain them, a
    field fills the box with floaters. This field gives each ray a colour ``sigmoid(g(u, v))`` of a
    bilinear ``(H, W)`` grid over the direction's equirectangular coordinates (azimuth about
    ``up``, elevation), blended behind the box's content by the remaining transmittance (see
    :func:`toolkit.rendering.render_rgb`'s per-ray background). It costs one 4-row gather a ray.

    Args:
        resolution: ``(H, W)`` grid vertices (elevation, azimuth).
        up: the world's up axis (``(0, 0, 1)``: a tag lying on the floor; Lego's z is up too).

    Shapes: ``directions (..., 3)`` unit vectors -> ``(..., 3)`` colours in ``[0, 1]``.

    Example:
        >>> bg = DirectionalBackground((8, 16))
        >>> bg(torch.nn.functional.normalize(torch.randn(5, 3), dim=-1)).shape
        torch.Size([5, 3])
    """

    def __init__(self, resolution: Sequence[int] = (64, 128), up: Sequence[float] = (0.0, 0.0, 1.0)):
        super().__init__()
        res = tuple(int(r) for r in resolution)
        if len(res) != 2 or any(r < 2 for r in res):
            raise ValueError(f"resolution must be two ints >= 2, got {resolution!r}")
        up_t = torch.as_tensor(up, dtype=torch.float32)
        if up_t.shape != (3,) or not bool(torch.isfinite(up_t).all()) or float(up_t.norm()) == 0:
            raise ValueError(f"up must be a non-zero 3-vector, got {up!r}")
        up_t = up_t / up_t.norm()
        # an orthonormal frame (e1, e2, up) for the azimuth
        helper = torch.tensor([1.0, 0.0, 0.0]) if abs(float(up_t[0])) < 0.9 else torch.tensor([0.0, 1.0, 0.0])
        e1 = F.normalize(helper - (helper @ up_t) * up_t, dim=0)
        self.register_buffer("frame", torch.stack([e1, torch.linalg.cross(up_t, e1), up_t]), persistent=False)
        self.resolution = res
        self.grid = DenseGrid(res, 3)

    def forward(self, directions: torch.Tensor, origins: Optional[torch.Tensor] = None) -> torch.Tensor:
        """Colours ``(..., 3)`` of unit ``directions`` ``(..., 3)`` (``origins`` are not needed: the map is at infinity)."""
        check_last_dims("directions", directions, (3,))
        lead = directions.shape[:-1]
        d = F.normalize(directions.reshape(-1, 3).float(), dim=-1) @ self.frame.T
        # azimuth and elevation by atan2 on inputs kept off (0, 0): at the poles (straight up or
        # down) asin's and atan2's gradients are infinite or NaN, and pose refinement reads them
        h2 = d[:, 0] ** 2 + d[:, 1] ** 2
        off_pole = h2 > 1e-12
        u = torch.atan2(torch.where(off_pole, d[:, 1], torch.zeros_like(h2)),
                        torch.where(off_pole, d[:, 0], torch.ones_like(h2))) / (2 * math.pi) + 0.5
        elevation = torch.atan2(d[:, 2], torch.where(off_pole, h2, torch.ones_like(h2)).sqrt())
        v = torch.where(off_pole, elevation, torch.sign(d[:, 2]) * (math.pi / 2)) / math.pi + 0.5
        return torch.sigmoid(self.grid(torch.stack([v, u], dim=-1))).reshape(*lead, 3)


class GroundBackground(nn.Module):
    """What lies outside the scene box of a capture on a floor: the ground plane, and the room as a colour by direction.

    A capture's world frame is the tag's, so the floor the object stands on is the plane ``z = 0``.
    A ray that goes down meets it at ``o + t d``; its colour there is ``sigmoid(g(q))`` of a bilinear
    ``R x R`` grid over the plane, contracted around the box (mip-NeRF 360's contraction in 2D:
    ``q = p`` inside the box's footprint, ``q = (2 - 1/r) p / r`` beyond, with ``p`` the hit point
    relative to the box's centre in units of its half side and ``r = |p|_inf``), so the grid is
    fine near the object and coarse far away, and the whole infinite floor fits. Unlike a colour
    by direction, the floor seen from many places stays one floor (parallax). Rays that go up (or
    run parallel to the floor) take the colour of a :class:`DirectionalBackground`.

    A real floor is glossy: varnished wood shows the room's lights in a sheen that moves with the
    camera, which a texture cannot hold (it keeps the floor's mean look). With
    ``reflection_resolution > 0`` the floor's colour logit gets a reflection term
    ``k(q) * m(r)``: ``m`` a bilinear map of what the floor reflects by the mirrored view direction
    ``r = (dx, dy, -dz)`` (a ``reflection_resolution``-square grid over the stereographic projection
    of the upper hemisphere, ``(rx, ry) / (1 + rz)`` in the unit disk; zero at the start), ``k`` a
    ``gloss_resolution``-square grid of how glossy the floor is where the ray meets it (over the
    texture's contracted square, 1 at the start: a printed page can turn it off). One map serves
    every point of the floor, so the sheen seen in one photo predicts it in the next (Ref-NeRF
    parametrises view dependence by the reflected direction for the same reason).
    :meth:`floor_logits` gives the texture's logit and the term, which :class:`ContractedBackground`
    adds to the colour of every ray that ends on the floor.

    Args:
        aabb: the scene box ``[xmin, ymin, zmin, xmax, ymax, zmax]`` (world units, z up).
        resolution: grid vertices per side of the plane's contracted square.
        sky_resolution: ``(H, W)`` of the directional map for rays that do not meet the floor.
        height: the floor's ``z`` (0: the tag's plane).
        reflection_resolution: vertices per side of the reflection map ``m`` (0: a matte floor, no
            reflection term).
        gloss_resolution: vertices per side of the gloss grid ``k``.
        reflection_lr_scale: the map's table is read times this factor, so that Adam (whose steps do
            not depend on a gradient's scale) moves ``m`` at this fraction of its group's lr; the
            table starts at zero, so nothing else changes.

    Shapes: ``directions (..., 3)`` and ``origins (..., 3)`` -> ``(..., 3)`` colours in ``[0, 1]``.

    Example:
        >>> bg = GroundBackground([-1, -1, 0, 1, 1, 1], resolution=8, sky_resolution=(4, 8))
        >>> o = torch.tensor([[0.0, 0.0, 2.0], [0.0, 0.0, 2.0]])
        >>> d = torch.tensor([[0.0, 0.6, -0.8], [0.0, 0.6, 0.8]])   # down to the floor, up to the room
        >>> bg(d, o).shape, bg.hits_floor(d, o)[0].tolist()
        (torch.Size([2, 3]), [True, False])
    """

    def __init__(self, aabb: Sequence[float], resolution: int = 256, sky_resolution: Sequence[int] = (64, 128),
                 height: float = 0.0, reflection_resolution: int = 0, gloss_resolution: int = 16,
                 reflection_lr_scale: float = 1.0):
        super().__init__()
        box = check_aabb(aabb)
        check_positive_int("resolution", resolution)
        if resolution < 2:
            raise ValueError(f"resolution must be >= 2, got {resolution}")
        check_nonnegative_int("reflection_resolution", reflection_resolution)
        if reflection_resolution:
            check_positive_int("gloss_resolution", gloss_resolution)
            if reflection_resolution < 2 or gloss_resolution < 2:
                raise ValueError(f"reflection_resolution and gloss_resolution must be >= 2 (or the first 0: no "
                                 f"reflection), got {reflection_resolution} and {gloss_resolution}")
        self.register_buffer("center", (box[:2] + box[3:5]) / 2, persistent=False)
        self.register_buffer("half_side", ((box[3:5] - box[:2]) / 2).max(), persistent=False)
        self.height = float(height)
        self.plane = DenseGrid((resolution, resolution), 3)
        self.sky = DirectionalBackground(sky_resolution)
        self.reflection_map = self.gloss = None
        if reflection_resolution:
            self.reflection_map = DenseGrid((reflection_resolution, reflection_resolution), 3)
            self.gloss = DenseGrid((gloss_resolution,) * 2, 1, init_value=1.0)
        self.reflection_lr_scale = check_positive_number("reflection_lr_scale", reflection_lr_scale)

    def hits_floor(self, directions: torch.Tensor, origins: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Whether each ray meets the floor in front of its origin (``(...)`` bool) and where: ``(..., 2)`` xy."""
        t = self.floor_distance(directions, origins)
        hit = torch.isfinite(t)
        xy = origins[..., :2] + torch.where(hit, t, torch.zeros_like(t)).clamp(max=1e6)[..., None] * directions[..., :2]
        return hit, xy

    def floor_distance(self, directions: torch.Tensor, origins: torch.Tensor) -> torch.Tensor:
        """``(...)`` distance along each ray to the floor (``inf`` for a ray that does not meet it in front)."""
        dz = directions[..., 2]
        t = (self.height - origins[..., 2]) / torch.where(dz.abs() > 1e-6, dz, torch.full_like(dz, -1e-6))
        return torch.where((dz < -1e-6) & (t > 0), t, torch.full_like(t, float("inf")))

    def forward(self, directions: torch.Tensor, origins: Optional[torch.Tensor] = None) -> torch.Tensor:
        lead, d, o = _flat_rays(directions, origins, "GroundBackground")
        hit, xy = self.hits_floor(d, o)
        texture, reflection = self.floor_logits(d, xy)
        floor = torch.sigmoid(texture if reflection is None else texture + reflection)
        return torch.where(hit[:, None], floor, self.sky(d)).reshape(*lead, 3)

    def _texture_coords(self, xy: torch.Tensor) -> torch.Tensor:
        """``(M, 2)`` coordinates in ``[0, 1]^2`` of floor points ``xy`` ``(M, 2)``: the contracted square."""
        return contract((xy - self.center) / self.half_side) / 4 + 0.5

    def floor_logits(self, directions: torch.Tensor, xy: torch.Tensor) -> tuple[torch.Tensor, Optional[torch.Tensor]]:
        """The floor's colour logits for rays ``directions`` ``(M, 3)`` that meet it at ``xy`` ``(M, 2)`` (world units).

        Returns ``(texture, reflection)``, each ``(M, 3)``: the contracted texture's logit ``g(q)``, and the
        reflection term ``k(q) * m(r)`` added to it (see the class text; ``None`` for a matte floor).
        The floor's colour is ``sigmoid(texture + reflection)``.
        """
        q = self._texture_coords(xy)
        texture = self.plane(q)
        if self.reflection_map is None:
            return texture, None
        r = F.normalize(directions, dim=-1)
        # the mirrored direction (dx, dy, -dz) points up for every ray that meets the floor; its
        # stereographic projection (x, y) / (1 + z) fills the unit disk, smooth everywhere (no pole,
        # no seam: the directions' gradients stay finite for a ray straight down)
        up = (-r[:, 2]).clamp_min(0.0)
        disk = r[:, :2] / (1.0 + up[:, None])
        m = self.reflection_map((disk.clamp(-1.0, 1.0) + 1.0) / 2) * self.reflection_lr_scale
        return texture, self.gloss(q) * m


def _with_logit_added(rgb: torch.Tensor, logit: torch.Tensor) -> torch.Tensor:
    """``sigmoid(logit(rgb) + logit)``: colours ``rgb`` in ``[0, 1]`` moved by a logit offset (clamped off 0 and 1).

    Example:
        >>> _with_logit_added(torch.tensor([[0.5, 0.25, 1.0]]), torch.zeros(1, 3))
        tensor([[0.5000, 0.2500, 0.9999]])
    """
    return torch.sigmoid(torch.logit(rgb.clamp(1e-4, 1 - 1e-4)) + logit)



class ContractedBackground(nn.Module):
    """Everything outside the scene box, as a voxel radiance field in contracted space (mip-NeRF 360, DVGO v2).

    A real capture sees the floor, the walls and the furniture beyond the box. This field holds
    them at their true distances: world points are expressed in contraction units (``p = (x - c) / u``
    with ``u = contraction * h``, ``h`` the box's half extents: with ``contraction = 1`` the box becomes
    the cube ``[-1, 1]^3``), contracted by :func:`contract` into ``[-2, 2]^3`` and looked
    up in a dense :class:`VoxelField` over that cube (fine near the box, coarse far away, the whole
    unbounded scene in one table). Each ray is rendered from where it leaves the box (or, when it
    misses the box, from where it passes nearest the box's centre) to infinity with ``num_samples`` samples spaced
    ``t = t0 + U q / (1 - q)``, ``U`` the largest unit (half of them within one unit of ``t0``, the rest
    ever sparser out to about 1000 units) and jittered in training; intervals are measured in
    contracted space, and the last sample, on the cube's surface (infinity), is opaque: the sky.
    The result is the colour behind the box's content, composited by the box's transmittance
    (:func:`toolkit.rendering.render_rgb`'s per-ray background), which is exact volume rendering
    for everything behind the box. Unlike a colour by direction, a wall seen from many places
    stays one wall (parallax).

    Args:
        aabb: the scene box ``[xmin, ymin, zmin, xmax, ymax, zmax]`` (world units).
        resolution: grid vertices per axis over the contracted cube (with ``contraction = 1`` the box
            itself is its inner half, which rays behind the box never sample: the outside gets ``7/8``
            of the table).
        num_samples: samples per ray outside the box.
        density_scale, initial_density: densities per contracted unit (see :class:`VoxelField`).
        floor_resolution: ``None`` (no floor) or the texture side of the floor plane that ends
            the rays going down (a :class:`GroundBackground`'s); floor_height: its ``z``.
        reflection_resolution, gloss_resolution, reflection_lr_scale: the floor's reflection term
            (:class:`GroundBackground`), added to the colour of every ray that ends on the floor,
            whether the texture or the voxels in front of it paint it (0: a matte floor).
        contraction: the contraction's unit in box half-sides (1: the box is the unit cube; ``k > 1``
            keeps space linear out to ``k`` half-sides and gives the far room more of the table).

    Shapes: ``directions (..., 3)`` unit vectors and ``origins (..., 3)`` -> ``(..., 3)`` colours in
    ``[0, 1]``.

    Example:
        >>> bg = ContractedBackground([-1, -1, -1, 1, 1, 1], resolution=8, num_samples=8)
        >>> o = torch.tensor([[0.0, 0.0, -3.0], [5.0, 0.0, -3.0]])   # one ray through the box, one beside it
        >>> d = torch.tensor([[0.0, 0.0, 1.0], [0.0, 0.0, 1.0]])
        >>> bg(d, o).shape, bg.start_distance(d, o).tolist()
        (torch.Size([2, 3]), [4.0, 3.0])
    """

    def __init__(self, aabb: Sequence[float], resolution: int = 64, num_samples: int = 32,
                 density_scale: float = 20.0, initial_density: float = 0.01, floor_resolution: Optional[int] = None,
                 floor_height: float = 0.0, contraction: float = 1.0, reflection_resolution: int = 0,
                 gloss_resolution: int = 16, reflection_lr_scale: float = 1.0):
        super().__init__()
        box = check_aabb(aabb)
        if not contraction >= 1.0:
            raise ValueError(f"contraction must be >= 1, got {contraction}")
        check_positive_int("resolution", resolution)
        check_positive_int("num_samples", num_samples)
        if resolution < 2 or num_samples < 2:
            raise ValueError(f"resolution and num_samples must be >= 2, got {resolution} and {num_samples}")
        self.register_buffer("aabb", box, persistent=False)
        self.register_buffer("center", (box[:3] + box[3:]) / 2, persistent=False)
        # the contraction's unit per axis: the box's half extents times `contraction` (1: space beyond
        # the box is contracted; k > 1: linear out to k half-sides, the far room gets more of the table)
        self.register_buffer("unit", (box[3:] - box[:3]) / 2 * float(contraction), persistent=False)
        self.num_samples = int(num_samples)
        self.field = VoxelField([-2.0, -2.0, -2.0, 2.0, 2.0, 2.0], resolution, sh_degree=0,
                                density_scale=density_scale, initial_density=initial_density)
        # the floor: an opaque plane that ends the rays going down (its texture a GroundBackground's)
        if reflection_resolution and floor_resolution is None:
            raise ValueError("reflection_resolution needs a floor (floor_resolution)")
        self.floor = None if floor_resolution is None else GroundBackground(
            aabb, floor_resolution, (2, 2), floor_height, reflection_resolution, gloss_resolution, reflection_lr_scale)

    def start_distance(self, directions: torch.Tensor, origins: torch.Tensor) -> torch.Tensor:
        """``(N,)`` distances along each ray where the outside begins: the box's exit, or 0 for a ray that misses it."""
        t_enter, t_exit = ray_aabb_distances(origins, directions, self.aabb)
        hit = (t_exit > t_enter) & (t_exit > 0)
        # a ray beside the box starts where it passes the box's centre: the space between a camera
        # and the scene is free, and samples there would let floaters explain single photos
        t_closest = ((self.center - origins) * directions).sum(-1).clamp_min(0.0)
        return torch.where(hit, t_exit, t_closest)

    def forward(self, directions: torch.Tensor, origins: Optional[torch.Tensor] = None) -> torch.Tensor:
        lead, d, o = _flat_rays(directions, origins, "ContractedBackground")
        n, s = d.shape[0], self.num_samples
        scale = self.unit.max()
        t0 = self.start_distance(d, o)
        # u in [0, u_end): t = t0 + scale u / (1 - u) runs from t0 to 1000 units (u_max), or to
        # the floor; jittered within each bin in training
        u_max = 1000.0 / 1001.0
        u_end = torch.full_like(t0, u_max)
        if self.floor is not None:
            t_floor = self.floor.floor_distance(d, o)
            on_floor = torch.isfinite(t_floor)
            gap = (torch.where(on_floor, t_floor, t0) - t0).clamp_min(0.0)
            u_end = torch.where(on_floor, (gap / (scale + gap)).clamp(max=u_max), u_end)
        u = torch.arange(s, device=d.device, dtype=d.dtype).expand(n, s)
        u = (u + (torch.rand(n, s, device=d.device) if self.training else 0.5)) * (u_end[:, None] / s)
        t = t0[:, None] + scale * u / (1 - u)
        x = contract((o[:, None, :] + t[..., None] * d[:, None, :] - self.center) / self.unit)
        # the last sample is opaque: the floor where the ray meets it, else the cube's surface (infinity)
        x = torch.cat([x, contract(d[:, None, :] / self.unit * 1e9)], dim=1)
        deltas = torch.cat([(x[:, 1:-1] - x[:, :-2]).norm(dim=-1), (x[:, -2] - x[:, -3]).norm(dim=-1)[:, None]], dim=1)
        idx, w, _ = self.field.lookup(x.reshape(-1, 3))
        # densities of the interior samples only: the last one is opaque whatever its density
        inner_idx = idx.view(n, s + 1, -1)[:, :-1].reshape(n * s, -1)
        inner_w = w.view(n, s + 1, -1)[:, :-1].reshape(n * s, -1)
        sigma = self.field.density_at(inner_idx, inner_w, torch.ones(n * s, dtype=torch.bool, device=d.device))
        weights = volume_weights(sigma.view(n, s), deltas)
        weights = torch.cat([weights, (1 - weights.sum(dim=1, keepdim=True)).clamp_min(0.0)], dim=1)
        rgb = self.field.rgb_at(idx, w, None).view(n, s + 1, 3)
        reflection = None
        if self.floor is not None:
            hit_xy = o[:, :2] + torch.where(on_floor, t_floor, torch.zeros_like(t_floor))[:, None] * d[:, :2]
            texture, reflection = self.floor.floor_logits(d, hit_xy)
            last = torch.where(on_floor[:, None], torch.sigmoid(texture), rgb[:, -1])
            rgb = torch.cat([rgb[:, :-1], last[:, None]], dim=1)
        out = (weights[..., None] * rgb).sum(dim=1)
        if reflection is not None:
            # the floor's reflection on whatever paints it: the texture or the voxels in front of it
            out = torch.where(on_floor[:, None], _with_logit_added(out, reflection), out)
        return out.reshape(*lead, 3)


def background_field(cfg: dict) -> Optional[nn.Module]:
    """A model's field outside its box from ``cfg["background_model"]`` (:data:`BACKGROUND_MODELS`;
    ``None`` for ``"none"``), sized by the :data:`BACKGROUND_DEFAULTS` keys ``cfg`` sets.

    ``"ground"``, ``"contracted"`` and ``"room"`` need ``cfg["aabb"]``, the scene box.

    Example:
        >>> type(background_field({"background_model": "directional", "background_resolution": [4, 8]})).__name__
        'DirectionalBackground'
        >>> background_field({}) is None
        True
    """
    cfg = dict(BACKGROUND_DEFAULTS, **cfg)
    kind = cfg["background_model"]
    if kind == "none":
        return None
    if kind == "directional":
        return DirectionalBackground(cfg["background_resolution"])
    if kind == "ground":
        return GroundBackground(cfg["aabb"], cfg["ground_resolution"], cfg["background_resolution"],
                                reflection_resolution=cfg["reflection_resolution"],
                                gloss_resolution=cfg["gloss_resolution"],
                                reflection_lr_scale=cfg["reflection_lr_scale"])
    if kind in ("contracted", "room"):
        room = kind == "room"
        return ContractedBackground(cfg["aabb"], cfg["outer_resolution"], cfg["outer_samples"],
                                    floor_resolution=cfg["ground_resolution"] if room else None,
                                    contraction=cfg["outer_contraction"],
                                    reflection_resolution=cfg["reflection_resolution"] if room else 0,
                                    gloss_resolution=cfg["gloss_resolution"],
                                    reflection_lr_scale=cfg["reflection_lr_scale"])
    raise ValueError(f"background_model must be one of {list(BACKGROUND_MODELS)}, got {kind!r}")
