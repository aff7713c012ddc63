"""The poses phase of a capture from structure-from-motion (``toolkit capture --poses sfm``): every
photo reconstructed by pycolmap (:func:`~toolkit.calibration.sfm.reconstruct`), the reconstruction
aligned to the tag's frame where the tag is seen (:func:`~toolkit.calibration.sfm_align.align_to_tag`),
and the tag's poses checked against it (:func:`sfm_check`). The later phases (images undistorted
with the SfM camera, splits, box, report) are :func:`~toolkit.calibration.capture.capture_dataset`'s.

Frames without a usable tag keep their (aligned) SfM pose. The validation photos are chosen among
the tag-posed frames as a tag capture chooses them, so a tag and an SfM capture of the same photos
validate on the same photos.

Example:
    >>> same_val_split(["a", "b", "c", "d"], ["a", "c", "d"], 0.34)
    ([0, 1, 3], [2])
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np

from .capture_poses import DEFAULT_FLOOR_PX, DetectedPhotos, Frame, PosedFrames, detect_photos, pose_frames
from .capture_scene import box_near_far, split_indices
from .capture_settings import PhotoCamera, PoseSettings, TagSettings
from .poses import TagPose
from .sfm import SfmReconstruction, reconstruct
from .sfm_align import DISAGREEMENT_BOUND, align_to_tag, apply_similarity, disagreement_summary, pose_disagreement
from .sfm_frame import TAGLESS_UNIT, points_box, tagless_frame

__all__ = ["SfmPoses", "sfm_poses", "sfm_check", "same_val_split", "clip_box_to_points", "TAGLESS_WORLD"]

#: The report's ``conventions.world`` of a tagless capture.
TAGLESS_WORLD = ("tagless: z up along the floor's normal (the cameras' mean up without a floor plane), origin on "
                 "the floor below the point nearest all optical axes, x towards the first camera; "
                 f"unit: {TAGLESS_UNIT}")


@dataclass(frozen=True)
class SfmPoses:
    """The SfM phase's result: ``detected`` (the tag detections), ``tag_posed`` (the tag's
    :class:`~toolkit.calibration.capture_poses.PosedFrames`, None when no photo has a usable tag),
    ``posed`` (every registered photo, its pose the aligned SfM one), ``recon`` (the reconstruction),
    ``similarity`` (reconstruction -> tag frame) with the ``method`` used (``"tagless"``: no tag, the
    frame from the reconstruction alone, :func:`~toolkit.calibration.sfm_frame.tagless_frame`, whose
    ``info`` is ``frame``; None with a tag), and ``check`` (:func:`sfm_check`)."""

    detected: DetectedPhotos
    tag_posed: PosedFrames | None
    posed: PosedFrames
    recon: SfmReconstruction
    similarity: object
    method: str
    check: dict
    frame: dict | None = None

    @property
    def tagless(self) -> bool:
        """True when no photo had a usable tag and the world comes from the reconstruction alone."""
        return self.tag_posed is None


def same_val_split(names, tag_names, val_fraction: float) -> tuple:
    """``(train, val)`` indices into ``names`` with val the photos a tag capture of ``tag_names``
    validates on (:func:`~toolkit.calibration.capture_scene.split_indices` over them); without tag
    names, the split of ``names`` itself."""
    names = list(names)
    if not tag_names:
        return split_indices(len(names), val_fraction)
    _, tag_val = split_indices(len(tag_names), val_fraction)
    val_names = {tag_names[i] for i in tag_val}
    val = [i for i, n in enumerate(names) if n in val_names]
    return [i for i in range(len(names)) if i not in set(val)], val


def sfm_check(tag_frames, names, c2ws, bound: dict = DISAGREEMENT_BOUND) -> dict:
    """Per frame posed both ways, the tag-vs-SfM disagreement: ``{"per_frame": {name: {...}},
    **summary}`` (:func:`~toolkit.calibration.sfm_align.disagreement_summary`).

    Example:
        >>> sfm_check([], ["a"], np.eye(4)[None])["n"]
        0
    """
    index = {n: i for i, n in enumerate(names)}
    both = [f for f in tag_frames if f.file in index]
    if not both:
        return {"per_frame": {}, **disagreement_summary([], [], bound)}
    rot, pos = pose_disagreement(np.stack([f.pose.c2w for f in both]), np.stack([c2ws[index[f.file]] for f in both]))
    summary = disagreement_summary(rot, pos, bound)
    flagged = set(summary["flagged"])
    per = {f.file: {"rotation_deg": round(float(rot[i]), 3), "position_m": round(float(pos[i]), 5),
                    "flagged": i in flagged} for i, f in enumerate(both)}
    summary["flagged"] = [both[i].file for i in summary["flagged"]]
    return {"per_frame": per, **summary}


def _tag_poses(detected: DetectedPhotos, tag: TagSettings) -> PosedFrames | None:
    """The tag's posed frames, or None when no photo has a usable tag (or no tag size was given)."""
    if not detected.records or not tag.can_pose:
        return None
    try:
        return pose_frames(detected, tag)
    except ValueError:
        return None


