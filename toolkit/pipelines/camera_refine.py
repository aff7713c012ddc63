"""What the trainer, the renderer and the evaluator do with a pose-refined run (:mod:`toolkit.camera_opt`).

Kept out of :mod:`toolkit.pipelines.train_nerf` so the training loop only calls these: build the
correction, give it its own Adam group and schedule (a linear warm-up, then the field's exponential
decay between its own ``lr`` and ``lr_final``), store it in the checkpoint, move the val cameras
into the refined frame and log the corrections.

Files a refined run writes beside ``metrics.csv``:

* ``cameras.csv``: ``step,seconds,mean_rotation_deg,max_rotation_deg,mean_translation,focal_scale``
  at every validation (the size of the corrections), plus ``rotation_error_deg`` and
  ``translation_error`` (means over frames, after a similarity alignment) when the dataset carries
  reference poses in ``extras["reference_c2ws"]`` (a benchmark with a known perturbation);
* ``corrections.csv``: one row per frame with its correction (``rotation_deg``, ``translation``,
  the tangent ``v0..v5``), rewritten at each validation.
"""

from __future__ import annotations

import csv
from pathlib import Path
from typing import Optional

import torch

from .._atomic import append_row, atomic_open
from ..camera_opt import PIVOTS, POSE_DEFAULTS, CameraCorrection, align_cameras, pose_errors, refined_frame_alignment
from ..cameras import Cameras
from ..errors import ToolkitError
from .callbacks import TrainingCallback

__all__ = ["PoseRefinement", "make_camera_correction", "add_camera_group", "scene_centre", "pivot_depths", "camera_distance", "camera_lr", "camera_checkpoint", "correction_from_checkpoint",
           "aligned_val_cameras", "aligned_cameras", "log_corrections", "refined_scene", "optimise_view_pose",
           "plot_corrections",
           "CAMERA_COLUMNS"]

CAMERA_COLUMNS = ("step", "seconds", "mean_rotation_deg", "max_rotation_deg", "mean_translation", "focal_scale",
                  "rotation_error_deg", "translation_error")


def scene_centre(aabb=None) -> torch.Tensor:
    """``(3,)`` float64 centre of a scene box ``[xmin, ymin, zmin, xmax, ymax, zmax]`` (the origin without one).

    Example:
        >>> scene_centre([0, 0, 0, 2, 4, 6]).tolist(), scene_centre().tolist()
        ([1.0, 2.0, 3.0], [0.0, 0.0, 0.0])
    """
    if aabb is None:
        return torch.zeros(3, dtype=torch.float64)
    box = torch.as_tensor(aabb, dtype=torch.float64)
    return (box[:3] + box[3:]) / 2


def pivot_depths(c2w: torch.Tensor, centre: torch.Tensor) -> torch.Tensor:
    """``(N,)`` depth along each camera's optical axis of the point nearest ``centre`` (0 behind the camera).

    The ``"scene"`` pivot: a correction's rotation turns the camera about that point, so turning it
    barely moves the scene's image and the photometric loss separates rotation from translation
    (about its own centre, a small turn and a sideways shift move the image alike).

    Example:
        >>> from toolkit.cameras import orbit_poses
        >>> [round(v, 4) for v in pivot_depths(orbit_poses(3, 4.0), torch.zeros(3)).tolist()]
        [4.0, 4.0, 4.0]
    """
    to_centre = torch.as_tensor(centre, dtype=torch.float64, device=c2w.device) - c2w[:, :3, 3].double()
    return (to_centre * c2w[:, :3, 2].double()).sum(-1).clamp_min(0.0)


def camera_distance(c2w: torch.Tensor, centre: torch.Tensor) -> float:
    """The cameras' mean distance to ``centre``: the world length of one unit of a correction's translation.

    Example:
        >>> from toolkit.cameras import orbit_poses
        >>> round(camera_distance(orbit_poses(3, 4.0), torch.zeros(3)), 4)
        4.0
    """
    centre = torch.as_tensor(centre, dtype=torch.float64, device=c2w.device)
    return float((c2w[:, :3, 3].double() - centre).norm(dim=-1).mean())


