"""A structure-from-motion reconstruction (:mod:`toolkit.calibration.sfm`) mapped into the tag's
frame, and its poses checked against the tag's.

- :func:`align_similarity`: the similarity ``dst ~ s R src + t`` (Umeyama), robust to outliers
  (least median of squares over minimal sets, then a refit on the inliers);
- :func:`triangulate_corners`: the tag's four corners triangulated from their detections in every
  photo the reconstruction posed;
- :func:`align_to_tag`: the similarity from the triangulated corners to the tag's known corners
  (plane, scale and origin), or from the SfM camera centres to the tag-posed ones;
- :func:`apply_similarity`, :func:`pose_disagreement`, :func:`disagreement_summary`.

Example:
    >>> rng = np.random.default_rng(0)
    >>> src = rng.normal(size=(20, 3)); dst = 2.0 * src + 1.0; dst[3] += 5.0
    >>> fit = align_similarity(src, dst)
    >>> round(fit.scale, 6), bool(fit.inliers[3]), int(fit.inliers.sum())
    (2.0, False, 19)
"""

from __future__ import annotations

import itertools
from dataclasses import dataclass

import cv2
import numpy as np

from .board import tag_object_points
from .poses import rotation_error_deg

__all__ = ["Similarity", "align_similarity", "apply_similarity", "triangulate_corners", "align_to_tag",
           "pose_disagreement", "disagreement_summary", "DISAGREEMENT_BOUND"]

#: A frame whose tag and SfM poses differ by more than this (degrees, metres) is flagged in the
#: capture report (benchmarks/results/sfm_capture.md: chosen from capture_mouse's spread).
DISAGREEMENT_BOUND = {"rotation_deg": 4.0, "position_m": 0.02}


@dataclass(frozen=True)
class Similarity:
    """``x -> scale * R @ x + t``; ``inliers`` the mask of the points the fit kept, ``rms`` their residual."""

    scale: float
    R: np.ndarray
    t: np.ndarray
    inliers: np.ndarray
    rms: float

    def __call__(self, x) -> np.ndarray:
        """The points ``x`` ``(..., 3)`` mapped."""
        return self.scale * np.asarray(x, dtype=np.float64) @ self.R.T + self.t


def _umeyama(src: np.ndarray, dst: np.ndarray) -> tuple:
    """The least-squares similarity of two ``(N, 3)`` point sets: ``(scale, R, t)``."""
    mu_s, mu_d = src.mean(0), dst.mean(0)
    a, b = src - mu_s, dst - mu_d
    var = (a ** 2).sum() / len(src)
    U, S, Vt = np.linalg.svd(b.T @ a / len(src))
    D = np.eye(3)
    if np.linalg.det(U) * np.linalg.det(Vt) < 0:
        D[2, 2] = -1.0
    R = U @ D @ Vt
    scale = float(np.trace(np.diag(S) @ D) / var) if var > 0 else 1.0
    return scale, R, mu_d - scale * R @ mu_s


def _residuals(fit: tuple, src, dst) -> np.ndarray:
    s, R, t = fit
    return np.linalg.norm(s * src @ R.T + t - dst, axis=1)


def _minimal_sets(n: int, trials: int, rng) -> list:
    """Triples of indices: all of them when there are few, else ``trials`` random ones."""
    if n * (n - 1) * (n - 2) / 6 <= trials:
        return [list(c) for c in itertools.combinations(range(n), 3)]
    return [rng.choice(n, 3, replace=False) for _ in range(trials)]


