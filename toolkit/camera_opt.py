"""Differentiable cameras: a per-frame pose correction trained with the field, and pose alignment.

:class:`CameraCorrection` holds one se(3) tangent vector per training frame (zero at the start)
and, optionally, one shared focal scale. A frame's corrected pose is

    ``c2w' = c2w · P exp(δ) P⁻¹``

(kornia's :class:`~kornia.geometry.liegroup.Se3` exponential; ``P`` the translation to the frame's
pivot ``(0, 0, d)`` on its optical axis). The correction multiplies on the **right**, so it is
expressed in the camera's own frame: its translation moves the camera along the camera's axes and
its rotation turns the camera about the pivot. With the left product ``exp(δ) · c2w`` a rotation
turns the camera about the *world* origin, and what a tangent means depends on where the camera
is; on the right every frame's tangent means the same thing (nerfstudio's camera optimiser makes
the same choice). With the pivot at the scene centre's depth (``pivot_depths``, which the trainer
sets by default), a rotation orbits the camera about the object and barely moves its image while
a translation shifts it: each coordinate has its own effect, where about the camera's own centre
(depth 0) a small turn and a sideways shift move the image alike and the loss tells them apart by
parallax alone. The translation part is measured in units of ``translation_scale`` (the trainer
passes the cameras' mean distance to the scene centre), so one learning rate fits Lego's units
and a capture in metres.

:func:`align_umeyama` solves the similarity ``dst ≈ s R src + t`` (Umeyama 1991);
:func:`align_cameras` moves cameras by it. A model trained with refinement lives in its refined
frame (the joint problem fixes poses only up to such a motion), so fair evaluation moves the given
test cameras into that frame first: :func:`refined_frame_alignment` solves it from the given and
refined training cameras.

Rays for training are rebuilt from each ray's frame index and pixel (``rays.camera_indices``,
``rays.pixels``, as :class:`toolkit.data.PixelRaySampler` records them) through the corrected pose,
with :func:`toolkit.rays.pixel_to_ray`: the gradient of the rendered colour reaches ``δ`` through
the samples' positions and directions.
"""

from __future__ import annotations

import math
from typing import Optional, Sequence

import torch
from kornia.geometry.liegroup import Se3, So3
from torch import nn

from ._checks import check_last_dims, check_positive_int, check_tensor
from .cameras import Cameras
from .rays import RayBundle, pixel_to_ray
from .settings import POSE_DEFAULTS, POSE_SETTINGS  # the camera optimiser's settings, declared with the others

__all__ = [
    "CameraCorrection",
    "POSE_DEFAULTS",
    "PIVOTS",
    "align_umeyama",
    "align_cameras",
    "refined_frame_alignment",
    "rotation_angle_deg",
    "pose_errors",
    "perturb_poses",
]

#: Where a frame's correction turns the camera: ``"scene"``, about the point of its optical axis
#: nearest the scene centre; ``"camera"``, about its own centre.
PIVOTS = POSE_SETTINGS["pivot"].choices