def make_camera_correction(cameras: Cameras, dataset=None, refine_focal: bool = False, settings: Optional[dict] = None):
    """A zero :class:`~toolkit.camera_opt.CameraCorrection` for ``cameras`` and its settings.

    Its translation unit is the cameras' mean distance to the scene centre (the box's centre, or
    the origin), so the same learning rate fits scenes in any units.

    Example:
        >>> from toolkit.cameras import orbit_poses
        >>> corr, cfg = make_camera_correction(Cameras.from_focal(10.0, orbit_poses(5, 4.0), 8, 8), settings={"lr": 2e-3})
        >>> corr.num_frames, round(corr.translation_scale, 6), cfg["lr"], cfg["pivot"], corr.pivot_depths.tolist()[:2]
        (5, 4.0, 0.002, 'scene', [4.0, 4.0])
    """
    cfg = dict(POSE_DEFAULTS)
    unknown = set(settings or {}) - set(cfg)
    if unknown:
        raise ValueError(f"unknown pose settings {sorted(unknown)}; known: {sorted(cfg)}")
    cfg.update(settings or {})
    for k in ("lr", "lr_final"):
        if not float(cfg[k]) > 0:
            raise ValueError(f"pose setting {k} must be positive, got {cfg[k]}")
    if not isinstance(cfg["zero_mean"], bool):
        raise ValueError(f"pose setting zero_mean must be true or false, got {cfg['zero_mean']!r}")
    if int(cfg["warmup_steps"]) < 0 or float(cfg["weight"]) < 0:
        raise ValueError("pose settings warmup_steps and weight must be >= 0")
    if cfg["pivot"] not in PIVOTS:
        raise ValueError(f"pose setting pivot must be one of {PIVOTS}, got {cfg['pivot']!r}")
    centre = scene_centre(getattr(dataset, "aabb", None)).to(cameras.c2w.device)
    scale = camera_distance(cameras.c2w, centre)
    depths = pivot_depths(cameras.c2w, centre) if cfg["pivot"] == "scene" else None
    corr = CameraCorrection(len(cameras), refine_focal=refine_focal, translation_scale=scale if scale > 0 else 1.0,
                            pivot_depths=None if depths is None else depths.tolist())
    return corr, cfg


def add_camera_group(optimizer, correction: CameraCorrection) -> None:
    """Give ``correction`` its own optimiser group: ``base_lr_scale`` 0 so the field's schedule leaves
    it alone (:func:`camera_lr` sets its lr), ``fused`` as the optimiser's first group.

    Example:
        >>> opt = torch.optim.Adam([torch.zeros(1, requires_grad=True)], lr=0.1)
        >>> add_camera_group(opt, CameraCorrection(2)); opt.param_groups[1]["camera"], opt.param_groups[1]["lr"]
        (True, 0.0)
    """
    fused = bool(optimizer.param_groups[0].get("fused"))
    optimizer.add_param_group({"params": list(correction.parameters()), "lr": 0.0, "base_lr_scale": 0.0,
                               "camera": True, "fused": fused or None})