def align_similarity(src, dst, robust: bool = True, trials: int = 500, seed: int = 0) -> Similarity:
    """The similarity ``dst ~ scale * R @ src + t`` of two ``(N, 3)`` point sets (Umeyama).

    With ``robust`` (and at least 5 points), the fit of the triple whose fit has the least median
    residual (least median of squares) decides the inliers: residual within 2.5 x the robust
    standard deviation (1.4826 x the median), and the similarity is refitted on them.

    Example:
        >>> src = np.eye(3); fit = align_similarity(src, 3 * src, robust=False)
        >>> round(fit.scale, 6), fit.inliers.tolist()
        (3.0, [True, True, True])
    """
    src, dst = np.asarray(src, dtype=np.float64), np.asarray(dst, dtype=np.float64)
    if src.shape != dst.shape or src.ndim != 2 or src.shape[1] != 3 or len(src) < 3:
        raise ValueError(f"src and dst must be (N, 3) arrays of the same shape, N >= 3, got "
                         f"{src.shape} and {dst.shape}")
    inliers = np.ones(len(src), dtype=bool)
    if robust and len(src) >= 5:
        rng = np.random.default_rng(seed)
        best, best_med = None, np.inf
        for idx in _minimal_sets(len(src), trials, rng):
            fit = _umeyama(src[idx], dst[idx])
            med = float(np.median(_residuals(fit, src, dst)))
            if med < best_med:
                best, best_med = fit, med
        inliers = _residuals(best, src, dst) <= max(2.5 * 1.4826 * best_med, 1e-12)
        if inliers.sum() < 3:
            inliers[:] = True
    s, R, t = _umeyama(src[inliers], dst[inliers])
    rms = float(np.sqrt(np.mean(_residuals((s, R, t), src[inliers], dst[inliers]) ** 2)))
    return Similarity(scale=s, R=R, t=t, inliers=inliers, rms=rms)


def apply_similarity(sim: Similarity, c2ws) -> np.ndarray:
    """Camera-to-worlds ``(..., 4, 4)`` moved by the similarity (rotation turned, centre mapped).

    Example:
        >>> sim = Similarity(2.0, np.eye(3), np.array([1.0, 0, 0]), np.ones(3, bool), 0.0)
        >>> apply_similarity(sim, np.eye(4))[:3, 3].tolist()
        [1.0, 0.0, 0.0]
    """
    c2ws = np.asarray(c2ws, dtype=np.float64)
    out = c2ws.copy()
    out[..., :3, :3] = sim.R @ c2ws[..., :3, :3]
    out[..., :3, 3] = sim(c2ws[..., :3, 3])
    return out


def _triangulate(rays_o: np.ndarray, rays_d: np.ndarray) -> np.ndarray:
    """The point nearest (least squares) to rays of unit directions."""
    P = np.eye(3)[None] - rays_d[:, :, None] * rays_d[:, None, :]
    return np.linalg.solve(P.sum(0), (P @ rays_o[:, :, None]).sum(0)[:, 0])


def _corner_rays(corners_by_name: dict, recon) -> tuple:
    """Per corner (4), the rays ``(origins, directions)`` through its detections in world space."""
    origins, dirs = [[] for _ in range(4)], [[] for _ in range(4)]
    K_cv = recon.K.copy()
    K_cv[:2, 2] -= 0.5  # OpenCV's pixel centres are at integers
    for name, corners in corners_by_name.items():
        if name not in recon.registered:
            continue
        c2w = recon.c2w_of(name)
        uv = np.asarray(corners, dtype=np.float64).reshape(-1, 1, 2) - 0.5
        xy = cv2.undistortPoints(uv, K_cv, recon.dist).reshape(-1, 2)
        d = np.concatenate([xy, np.ones((len(xy), 1))], 1) @ c2w[:3, :3].T
        for k in range(4):
            origins[k].append(c2w[:3, 3])
            dirs[k].append(d[k] / np.linalg.norm(d[k]))
    return [np.array(o) for o in origins], [np.array(d) for d in dirs]


def triangulate_corners(corners_by_name: dict, recon) -> tuple:
    """The tag's four corners ``(4, 3)`` in the reconstruction's frame, from their pixel detections
    ``{photo name: (4, 2) corners}`` (toolkit convention, at the photos' full size) in the photos
    ``recon`` registered, and how many photos saw them.

    Example:
        >>> from types import SimpleNamespace
        >>> from toolkit.calibration.synthetic import project_points
        >>> K = np.array([[100.0, 0, 50], [0, 100, 50], [0, 0, 1]]); X = tag_object_points(1.0)
        >>> c2ws = [np.eye(4), np.eye(4)]; c2ws[0][:3, 3] = [0.2, 0, -5]; c2ws[1][:3, 3] = [-0.5, 0.1, -4]
        >>> recon = SimpleNamespace(K=K, dist=np.zeros(5), registered=["a", "b"],
        ...                         c2w_of=lambda n: c2ws["ab".index(n)])
        >>> seen = {n: project_points(X, K, np.zeros(5), c) for n, c in zip("ab", c2ws)}
        >>> pts, n = triangulate_corners(seen, recon)
        >>> bool(np.allclose(pts, X, atol=1e-6)), n
        (True, 2)
    """
    origins, dirs = _corner_rays(corners_by_name, recon)
    n = len(origins[0])
    if n < 2:
        raise ValueError(f"the tag must be seen in at least 2 registered photos to be triangulated, got {n}")
    return np.stack([_triangulate(origins[k], dirs[k]) for k in range(4)]), n