class CameraCorrection(nn.Module):
    """A learned correction of ``num_frames`` camera poses (and optionally their shared focal length).

    Args:
        num_frames: how many training frames.
        refine_focal: also learn one focal scale ``exp(φ)`` shared by every frame (``fx, fy``
            multiplied by it; the principal point stays).
        translation_scale: world units of one unit of the tangent's translation part.
        pivot_depths: ``num_frames`` depths along each frame's optical axis of the point its
            rotation turns it about (default 0: its own centre).

    Attributes:
        tangent: ``(num_frames, 6)`` parameter ``[υ, ω]`` (kornia's order: translation part first,
            rotation vector last, in radians), zero at the start.
        log_focal: ``()`` parameter ``φ`` (only with ``refine_focal``).

    Example:
        >>> from toolkit.cameras import orbit_poses
        >>> corr = CameraCorrection(3)
        >>> c2w = orbit_poses(3, 4.0)
        >>> torch.allclose(corr.corrected(c2w, torch.tensor([0, 2])), c2w[[0, 2]], atol=1e-6)   # zero at the start
        True
        >>> with torch.no_grad():
        ...     corr.tangent[1, 3:] = torch.tensor([0.0, 0.0, 0.1])   # turn camera 1 by 0.1 rad about its axis
        >>> round(float(rotation_angle_deg(corr.corrected(c2w)[1, :3, :3].detach(), c2w[1, :3, :3])), 4)
        5.7296
        >>> corr.rotation_deg().tolist()[1], corr.corrected(c2w)[1, :3, 3].tolist() == c2w[1, :3, 3].tolist()
        (5.729578018188477, True)
    """

    def __init__(self, num_frames: int, refine_focal: bool = False, translation_scale: float = 1.0,
                 pivot_depths: Optional[Sequence[float]] = None):
        super().__init__()
        check_positive_int("num_frames", num_frames)
        if not (isinstance(translation_scale, (int, float)) and translation_scale > 0 and math.isfinite(translation_scale)):
            raise ValueError(f"translation_scale must be a positive finite number, got {translation_scale!r}")
        self.num_frames = int(num_frames)
        self.refine_focal = bool(refine_focal)
        self.translation_scale = float(translation_scale)
        pivots = torch.zeros(num_frames) if pivot_depths is None else torch.as_tensor(pivot_depths, dtype=torch.float32).reshape(-1)
        if pivots.shape != (self.num_frames,) or not bool(torch.isfinite(pivots).all()):
            raise ValueError(f"pivot_depths must be {self.num_frames} finite numbers, got {pivot_depths!r}")
        self.register_buffer("pivot_depths", pivots, persistent=False)
        self.tangent = nn.Parameter(torch.zeros(num_frames, 6))
        if self.refine_focal:
            self.log_focal = nn.Parameter(torch.zeros(()))

    def settings(self) -> dict:
        """What rebuilds this module (stored in checkpoints beside its state)."""
        return {"num_frames": self.num_frames, "refine_focal": self.refine_focal,
                "translation_scale": self.translation_scale, "pivot_depths": self.pivot_depths.tolist()}

    def deltas(self, indices: Optional[torch.Tensor] = None) -> torch.Tensor:
        """``(M, 4, 4)`` correction matrices ``P exp(δ) P⁻¹`` of frames ``indices`` (default all).

        ``P`` moves to the frame's pivot ``(0, 0, pivot_depth)`` on its optical axis (the identity
        for a pivot depth 0), so the rotation turns the camera about that point.
        """
        if indices is None:
            v, depth = self.tangent, self.pivot_depths
        else:
            indices = indices.long().reshape(-1)
            v, depth = self.tangent[indices], self.pivot_depths[indices]
        scale = torch.tensor([self.translation_scale] * 3 + [1.0] * 3, dtype=v.dtype, device=v.device)
        m = Se3.exp(v * scale).matrix()
        # P M P^-1 = [R, t + p - R p] with p = (0, 0, depth): the third column of R times depth
        pivot = depth.to(v.dtype)[:, None] * (torch.eye(3, dtype=v.dtype, device=v.device)[:, 2] - m[:, :3, 2])
        return torch.cat([torch.cat([m[:, :3, :3], m[:, :3, 3:] + pivot[..., None]], dim=-1), m[:, 3:]], dim=1)

    def corrected(self, c2w: torch.Tensor, indices: Optional[torch.Tensor] = None) -> torch.Tensor:
        """Corrected poses ``c2w[indices] · P exp(δ[indices]) P⁻¹`` (see :meth:`deltas`).

        Args:
            c2w: ``(num_frames, 4, 4)`` the given poses of every frame.
            indices: ``(M,)`` long frame indices (default: every frame, in order).

        Returns:
            ``(M, 4, 4)``, differentiable in the tangent (and in ``c2w``).
        """
        check_last_dims("c2w", c2w, (4, 4))
        if c2w.ndim != 3 or c2w.shape[0] != self.num_frames:
            raise ValueError(f"c2w must hold the {self.num_frames} frames' poses, shape ({self.num_frames}, 4, 4); got {tuple(c2w.shape)}")
        if indices is None:
            base = c2w
        else:
            indices = check_tensor("indices", indices).long().reshape(-1)
            base = c2w[indices]
        return base @ self.deltas(indices).to(c2w.dtype)

    def focal_scale(self) -> torch.Tensor:
        """The shared focal multiplier ``exp(φ)`` (1 without ``refine_focal``)."""
        if not self.refine_focal:
            return self.tangent.new_ones(())
        return self.log_focal.exp()

    def corrected_K(self, K: torch.Tensor) -> torch.Tensor:
        """Intrinsics ``(..., 3, 3)`` with ``fx, fy`` times :meth:`focal_scale` (differentiable)."""
        check_last_dims("K", K, (3, 3))
        if not self.refine_focal:
            return K
        s = self.focal_scale().to(K.dtype)
        # K diag(s, s, 1): the first two columns (fx, skew, fy) scale, the principal point stays
        return torch.cat([K[..., :, :2] * s, K[..., :, 2:]], dim=-1)

    def corrected_cameras(self, cameras: Cameras) -> Cameras:
        """The cameras with every frame's pose (and the focal) corrected (detached, for rendering)."""
        with torch.no_grad():
            return Cameras(self.corrected_K(cameras.K).detach().clone(), self.corrected(cameras.c2w).detach().clone(),
                           cameras.height, cameras.width)

    def correct_rays(self, rays: RayBundle, cameras: Cameras) -> RayBundle:
        """Rebuild a bundle's rays through the corrected cameras, differentiably.

        Each ray needs its frame (``rays.camera_indices``) and pixel (``rays.pixels``), which
        :class:`~toolkit.data.PixelRaySampler` records; ``near``/``far`` are kept.

        Example:
            >>> from toolkit.cameras import orbit_poses
            >>> from toolkit.rays import rays_from_pixels
            >>> cams = Cameras.from_focal(20.0, orbit_poses(4, 4.0), 16, 16)
            >>> rays = rays_from_pixels(cams, torch.tensor([0, 3]), torch.tensor([[8.0, 8.0], [2.5, 3.5]]), 2.0, 6.0)
            >>> corr = CameraCorrection(4)
            >>> out = corr.correct_rays(rays, cams)
            >>> torch.allclose(out.directions, rays.directions, atol=1e-6), out.origins.requires_grad
            (True, True)
        """
        if rays.camera_indices is None or rays.pixels is None:
            raise ValueError("correct_rays needs rays with camera_indices and pixels (as PixelRaySampler draws them)")
        if len(cameras) != self.num_frames:
            raise ValueError(f"got {len(cameras)} cameras for a correction of {self.num_frames} frames")
        lead = rays.shape
        idx = rays.camera_indices.reshape(-1).long()
        uv = rays.pixels.reshape(-1, 2)
        frames = torch.unique(idx)  # exp of the frames in the batch only (few hundred at most)
        c2w = self.corrected(cameras.c2w, frames)
        pos = torch.full((self.num_frames,), -1, dtype=torch.long, device=idx.device)
        pos[frames] = torch.arange(len(frames), device=idx.device)
        K = self.corrected_K(cameras.K[idx])
        o, d = pixel_to_ray(K, c2w[pos[idx]].to(uv.dtype), uv.to(c2w.dtype))
        o, d = o.to(rays.origins.dtype), d.to(rays.directions.dtype)
        out = object.__new__(RayBundle)  # the same bundle with new origins/directions (it was checked)
        for name, v in (("origins", o.reshape(*lead, 3)), ("directions", d.reshape(*lead, 3)), ("near", rays.near),
                        ("far", rays.far), ("camera_indices", rays.camera_indices), ("pixels", rays.pixels)):
            object.__setattr__(out, name, v)
        return out

    def forward(self, rays: RayBundle, cameras: Cameras) -> RayBundle:
        """Same as :meth:`correct_rays` (so ``torch.func.functional_call`` can swap the parameters)."""
        return self.correct_rays(rays, cameras)

    @torch.no_grad()
    def remove_common_motion_(self) -> None:
        """Subtract the frames' mean tangent from each frame's (in place): no motion shared by every frame in its own frame.

        A motion that every camera makes alike in its own frame (all tilt down, all step back)
        changes the images almost as a move of the whole scene would, so the photometric loss
        barely sees it: left free, the corrections drift along it, and the given test cameras, which
        did not make that motion, no longer match the field. Per-frame errors (a tag's pose) have no
        such common part; the trainer calls this after each step with the pose setting ``zero_mean``
        (off by default: it keeps a small symmetric scene's clean poses, and slows Lego's
        convergence; docs/pose_refinement.md).
        """
        self.tangent.sub_(self.tangent.mean(dim=0, keepdim=True))

    def regularizer(self) -> torch.Tensor:
        """``mean |δ|²`` over frames (rotation in rad², translation in translation-scale units²)."""
        return self.tangent.pow(2).sum(-1).mean()

    def rotation_deg(self) -> torch.Tensor:
        """``(num_frames,)`` each frame's correction angle, degrees."""
        return torch.rad2deg(self.tangent.detach()[:, 3:].norm(dim=-1))

    def translation(self) -> torch.Tensor:
        """``(num_frames,)`` how far each frame's correction moves its camera centre (world units)."""
        return self.deltas().detach()[:, :3, 3].norm(dim=-1)