class PoseRefinement(TrainingCallback):
    """The training callback that learns a per-frame pose correction (and a shared focal scale) with the field.

    Its correction (:func:`make_camera_correction`, settings :data:`~toolkit.camera_opt.POSE_DEFAULTS`
    overridden by ``settings``) trains in its own optimiser group on its own schedule
    (:func:`camera_lr`); each step's rays go through the corrected cameras; validation renders the val
    cameras moved into the refined frame and logs the corrections (``cameras.csv``,
    ``corrections.csv``); the checkpoint's ``"camera"`` entry holds it (:func:`camera_checkpoint`).

    Example:
        >>> PoseRefinement(refine_focal=True).checkpoint_key
        'camera'
    """

    checkpoint_key = "camera"
    description = "pose refinement"

    def __init__(self, refine_focal: bool = False, settings: Optional[dict] = None):
        self.refine_focal, self.settings = refine_focal, settings
        self.correction: Optional[CameraCorrection] = None
        self.cfg: Optional[dict] = None

    def setup(self, state, checkpoint):
        cameras = state.dataset.split("train").cameras
        self.correction, self.cfg = make_camera_correction(cameras, state.dataset, self.refine_focal, self.settings)
        if checkpoint is not None:  # rebuilt as the run built it (its translation unit and pivots)
            self.correction = correction_from_checkpoint(checkpoint)
            self.cfg = dict(checkpoint["camera"].get("pose_settings") or self.cfg, **(self.settings or {}))
        self.correction = self.correction.to(state.device)
        add_camera_group(state.optimizer, self.correction)
        state.modules.append(self.correction)

    def before_step(self, state, fraction):
        camera_lr(state.optimizer, self.cfg, state.step, fraction)

    def rays(self, state, rays, cameras):
        return self.correction.correct_rays(rays, cameras)  # the same pixels through the corrected cameras

    def loss(self, state):
        weight = self.cfg["weight"]
        return weight * self.correction.regularizer() if weight > 0 else None

    def after_step(self, state):
        if self.cfg.get("zero_mean"):
            self.correction.remove_common_motion_()

    def val_cameras(self, state):
        return aligned_val_cameras(self.correction, state.dataset.split("train").cameras, state.dataset)

    def on_validation(self, state, row):
        log_corrections(state.out_dir / "cameras.csv", self.correction, state.step, state.seconds, state.dataset)

    def checkpoint(self, state, payload):
        payload["camera"] = camera_checkpoint(self.correction, self.cfg, state.dataset.split("train").cameras)
        state.scene.update(refined_scene(payload["camera"]))


def camera_lr(optimizer, cfg: dict, step: int, fraction: float) -> float:
    """Set (and return) the camera group's lr: ``lr (lr_final / lr)^fraction``, times ``step / warmup_steps`` during the warm-up.

    Example:
        >>> opt = torch.optim.Adam([{"params": [torch.zeros(1, requires_grad=True)], "camera": True}], lr=1.0)
        >>> camera_lr(opt, {"lr": 1e-3, "lr_final": 1e-4, "warmup_steps": 100}, 50, 0.0), opt.param_groups[0]["lr"]
        (0.0005, 0.0005)
    """
    lr, lr_final = float(cfg["lr"]), float(cfg["lr_final"])
    value = lr * (lr_final / lr) ** min(max(fraction, 0.0), 1.0)
    warm = int(cfg.get("warmup_steps", 0))
    if warm > 0:
        value *= min(1.0, step / warm)
    for g in optimizer.param_groups:
        if g.get("camera"):
            g["lr"] = value
    return value


def camera_checkpoint(correction: CameraCorrection, cfg: dict, cameras: Cameras) -> dict:
    """The checkpoint's ``"camera"`` entry: settings, state and the refined poses and intrinsics (CPU)."""
    refined = correction.corrected_cameras(cameras)
    return {"settings": correction.settings(), "pose_settings": dict(cfg),
            "state": {k: v.detach().cpu() for k, v in correction.state_dict().items()},
            "refined_c2ws": refined.c2w.cpu(), "refined_K": refined.K.cpu()}


def refined_scene(camera: dict) -> dict:
    """What a refined run adds to the checkpoint's ``scene``: ``refined_c2ws``, ``refined_K``."""
    return {"refined_c2ws": camera["refined_c2ws"], "refined_K": camera["refined_K"]}