def _sfm_frames(recon: SfmReconstruction, c2ws, detected: DetectedPhotos, tag_posed) -> list:
    """A :class:`~toolkit.calibration.capture_poses.Frame` per registered photo, its pose the
    aligned SfM one (the tag pose's reprojection error kept where the tag posed it)."""
    by_file = {r["file"]: r for r in detected.records}
    tag_by_file = {f.file: f for f in (tag_posed.frames if tag_posed is not None else [])}
    path_of = {p.split("/")[-1]: p for p in detected.paths}
    frames = []
    for name, c2w in zip(recon.registered, c2ws):
        tf = tag_by_file.get(name)
        record = by_file.get(name, {"file": name, "path": path_of[name], "sharpness": None, "detections": []})
        pose = TagPose(w2c=np.linalg.inv(c2w), c2w=c2w, error_px=tf.pose.error_px if tf else float("nan"),
                       alt_error_px=float("inf"))
        frames.append(Frame(record=record, pose=pose, tag_side_px=tf.tag_side_px if tf else float("nan"),
                            n_tags=tf.n_tags if tf else 0))
    return frames


def sfm_poses(paths, camera: PhotoCamera, tag: TagSettings, poses: PoseSettings, progress: bool = False) -> SfmPoses:
    """Detect the tag, reconstruct every photo, align the reconstruction to the tag's frame and
    compare the poses (see the module docstring). When no photo has a usable tag, the world frame
    comes from the reconstruction alone (:func:`~toolkit.calibration.sfm_frame.tagless_frame`).

    Raises:
        ToolkitError: pycolmap missing, the reconstruction failed or split (photos named).
        ValueError: too few photos posed by the tag and SfM both to align them.
    """
    detected = detect_photos(paths, camera, tag, progress=progress)
    tag_posed = _tag_poses(detected, tag)
    recon = reconstruct(paths, detected.camera if detected.size else camera, max_size=poses.max_size,
                        matcher=poses.matcher, camera_model=poses.camera_model, progress=progress)
    if tag_posed is None:
        return _tagless_poses(detected, recon, tag)
    tag_c2ws = {f.file: f.pose.c2w for f in tag_posed.frames}
    corners = {f.file: f.record["detections"][0].corners for f in tag_posed.frames} if tag.board is None else {}
    sim, method = align_to_tag(recon, tag_c2ws, corners, tag.tag_size or 1.0,
                               method=poses.align if tag.board is None else "centres")
    c2ws = apply_similarity(sim, recon.c2ws)
    frames = _sfm_frames(recon, c2ws, detected, tag_posed)
    posed = PosedFrames(frames=frames, skipped=_unregistered(recon), floor_px=tag_posed.floor_px,
                        seconds=sum(recon.seconds.values()))
    check = sfm_check(tag_posed.frames, recon.registered, c2ws)
    return SfmPoses(detected=detected, tag_posed=tag_posed, posed=posed, recon=recon, similarity=sim,
                    method=method, check=check)


def _unregistered(recon: SfmReconstruction) -> list:
    return [{"file": n, "reason": "not registered by structure-from-motion"} for n in recon.unregistered]