def rotation_angle_deg(Ra: torch.Tensor, Rb: torch.Tensor) -> torch.Tensor:
    """Angle ``(...)`` in degrees of the relative rotation ``Ra^T Rb`` of ``(..., 3, 3)`` rotations.

    Example:
        >>> Rz = So3.exp(torch.tensor([[0.0, 0.0, math.radians(30)]])).matrix()
        >>> round(float(rotation_angle_deg(torch.eye(3)[None], Rz)[0]), 4)
        30.0
    """
    check_last_dims("Ra", Ra, (3, 3))
    check_last_dims("Rb", Rb, (3, 3))
    rel = Ra.transpose(-1, -2).double() @ Rb.double()
    # the angle from the rotation vector (accurate near 0, where acos of the trace is not)
    lead = rel.shape[:-2]
    omega = So3.from_matrix(rel.reshape(-1, 3, 3)).log()
    return torch.rad2deg(omega.norm(dim=-1)).reshape(lead).to(Ra.dtype if Ra.is_floating_point() else torch.float32)


def align_umeyama(src: torch.Tensor, dst: torch.Tensor, with_scale: bool = True):
    """The similarity ``dst ≈ s R src + t`` that best fits point pairs in least squares (Umeyama 1991).

    Args:
        src, dst: ``(N, 3)`` corresponding points (``N >= 3``, not all on a line).
        with_scale: solve ``s`` (else ``s = 1``: a rigid fit).

    Returns:
        ``(s, R, t)``: a float, a ``(3, 3)`` rotation (``det R = +1``) and ``(3,)``, in ``src``'s dtype.

    Example:
        >>> R0 = So3.exp(torch.tensor([[0.3, -0.2, 0.5]], dtype=torch.float64)).matrix()[0]
        >>> src = torch.randn(10, 3, dtype=torch.float64, generator=torch.Generator().manual_seed(0))
        >>> dst = 2.5 * src @ R0.T + torch.tensor([1.0, -2.0, 0.5], dtype=torch.float64)
        >>> s, R, t = align_umeyama(src, dst)
        >>> round(s, 9), torch.allclose(R, R0), [round(v, 9) for v in t.tolist()]
        (2.5, True, [1.0, -2.0, 0.5])
    """
    check_last_dims("src", src, (3,))
    check_last_dims("dst", dst, (3,))
    if src.ndim != 2 or src.shape != dst.shape:
        raise ValueError(f"src and dst must both have shape (N, 3), got {tuple(src.shape)} and {tuple(dst.shape)}")
    if src.shape[0] < 3:
        raise ValueError(f"need at least 3 point pairs, got {src.shape[0]}")
    x, y = src.double(), dst.double()
    mx, my = x.mean(0), y.mean(0)
    xc, yc = x - mx, y - my
    var = float(xc.pow(2).sum(-1).mean())
    cov = yc.T @ xc / x.shape[0]
    U, D, Vh = torch.linalg.svd(cov)
    if var <= 1e-18 or float(D[1]) <= 1e-12 * max(float(D[0]), 1e-300):
        raise ValueError("the points are degenerate (all equal or on a line): no unique alignment")
    S = torch.ones(3, dtype=torch.float64)
    if float(torch.det(U) * torch.det(Vh)) < 0:
        S[2] = -1.0
    R = U @ torch.diag(S) @ Vh
    s = float((D * S).sum() / var) if with_scale else 1.0
    t = my - s * R @ mx
    return s, R.to(src.dtype), t.to(src.dtype)