def correction_from_checkpoint(ckpt: dict) -> Optional[CameraCorrection]:
    """The run's :class:`~toolkit.camera_opt.CameraCorrection` (``None`` for a run without refinement)."""
    cam = ckpt.get("camera")
    if cam is None:
        return None
    try:
        corr = CameraCorrection(**cam["settings"])
        corr.load_state_dict(cam["state"])
    except (KeyError, TypeError, RuntimeError) as e:
        raise ToolkitError(f"the checkpoint's camera correction is unreadable: {str(e).splitlines()[0]}") from None
    return corr


def aligned_cameras(cameras: Cameras, given_train_c2w: torch.Tensor, refined_train_c2w: torch.Tensor,
                    focal_scale: float = 1.0) -> tuple[Cameras, float]:
    """Given cameras moved into the refined frame (Umeyama on the train centres) and the fitted scale.

    The caller scales ``near``/``far`` by the returned scale. A learned focal scale applies to them
    too (the same physical camera).

    Example:
        >>> from toolkit.cameras import orbit_poses
        >>> given = orbit_poses(6, 4.0)
        >>> refined = align_cameras(given, 1.0, torch.eye(3), torch.tensor([0.0, 0.0, 0.2]))
        >>> cams, s = aligned_cameras(Cameras.from_focal(10.0, given[:2], 8, 8), given, refined)
        >>> round(s, 5), [round(v, 4) for v in (cams.c2w[:, 2, 3] - given[:2, 2, 3]).tolist()]
        (1.0, [0.2, 0.2])
    """
    s, R, t = refined_frame_alignment(given_train_c2w.detach().cpu().double(), refined_train_c2w.detach().cpu().double())
    c2w = align_cameras(cameras.c2w.detach().cpu().double(), s, R, t).to(cameras.c2w.dtype).to(cameras.device)
    K = cameras.K.clone()
    K[:, :2, :2] = K[:, :2, :2] * focal_scale
    return Cameras(K, c2w, cameras.height, cameras.width), s


def aligned_val_cameras(correction: CameraCorrection, train_cameras: Cameras, dataset) -> Cameras:
    """The dataset's val cameras in the refined frame (for validation while training)."""
    with torch.no_grad():
        refined = correction.corrected(train_cameras.c2w)
        cams, _ = aligned_cameras(dataset.val.cameras, train_cameras.c2w, refined, float(correction.focal_scale()))
    return cams


def log_corrections(path: Path, correction: CameraCorrection, step: int, seconds: float, dataset=None,
                    given_c2w: Optional[torch.Tensor] = None) -> dict:
    """Append a ``cameras.csv`` row and rewrite ``corrections.csv`` beside it; returns the row."""
    path = Path(path)
    rot, trans = correction.rotation_deg().cpu(), correction.translation().cpu()
    row = {"step": step, "seconds": round(seconds, 3), "mean_rotation_deg": float(rot.mean()),
           "max_rotation_deg": float(rot.max()), "mean_translation": float(trans.mean()),
           "focal_scale": float(correction.focal_scale().detach()), "rotation_error_deg": None, "translation_error": None}
    extras = getattr(dataset, "extras", None) or {}
    if "reference_c2ws" in extras:
        given = dataset.split("train").cameras.c2w if given_c2w is None else given_c2w
        with torch.no_grad():
            est = correction.corrected(given.to(correction.tangent.device)).cpu()
        err = pose_errors(est, torch.as_tensor(extras["reference_c2ws"]))
        row["rotation_error_deg"] = float(err["rotation_deg"].mean())
        row["translation_error"] = float(err["translation"].mean())
    append_row(path, row, CAMERA_COLUMNS)  # a whole row in one write, the header first in a new file
    tangent = correction.tangent.detach().cpu()
    with atomic_open(path.with_name("corrections.csv"), "w", parents=False, newline="") as fh:
        w = csv.writer(fh)
        w.writerow(["frame", "rotation_deg", "translation"] + [f"v{i}" for i in range(6)])
        for i in range(correction.num_frames):
            w.writerow([i, f"{float(rot[i]):.6g}", f"{float(trans[i]):.6g}"] + [f"{float(v):.6g}" for v in tangent[i]])
    plot_corrections(path.with_name("corrections.png"), rot, trans, f"step {step}")
    return row


