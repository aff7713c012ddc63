"""The state of a training run: what it trains, where it stands, and its checkpoint.

:func:`start_state` builds a run's :class:`TrainState`, fresh or resumed from its checkpoint: the
model config merged with the scene facts the dataset knows (:func:`run_config`), the model (rebuilt
from the checkpoint through :func:`~toolkit.pipelines.render.model_from_payload`, as ``toolkit render``
does), its optimiser (:meth:`~toolkit.models.Model.make_optimizer`), the ray sampler and generator,
and the step, seconds and metric history to continue from. :func:`save_state` writes the checkpoint:
model config, model and optimiser state, step, seconds, history, the scene (what ``toolkit render``
and ``toolkit eval`` need), every rank's generator state and torch's RNG state, so that a resumed run
continues bit-identically.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Optional

import torch

from ..checkpoints import load_checkpoint, save_checkpoint
from ..data import PixelRaySampler, SceneDataset
from ..errors import ToolkitError
from ..memory import check_fits, training_bytes
from ..models import build_model, model_config, stored_config
from ..schedule import smallest_batch
from .callbacks import Callbacks
from .parallel import Ranks
from .render import model_from_payload
from .run_folder import checkpoint_written

__all__ = ["TrainState", "run_config", "start_state", "save_state", "checkpoint_payload"]


@dataclass
class TrainState:
    """Everything a training step reads and writes; callbacks receive it.

    ``cfg`` is the run's full flat config (model and trainer settings); ``modules`` lists what trains
    beside the model (a pose correction), so that ranks share and average it too; ``batch`` is the
    next step's ray count; ``completed`` the last step whose update was applied. A callback sets
    ``stop`` to end the run early (:func:`~toolkit.pipelines.train_nerf.run_loop`; rank 0's word counts).
    """

    dataset: SceneDataset
    cfg: dict
    model: torch.nn.Module
    optimizer: torch.optim.Optimizer
    generator: torch.Generator
    device: torch.device
    out_dir: Path
    step: int = 0
    seconds: float = 0.0
    history: list = field(default_factory=list)
    modules: list = field(default_factory=list)
    sampler: Optional[PixelRaySampler] = None
    background: Optional[torch.Tensor] = None
    scene: dict = field(default_factory=dict)
    batch: int = 0
    lr: float = 0.0
    completed: int = 0
    stop: bool = False
    idle: float = 0.0  # seconds of the current step a callback held the run (a paused viewer): not training time

    @property
    def ckpt_path(self) -> Path:
        return self.out_dir / "checkpoint.pt"

    @property
    def batch_cap(self) -> int:
        return int(self.cfg["batch_rays"])

    @property
    def batch_samples(self) -> int:
        """The step's target of field evaluations (0: a fixed ``batch_rays``; the reference path,
        ``occupancy: false``, keeps the seeds' fixed batch)."""
        return int(self.cfg.get("batch_samples") or 0) if self.cfg.get("occupancy", True) else 0


def run_config(dataset: SceneDataset, config: dict) -> dict:
    """``config`` completed by its preset's defaults, then by the scene facts the dataset knows
    (:meth:`~toolkit.data.SceneDataset.scene_config`, its background colour) where ``config`` leaves them.

    Example:
        >>> from toolkit.cameras import Cameras, orbit_poses
        >>> from toolkit.data import Split
        >>> ds = SceneDataset(train=Split(Cameras.from_focal(5.0, orbit_poses(2, 4.0), 4, 4)), aabb=(-1, -1, -1, 1, 1, 1))
        >>> run_config(ds, {"model": "fast"})["aabb"], run_config(ds, {"model": "fast", "aabb": [0, 0, 0, 1, 1, 1]})["aabb"]
        ([-1.0, -1.0, -1.0, 1.0, 1.0, 1.0], [0, 0, 0, 1, 1, 1])
    """
    cfg = model_config(config["model"], **{k: v for k, v in config.items() if k != "model"})
    for key, value in dataset.scene_config().items():
        if key in cfg and key not in config:
            cfg[key] = value
    if cfg.get("background") is None and dataset.background is not None:
        cfg["background"] = list(dataset.background)
    return cfg


def start_state(dataset: SceneDataset, config: dict, out_dir: Path, callbacks: Callbacks, ranks: Ranks, resume: bool,
                seed: int = 0, device=None, data_path: Optional[str] = None) -> TrainState:
    """The run's state: built fresh, or (``resume``) continued from ``out_dir/checkpoint.pt``.

    Rank 0 reads the checkpoint and hands it to the others (the run folder need not be shared); every
    rank then starts from rank 0's weights. A model too large for the memory available is refused
    first, before anything is allocated (:func:`~toolkit.memory.training_bytes`).
    """
    cfg = run_config(dataset, config)
    check_fits(f"training the {cfg['model']} model (its parameters, gradients and Adam moments)", training_bytes(cfg), device)
    ckpt_path = Path(out_dir) / "checkpoint.pt"
    ckpt = ranks.broadcast(load_checkpoint(ckpt_path) if resume and ranks.is_main and ckpt_path.exists() else None)
    if resume and ckpt is None:
        raise ToolkitError(f"nothing to resume: {ckpt_path} does not exist")
    torch.manual_seed(seed)
    if ckpt is None:
        model = build_model(cfg).to(device)
    else:
        if ckpt.get("config", {}).get("model") != cfg["model"]:
            raise ToolkitError(f"{ckpt_path} is from a {ckpt.get('config', {}).get('model')!r} model, not {cfg['model']!r}")
        cfg = stored_config(ckpt["config"], ckpt.get("model"))
        model = model_from_payload(ckpt, str(ckpt_path), device)
    state = TrainState(dataset, cfg, model, model.make_optimizer(float(cfg["lr"])),
                       torch.Generator().manual_seed(ranks.seed(seed)), device, Path(out_dir))
    callbacks.setup(state, ckpt, ckpt_path)
    if ckpt is not None:
        _restore_progress(state, ckpt, seed, ranks)
    ranks.share(state)
    _attach_data(state, data_path)
    return state


def _restore_progress(state: TrainState, ckpt: dict, seed: int, ranks: Ranks) -> None:
    """The optimiser's moments, step, seconds, history, ray streams and torch's RNG from ``ckpt``."""
    state.optimizer.load_state_dict(ckpt["optimizer"])
    state.step, state.seconds, state.history = int(ckpt["step"]), float(ckpt["seconds"]), list(ckpt["history"])
    state.completed = state.step
    # one ray stream per rank; a single-process run's checkpoint holds its one stream as generator_state
    states = ckpt.get("generator_states") or ([ckpt["generator_state"]] if ckpt.get("world_size", 1) == 1 else [])
    if len(states) == ranks.world:
        state.generator.set_state(states[ranks.rank])
    else:  # written by another number of ranks: fresh per-rank streams, the same for the same world size
        state.generator.manual_seed(ranks.seed(seed, step=state.step))
    torch.set_rng_state(ckpt["torch_rng_state"])
    state.batch = int(ckpt.get("batch_rays_now", 0))


def _attach_data(state: TrainState, data_path: Optional[str]) -> None:
    """The sampler over the train split, the background colour, the first batch and the checkpoint's scene."""
    dataset, cfg, device = state.dataset, state.cfg, state.device
    train = dataset.split("train")
    if train.images is None:
        raise ToolkitError("the train split has no images")
    if int(cfg.get("batch_samples") or 0) < 0:
        raise ToolkitError(f"batch_samples must be >= 0 (0: a fixed batch_rays), got {cfg['batch_samples']}")
    state.sampler = PixelRaySampler(train.images.to(device), train.cameras.to(device), dataset.near, dataset.far,
                                    state.generator)
    if cfg.get("background") is not None:
        state.background = torch.tensor(cfg["background"], dtype=torch.float32, device=device)
    # a batch_samples target starts at its smallest batch (nothing is known of a ray's cost yet)
    state.batch = state.batch_cap if not state.batch_samples else (state.batch or smallest_batch(state.batch_cap))
    box = cfg.get("aabb") if cfg.get("aabb") is not None else dataset.aabb
    state.scene = {
        "near": dataset.near, "far": dataset.far, "height": train.cameras.height, "width": train.cameras.width,
        "K": train.cameras.K[0].cpu(), "train_c2ws": train.cameras.c2w.cpu(), "data": data_path or dataset.source,
        "background": cfg.get("background"), "aabb": list(box) if box is not None else None,
    }


def checkpoint_payload(state: TrainState, generator_states: Optional[list], callbacks: Callbacks, world_size: int = 1) -> dict:
    """What :func:`save_state` writes (``weights_only`` loadable): tensors and plain config only."""
    payload = {
        "config": state.cfg, "model": state.model.state_dict(), "optimizer": state.optimizer.state_dict(),
        "step": state.step, "seconds": state.seconds, "history": state.history, "scene": state.scene,
        "generator_state": state.generator.get_state(), "torch_rng_state": torch.get_rng_state(),
        "world_size": world_size, "batch_rays_now": state.batch,
        **({"generator_states": generator_states} if generator_states else {}),
    }
    callbacks.checkpoint(state, payload)
    return payload


def save_state(state: TrainState, callbacks: Callbacks, ranks: Ranks, gather: bool = True) -> None:
    """Write ``checkpoint.pt`` (atomically, rank 0; into the run folder as it is: one removed under the run is
    an error, never made again).

    Every rank's ray generator is gathered, so the same number of ranks continues bit-identically; not
    after an interrupt (``gather=False``), where the ranks may stand at different points and a
    collective could hang.
    """
    states = ranks.gather(state.generator.get_state()) if gather or ranks.world == 1 else None
    if ranks.is_main:
        save_checkpoint(state.ckpt_path, checkpoint_payload(state, states, callbacks, ranks.world), parents=False)
        checkpoint_written(state)  # the run folder keeps it from now on, whatever happens next