def _tagless_poses(detected: DetectedPhotos, recon: SfmReconstruction, tag: TagSettings) -> SfmPoses:
    """The SfM phase without a tag: the world from the reconstruction, the photos' size and camera
    the reconstruction's (no detection fixed them)."""
    sim, info = tagless_frame(recon.c2ws, recon.points_xyz, recon.points_track)
    c2ws = apply_similarity(sim, recon.c2ws)
    detected = replace(detected, size=tuple(recon.size), camera=recon.camera)
    frames = _sfm_frames(recon, c2ws, detected, None)
    given = tag.max_error_px if tag.max_error_px is not None else DEFAULT_FLOOR_PX  # no tag: no corner noise to derive it from
    floor_px = given * min(1.0, max(recon.size) / 1000.0)
    posed = PosedFrames(frames=frames, skipped=_unregistered(recon), floor_px=floor_px,
                        seconds=sum(recon.seconds.values()))
    return SfmPoses(detected=detected, tag_posed=None, posed=posed, recon=recon, similarity=sim, method="tagless",
                    check=sfm_check([], recon.registered, c2ws), frame=info)


def clip_box_to_points(box: dict, points_xyz, points_track, c2ws, margin: float = 0.1) -> dict:
    """The scene box ``box`` (:func:`~toolkit.calibration.capture_scene.scene_box`) clipped to the
    robust box of the sparse points seen by 3 photos or more (:func:`~toolkit.calibration.sfm_frame.points_box`,
    grown by ``margin`` of its size on each side; its floor kept), near/far refitted; unchanged when
    too few points or the two boxes do not overlap. The points' box is kept as ``points_aabb``; the
    ``method`` text names the floor (a tagless world's z = 0) where it named the tag's plane.

    Example:
        >>> c2ws = np.eye(4)[None].copy(); c2ws[0, :3, 3] = [0, 0, -5]
        >>> pts = np.random.default_rng(0).uniform(-0.5, 0.5, (500, 3))
        >>> b = clip_box_to_points({"aabb": [-2, -2, -2, 2, 2, 2], "method": "m"}, pts, np.full(500, 3), c2ws)
        >>> [round(v, 1) for v in b["aabb"]]
        [-0.6, -0.6, -2.0, 0.6, 0.6, 0.6]
    """
    box = {**box, "method": box["method"].replace("the tag's plane", "the floor")}
    pbox = points_box(points_xyz, points_track)
    if pbox is None:
        return box
    grow = margin * (pbox[3:] - pbox[:3])
    lo, hi = np.array(box["aabb"][:3], dtype=np.float64), np.array(box["aabb"][3:], dtype=np.float64)
    lo2, hi2 = np.maximum(lo, pbox[:3] - grow), np.minimum(hi, pbox[3:] + grow)
    lo2[2] = lo[2]  # the floor the view box reaches stays in
    if np.any(hi2 <= lo2):
        return {**box, "points_aabb": [round(float(v), 6) for v in pbox]}
    near, far = box_near_far(c2ws, np.concatenate([lo2, hi2]))
    return {**box, "aabb": [round(float(v), 6) for v in np.concatenate([lo2, hi2])], "near": round(near, 6),
            "far": round(far, 6), "points_aabb": [round(float(v), 6) for v in pbox],
            "method": box["method"] + f", clipped to the sparse points seen by 3 photos or more (0.5..99.5 "
                                      f"percentile box grown by {100 * margin:g} %)"}


def sfm_layout_split(layout, sp: SfmPoses, val_fraction: float):
    """``layout`` with the train/val split of :func:`same_val_split` (the tag capture's val photos)."""
    names = [f.file for f in sp.posed.frames]
    tag_names = [f.file for f in sp.tag_posed.frames] if sp.tag_posed is not None else []
    train, val = same_val_split(names, tag_names, val_fraction)
    return replace(layout, train=train, val=val)


def sfm_report_entry(sp: SfmPoses) -> dict:
    """The report's ``sfm`` entry: the reconstruction, the alignment and the tag-vs-SfM check."""
    r = sp.recon
    return {"registered": len(r.registered), "of": len(r.registered) + len(r.unregistered),
            "unregistered": list(r.unregistered), "camera_model": r.camera_model, "matcher": r.matcher,
            "work_size": list(r.work_size), "mean_reprojection_error_px": round(r.reprojection_error_px, 4),
            "K_photo": np.round(r.K, 4).tolist(), "dist": np.round(r.dist, 6).tolist(),
            "n_points": int(len(r.points_xyz)), "seconds": dict(r.seconds),
            "alignment": {"method": sp.method, "scale": float(sp.similarity.scale), "rms": float(sp.similarity.rms),
                          "inliers": int(np.sum(sp.similarity.inliers)), **(sp.frame or {})},
            "tag_vs_sfm": sp.check}