def plot_corrections(path, rotation_deg, translation, title: str = "") -> None:
    """Bar charts of each frame's correction: rotation (degrees) and centre shift (world units).

    Example:
        >>> import tempfile, os
        >>> p = os.path.join(tempfile.mkdtemp(), "c.png")
        >>> plot_corrections(p, torch.tensor([0.5, 1.0]), torch.tensor([0.01, 0.02])); os.path.getsize(p) > 0
        True
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    frames = list(range(len(rotation_deg)))
    fig, (a, b) = plt.subplots(2, 1, figsize=(8, 4.5), sharex=True)
    a.bar(frames, [float(v) for v in rotation_deg], color="tab:red")
    a.set_ylabel("rotation (deg)")
    b.bar(frames, [float(v) for v in translation], color="tab:blue")
    b.set_ylabel("centre shift")
    b.set_xlabel("training frame")
    a.set_title(f"per-frame pose corrections {title}".strip())
    fig.tight_layout()
    try:
        with atomic_open(Path(path), "wb", parents=False) as fh:
            fig.savefig(fh, dpi=100, format="png")
    finally:
        plt.close(fig)


def optimise_view_pose(model, camera: Cameras, image: torch.Tensor, near: float, far: float, steps: int,
                       lr: float = 2e-3, batch: int = 2048, background=None, seed: int = 0,
                       translation_scale: float = 1.0, pivot_depth: float = 0.0) -> Cameras:
    """The pose of one view fitted to its image with the model frozen (BARF's test-time protocol).

    ``steps`` Adam steps on the colour MSE of ``batch`` random pixels, over an se(3) correction of
    ``camera`` (right product, as in training; turning about the point ``pivot_depth`` along its
    optical axis). An image of at most ``batch`` pixels is fitted on every pixel once a step
    instead (no more rays than it has). The model's weights are untouched.

    Example:
        >>> from toolkit.cameras import orbit_poses
        >>> from toolkit.models import build_model
        >>> model = build_model({"model": "fast", "resolution": 8, "occupancy_resolution": 4, "num_samples": 16})
        >>> cam = Cameras.from_focal(10.0, orbit_poses(1, 4.0), 8, 8)
        >>> out = optimise_view_pose(model, cam, torch.rand(8, 8, 3), 2.0, 6.0, steps=2, batch=16)
        >>> out.c2w.shape, all(p.requires_grad for p in model.parameters())
        (torch.Size([1, 4, 4]), True)
    """
    from ..data import PixelRaySampler
    from .._checks import value_checks

    if len(camera) != 1:
        raise ValueError(f"optimise_view_pose takes one camera, got {len(camera)}")
    dev = next(iter(model.parameters())).device
    camera = camera.to(dev)
    corr = CameraCorrection(1, translation_scale=translation_scale, pivot_depths=[pivot_depth]).to(dev)
    opt = torch.optim.Adam(corr.parameters(), lr=lr)
    sampler = PixelRaySampler(image[None].to(dev), camera, near, far, torch.Generator().manual_seed(seed))
    every = sampler.image_pixels(0) if batch >= image.shape[0] * image.shape[1] else None
    grads = [p.requires_grad for p in model.parameters()]
    was_training = model.training
    model.eval()
    for p in model.parameters():
        p.requires_grad_(False)
    try:
        for _ in range(steps):
            with value_checks(False):
                rays, target = every if every is not None else sampler.sample(batch)
                rays = corr.correct_rays(rays, camera)
            rgb = model(rays, outputs=("rgb",), background=background)["rgb"]
            loss = torch.nn.functional.mse_loss(rgb, target)
            opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.step()
    finally:
        for p, g in zip(model.parameters(), grads):
            p.requires_grad_(g)
        model.train(was_training)
    return corr.corrected_cameras(camera)