def align_to_tag(recon, tag_c2ws: dict, corners_by_name: dict, tag_size: float, method: str = "corners") -> tuple:
    """The similarity from ``recon``'s frame to the tag's: ``(Similarity, method used)``.

    ``method="corners"``: the tag's corners triangulated in the reconstruction
    (:func:`triangulate_corners`) onto their known positions (plane, scale and origin of the tag);
    ``"centres"``: the SfM camera centres onto the tag-posed ones ``tag_c2ws`` ``{name: (4, 4)}``
    (robust fit). Corners fall back to centres when fewer than 2 registered photos see the tag.

    Example:
        >>> from types import SimpleNamespace
        >>> c2ws = np.tile(np.eye(4), (5, 1, 1)); c2ws[:, :3, 3] = np.random.default_rng(1).normal(size=(5, 3))
        >>> recon = SimpleNamespace(registered=list("abcde"), c2ws=c2ws)
        >>> tag = {n: c.copy() for n, c in zip("abcde", c2ws)}
        >>> for c in tag.values(): c[:3, 3] *= 2
        >>> sim, used = align_to_tag(recon, tag, {}, 0.1, method="centres")
        >>> round(sim.scale, 6), used
        (2.0, 'centres')
    """
    if method not in ("corners", "centres"):
        raise ValueError(f"method must be 'corners' or 'centres', got {method!r}")
    seen = {n: c for n, c in corners_by_name.items() if n in recon.registered}
    if method == "corners" and len(seen) >= 2:
        pts, _ = triangulate_corners(seen, recon)
        return align_similarity(pts, tag_object_points(float(tag_size)), robust=False), "corners"
    both = [n for n in recon.registered if n in tag_c2ws]
    if len(both) < 3:
        raise ValueError(f"at least 3 photos posed by both the tag and SfM are needed to align them, got {len(both)}")
    src = np.stack([recon.c2ws[recon.registered.index(n)][:3, 3] for n in both])
    dst = np.stack([np.asarray(tag_c2ws[n])[:3, 3] for n in both])
    return align_similarity(src, dst), "centres"


def pose_disagreement(tag_c2ws, sfm_c2ws) -> tuple:
    """Per frame, the rotation (degrees) and camera-position (world units) difference of two
    ``(N, 4, 4)`` camera-to-world sets: ``(rotation_deg, position)``.

    Example:
        >>> a = np.eye(4)[None]; b = a.copy(); b[0, :3, 3] = [0, 0.003, 0.004]
        >>> rot, pos = pose_disagreement(a, b); float(rot[0]), round(float(pos[0]), 6)
        (0.0, 0.005)
    """
    a, b = np.asarray(tag_c2ws, dtype=np.float64), np.asarray(sfm_c2ws, dtype=np.float64)
    rot = np.asarray(rotation_error_deg(a, b), dtype=np.float64).reshape(len(a))
    return rot, np.linalg.norm(a[:, :3, 3] - b[:, :3, 3], axis=1)


def disagreement_summary(rotation_deg, position, bound: dict = DISAGREEMENT_BOUND) -> dict:
    """Median, p90 and max of the disagreements, and the indices of the frames beyond ``bound``.

    Example:
        >>> disagreement_summary([1.0, 2.0, 9.0], [0.001, 0.002, 0.003])["flagged"]
        [2]
    """
    rot, pos = np.asarray(rotation_deg, dtype=np.float64), np.asarray(position, dtype=np.float64)
    if rot.size == 0:
        return {"n": 0, "flagged": [], "bound": dict(bound)}
    flagged = np.flatnonzero((rot > bound["rotation_deg"]) | (pos > bound["position_m"]))
    return {"n": int(rot.size),
            "rotation_deg": {k: round(float(f(rot)), 3) for k, f in
                             (("median", np.median), ("p90", lambda x: np.percentile(x, 90)), ("max", np.max))},
            "position_m": {k: round(float(f(pos)), 5) for k, f in
                           (("median", np.median), ("p90", lambda x: np.percentile(x, 90)), ("max", np.max))},
            "flagged": [int(i) for i in flagged], "bound": dict(bound)}