def align_cameras(c2w: torch.Tensor, s: float, R: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
    """Move camera poses ``(..., 4, 4)`` by the similarity ``x -> s R x + t``.

    The centre goes to ``s R c + t`` and the orientation to ``R R_c`` (the poses stay rigid; a
    renderer scales ``near``/``far`` by ``s``).

    Example:
        >>> c2w = torch.eye(4)[None]; c2w[0, :3, 3] = torch.tensor([1.0, 0, 0])
        >>> align_cameras(c2w, 2.0, torch.eye(3), torch.tensor([0.0, 1, 0]))[0, :3, 3].tolist()
        [2.0, 1.0, 0.0]
    """
    check_last_dims("c2w", c2w, (4, 4))
    out = c2w.clone()
    R = R.to(c2w.dtype)
    out[..., :3, :3] = R @ c2w[..., :3, :3]
    out[..., :3, 3] = s * (c2w[..., :3, 3] @ R.T) + t.to(c2w.dtype)
    return out


def refined_frame_alignment(given_c2w: torch.Tensor, refined_c2w: torch.Tensor):
    """The similarity ``(s, R, t)`` from the given cameras' frame to the refined model's frame.

    Fitted on the camera centres (Umeyama); apply it to given test poses with :func:`align_cameras`.

    Example:
        >>> from toolkit.cameras import orbit_poses
        >>> given = orbit_poses(8, 4.0)
        >>> moved = align_cameras(given, 1.0, torch.eye(3), torch.tensor([0.1, 0.0, 0.0]))
        >>> s, R, t = refined_frame_alignment(given, moved)
        >>> round(s, 5), [round(v, 5) for v in t.tolist()]
        (1.0, [0.1, 0.0, 0.0])
    """
    return align_umeyama(given_c2w[:, :3, 3].double(), refined_c2w[:, :3, 3].double())


def pose_errors(estimated: torch.Tensor, reference: torch.Tensor, align: bool = True) -> dict:
    """Rotation (degrees) and centre errors of estimated poses against reference poses ``(N, 4, 4)``.

    With ``align`` the estimates are first moved by the similarity that fits their centres to the
    reference's (the joint problem fixes the frame only up to one), as BARF reports.

    Returns:
        ``{"rotation_deg": (N,), "translation": (N,)}`` (translation in the reference's units), in
        the inputs' floating dtype (float64 for other inputs).

    Example:
        >>> from toolkit.cameras import orbit_poses
        >>> ref = orbit_poses(6, 4.0)
        >>> err = pose_errors(perturb_poses(ref, 2.0, 0.0, seed=0), ref, align=False)
        >>> [round(v, 4) for v in err["rotation_deg"].tolist()], err["rotation_deg"].dtype
        ([2.0, 2.0, 2.0, 2.0, 2.0, 2.0], torch.float32)
    """
    dtype = torch.promote_types(estimated.dtype, reference.dtype)
    dtype = dtype if dtype.is_floating_point else torch.float64
    # aligned and compared in float64: the Umeyama fit and small angles need it; returned in the inputs' dtype
    est, ref = estimated.double(), reference.double()
    if align:
        est = align_cameras(est, *align_umeyama(est[:, :3, 3], ref[:, :3, 3]))
    return {"rotation_deg": rotation_angle_deg(est[:, :3, :3], ref[:, :3, :3]).to(dtype),
            "translation": (est[:, :3, 3] - ref[:, :3, 3]).norm(dim=-1).to(dtype)}


def perturb_poses(c2w: torch.Tensor, rotation_deg: float, translation_fraction: float, seed: int = 0,
                  center: Optional[torch.Tensor] = None) -> torch.Tensor:
    """Poses with a seeded error: each camera turned by ``rotation_deg`` about a random axis through its
    centre, and its centre moved by ``translation_fraction`` of its distance to ``center`` (default:
    the origin) in a random direction.

    Example:
        >>> from toolkit.cameras import orbit_poses
        >>> c2w = orbit_poses(4, 4.0)
        >>> moved = perturb_poses(c2w, 3.0, 0.03, seed=1)
        >>> [round(v, 4) for v in (moved[:, :3, 3] - c2w[:, :3, 3]).norm(dim=-1).tolist()]
        [0.12, 0.12, 0.12, 0.12]
    """
    check_last_dims("c2w", c2w, (4, 4))
    g = torch.Generator().manual_seed(int(seed))
    n = c2w.shape[0]
    axis = torch.nn.functional.normalize(torch.randn(n, 3, generator=g, dtype=torch.float64), dim=-1)
    direction = torch.nn.functional.normalize(torch.randn(n, 3, generator=g, dtype=torch.float64), dim=-1)
    out = c2w.double().clone()
    Rd = So3.exp(axis * math.radians(rotation_deg)).matrix()
    out[:, :3, :3] = out[:, :3, :3] @ Rd
    centre = torch.zeros(3, dtype=torch.float64) if center is None else torch.as_tensor(center, dtype=torch.float64)
    dist = (out[:, :3, 3] - centre).norm(dim=-1, keepdim=True)
    out[:, :3, 3] = out[:, :3, 3] + translation_fraction * dist * direction
    return out.to(c2w.dtype)
