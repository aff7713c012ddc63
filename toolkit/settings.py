"""Every preset's settings, declared once: default, kind, range or choices, a one-line doc and a group.

A model config is one flat dict (``{"model": name, **settings}``: what ``--set`` writes, what
:func:`toolkit.models.build_model` reads and a checkpoint stores). This module is the one place a
setting is declared; the preset defaults (:data:`NERF_DEFAULTS`, :data:`VOXEL_DEFAULTS`,
:data:`BACKGROUND_DEFAULTS`, :data:`POSE_DEFAULTS`), the ``--set`` checks (:func:`validate_config`),
``toolkit train --help``'s list of settings (:func:`settings_help`) and ``docs/settings.md``
(:func:`markdown_table`) are all derived from it.

Groups: ``model`` (what the preset's builder reads), ``background`` (what lies outside the scene box,
shared by every preset), ``trainer`` (what :func:`toolkit.pipelines.train_nerf.train_nerf` reads:
batch size and learning rates) and ``pose`` (the camera optimiser's, :data:`POSE_SETTINGS`, which
are not part of a model config). Measured figures behind the defaults are in ``docs/performance.md``,
``docs/capture.md``, ``docs/pose_refinement.md`` and ``benchmarks/results/``.

Example:
    >>> SETTINGS["width"].default, SETTINGS["batch_rays"].group, preset_defaults("fast")["lr"]
    (256, 'trainer', 0.1)
    >>> sorted(trainer_settings({"model": "vanilla", "width": 16, "lr": 1e-3}))
    ['lr']
"""

from __future__ import annotations

import copy
import json
import math
import sys
from dataclasses import dataclass
from typing import Any, Callable, Optional

from ._checks import check_aabb
from .errors import ToolkitError

__all__ = ["Setting", "SETTINGS", "POSE_SETTINGS", "PRESETS", "GROUPS", "preset_defaults", "NERF_DEFAULTS",
           "VOXEL_DEFAULTS", "BACKGROUND_DEFAULTS", "POSE_DEFAULTS", "BACKGROUND_MODEL_CHOICES", "SETTING_RANGES",
           "POSITIVE_SETTINGS",
           "validate_config", "check_setting", "check_lr_pair", "resolve_lr_pair", "starts_coarse", "model_settings", "trainer_settings", "settings_help",
           "markdown_table"]

#: the groups, in the order help and docs list them
GROUPS = ("model", "background", "trainer", "pose")


@dataclass(frozen=True)
class Setting:
    """One setting: its name, default, kind and allowed values, a one-line doc and its group.

    ``kind`` is ``"int"``, ``"float"``, ``"bool"``, ``"str"``, ``"ints"`` (a list of integers),
    ``"floats"`` (a list of numbers),
    ``"aabb"`` (a scene box) or ``"rgb"`` (a colour in [0, 1]). ``low``/``high`` bound a number
    (or each integer of a list); ``positive`` asks for a number > 0; ``choices`` lists a string's
    values; ``nullable`` lets it be ``None`` (``null``: what that means). ``length`` fixes a list's
    length, ``items`` names what its integers are, ``distinct`` forbids repeats.

    Example:
        >>> s = Setting("width", 256, "int", "hidden units a layer", low=1)
        >>> s.values(), s.check(16)
        ('integer >= 1', None)
        >>> s.check(0)
        'an integer >= 1'
    """

    name: str
    default: Any
    kind: str
    doc: str
    group: str = "model"
    low: Optional[float] = None
    high: Optional[float] = None
    positive: bool = False
    choices: tuple = ()
    nullable: bool = False
    null: str = ""
    length: int = 0
    items: str = ""
    distinct: bool = False

    def expected(self) -> str:
        """What a value must be, as an error message says it ("an integer >= 1")."""
        bound = (f" >= {self.low}" if self.kind in ("int", "ints") else f" >= {self.low:g}") if self.low is not None else ""
        bound = " > 0" if self.positive else bound
        bound += f" and <= {self.high}" if self.high is not None else ""
        if self.kind == "int":
            what = "an integer" + bound
        elif self.kind == "float":
            what = "a positive number" if self.positive else "a number" + bound
        elif self.kind in ("ints", "floats"):
            count = f"{self.length} " if self.length else ""
            noun = "integers" if self.kind == "ints" else "numbers"
            what = f"a list of {count}{self.items} ({noun}{bound})" if self.items else f"a list of {count}{noun}{bound}"
        else:
            what = {"bool": "true or false", "aabb": "6 finite numbers [xmin, ymin, zmin, xmax, ymax, zmax] with max > min",
                    "rgb": "[r, g, b] in [0, 1]"}.get(self.kind) or (
                "one of " + ", ".join(self.choices) if self.choices else "a string")
        return what + (" or null" if self.nullable else "") + (f" ({self.null})" if self.null else "")

    def values(self) -> str:
        """The allowed values, short, for help and docs ("integer >= 1", "relu | softplus")."""
        if self.choices:
            text = " | ".join(self.choices)
        elif self.kind in ("int", "float", "ints", "floats"):
            text = self.expected().split(" or null")[0].removeprefix("an ").removeprefix("a ")
        else:
            text = {"bool": "true | false", "aabb": "[x0, y0, z0, x1, y1, z1]", "rgb": "[r, g, b] in [0, 1]"}.get(self.kind, "string")
        return text + (" | null" if self.nullable else "")

    def check(self, value) -> Optional[str]:
        """``None`` if ``value`` is allowed, else what it must be (:meth:`expected`)."""
        if value is None and self.nullable:
            return None
        ok = _CHECKS[self.kind](self, value)
        return None if ok else self.expected()


def _number(value, integer: bool = False) -> bool:
    if isinstance(value, bool) or not isinstance(value, int if integer else (int, float)):
        return False
    if isinstance(value, int):  # math.isfinite would overflow on a long int; a number must fit a float
        return integer or abs(value) <= sys.float_info.max
    return math.isfinite(value)


def _in_range(s: Setting, v) -> bool:
    return (v > 0 if s.positive else s.low is None or v >= s.low) and (s.high is None or v <= s.high)


def _numbers(s: Setting, v, integer: bool) -> bool:
    """A list of numbers (integers if ``integer``), each in range, of the setting's length, distinct if asked."""
    return (isinstance(v, list) and all(_number(x, integer) and _in_range(s, x) for x in v)
            and (not s.length or len(v) == s.length) and (not s.distinct or len(set(v)) == len(v)))


def _box(s: Setting, v) -> bool:
    try:
        check_aabb(v)
    except ValueError:
        return False
    return True


_CHECKS: dict[str, Callable[[Setting, Any], bool]] = {
    "int": lambda s, v: _number(v, True) and _in_range(s, v),
    "float": lambda s, v: _number(v) and _in_range(s, v),
    "bool": lambda s, v: isinstance(v, bool),
    "str": lambda s, v: isinstance(v, str) and (not s.choices or v in s.choices),
    "ints": lambda s, v: _numbers(s, v, True),
    "floats": lambda s, v: _numbers(s, v, False),
    "aabb": _box,
    "rgb": lambda s, v: isinstance(v, list) and len(v) == 3 and all(_number(x) and 0 <= x <= 1 for x in v),
}

#: what a model may put outside its scene box (``background_model``; :data:`toolkit.fields.BACKGROUND_MODELS`)
BACKGROUND_MODEL_CHOICES = ("none", "directional", "ground", "contracted", "room")

_M, _B, _T = "model", "background", "trainer"
_DECLARED = (
    # the MLP network (CS180's: PE 10/4, 8x256 with a skip at 4)
    Setting("position_frequencies", 10, "int", "sinusoidal encoding frequencies of the position", low=0),
    Setting("direction_frequencies", 4, "int", "sinusoidal encoding frequencies of the view direction", low=0),
    Setting("width", 256, "int", "hidden units a layer of the MLP", low=1),
    Setting("depth", 8, "int", "hidden layers of the MLP", low=1),
    Setting("skips", [4], "ints", "layers that see the encoded input again (one past the last is dropped)",
            low=0, items="layer indices"),
    Setting("density_activation", "relu", "str", "the density head's activation", choices=("relu", "softplus")),
    Setting("view_dependent", True, "bool", "colour depends on the view direction (false: diffuse)"),
    Setting("num_samples", 64, "int", "stratified samples a ray (fast: over the box-clipped interval)", low=1),
    Setting("num_fine_samples", 8, "int", "PDF samples a ray of the fine pass (the seeds': 128, with the coarse "
            "samples merged in)", low=1),
    Setting("coarse_width", None, "int", "hidden units a layer of the coarse pass's MLP, whose weights place "
            "the fine samples (null: half of width)", low=1, nullable=True, null="half of width"),
    Setting("coarse_depth", None, "int", "hidden layers of the coarse pass's MLP (null: half of depth)", low=1,
            nullable=True, null="half of depth"),
    Setting("merge_coarse_samples", False, "bool", "the fine pass evaluates the coarse samples too (the seeds' "
            "64 + 128; false: only its PDF samples, as behind a proposal network)"),
    Setting("background", None, "rgb", "the constant colour behind the scene", nullable=True),
    Setting("background_lr", 0.1, "float", "the background field's lr: its tables learn at a voxel grid's lr, "
            "not the network's", positive=True),
    # the sample filter (toolkit.occupancy.OccupancyGrid)
    Setting("occupancy", True, "bool", "skip empty space with an occupancy grid (false: the reference path, "
            "every sample on [near, far] evaluated)"),
    Setting("aabb", [-1.5, -1.5, -1.5, 1.5, 1.5, 1.5], "aabb", "the scene box (a dataset that knows its box sets it)"),
    Setting("field_extent", 1.5, "float", "the network sees the box centred, its largest half-width as this "
            "many units (1.5: Lego's box in world units), so a capture in metres looks like Lego", positive=True, nullable=True,
            null="world units"),
    Setting("occupancy_resolution", 64, "int", "occupancy grid cells a side", low=1, high=512),
    Setting("occupancy_alpha_threshold", 1e-3, "float", "a cell is occupied if one step through it is more "
            "opaque than this", low=0.0),
    Setting("occupancy_decay", 0.95, "float", "factor on the stored densities at each update (the moving maximum "
            "forgets slowly)", low=0.0, high=1.0),
    Setting("occupancy_update_every", 16, "int", "steps between occupancy updates", low=1),
    Setting("occupancy_warmup_steps", 128, "int", "steps during which the grid is refreshed 4x as often, without the "
            "moving maximum (empty space is found fast while the field changes fast)", low=0),
    Setting("occupancy_update_fraction", 0.125, "float", "share of the empty cells an update re-evaluates "
            "(all occupied ones are): a full refresh of an 8x256 MLP costs about a training step", low=0.0, high=1.0),
    Setting("early_stop_eps", 1e-4, "float", "samples behind which the transmittance is below this are not "
            "evaluated (early termination; 0: off)", low=0.0),
    Setting("early_stop_min_drop", 0.35, "float", "a pass skips its early-termination pre-pass for a while when it "
            "drops less than this share of samples (it costs more than it saves)", low=0.0, high=1.0),
    Setting("grad_chunk", 0, "int", "evaluate more samples than this under autograd in checkpointed chunks "
            "(bounds training memory; 0: never)", low=0),
    # the voxel field (preset fast)
    Setting("resolution", 192, "int", "grid vertices a side at the end of coarse-to-fine", low=1, high=512),
    Setting("sh_degree", 0, "int", "spherical-harmonic degree of the colour grid (0: diffuse)", low=0, high=2),
    Setting("view_sh_degree", 2, "int", "SH bands of the view grid, added once a ray at its mean depth "
            "(deferred, as SNeRG does; 0: diffuse)", low=0, high=2),
    Setting("view_resolution", 32, "int", "view grid vertices a side", low=2),
    Setting("view_lr_scale", 0.03, "float", "the view grid's lr relative to lr: higher, it learns direction "
            "where it should learn colour", positive=True),
    Setting("coarse_resolution", 85, "int", "grids start at this many vertices a side (0, or not below "
            "resolution: no coarse start)", low=0, high=512),
    Setting("upsample_steps", [150], "ints", "steps at which the grids grow towards resolution (coarse-to-fine, "
            "as DVGO and Plenoxels do; the vertex count grows geometrically over these and upsample_fractions)",
            low=1, items="distinct steps", distinct=True),
    Setting("upsample_fractions", [0.35], "floats", "shares of the run's budget (steps or minutes) at which the "
            "grids grow again, once the field has settled: the same point of a run on a slow machine and a fast "
            "one (85^3 -> 128^3 at step 150 -> 192^3 at 0.35)", positive=True, high=1.0, items="distinct shares",
            distinct=True),
    Setting("shrink_step", 600, "int", "step at which the box shrinks onto the occupied region, finer voxels "
            "once surfaces have settled (0: never)", low=0),
    Setting("shrink_alpha", 0.1, "float", "a cell is kept by the shrink if one voxel there is this opaque "
            "(haze stays out)", low=0.0, high=1.0),
    Setting("shrink_margin", 2, "int", "occupancy cells of padding around the shrunk box", low=0),
    Setting("box_density_scale", 75.0, "float", "density scale per box side: the same opacities whatever "
            "the scene's units", positive=True),
    Setting("box_initial_density", 0.03, "float", "initial density per box side", low=0.0),
    Setting("warmup_samples", 48, "int", "samples a ray while the occupancy grid warms up (0: num_samples)", low=0),
    Setting("sparsity_weight", 1e-2, "float", "weight of the mean opacity of the evaluated samples: without it "
            "haze in front of a black background keeps cells occupied", low=0.0),
    Setting("tv_weight", 0.0, "float", "total variation of the density table (smooths what few rays "
            "constrain: real captures)", low=0.0),
    Setting("tv_color_weight", 0.0, "float", "total variation of the colour table", low=0.0),
    Setting("tv_vertices", 65536, "int", "random vertices a step the total variation is taken over (0: all)", low=0),
    Setting("grid_lr_scale", 1.0, "float", "every table's lr relative to lr (a phone capture's npz asks for 0.3: "
            "its grids otherwise fit what differs from photo to photo)", positive=True),
    Setting("density_lr_scale", 3.0, "float", "the density table's lr relative to the others': the raw density "
            "starts far below surfaces and Adam moves it about one lr a step", positive=True),
    Setting("sparse_adam", False, "bool", "Adam moves only the table rows a step's samples touched"),
    # what lies outside the box (toolkit.fields.background_field), every preset
    Setting("background_model", "none", "str", "what lies outside the box: a colour, a colour by direction, the "
            "floor and a colour by direction, a contracted field, or that field ended by the floor (a capture's "
            "choice)", _B, choices=BACKGROUND_MODEL_CHOICES),
    Setting("background_resolution", [64, 128], "ints", "(H, W) of the map by direction", _B, low=2, length=2),
    Setting("ground_resolution", 256, "int", "the floor texture's side", _B, low=2),
    Setting("outer_resolution", 32, "int", "the contracted field's vertices a side: coarse on purpose, a fine "
            "one fits a room seen from few photos and mispredicts it from new places", _B, low=2),
    Setting("outer_samples", 16, "int", "samples a ray of the contracted field (as many as hold it: each costs step time)", _B, low=2),
    Setting("outer_contraction", 4.0, "float", "the contraction's unit, in box half-sides", _B, low=1.0),
    Setting("reflection_resolution", 16, "int", "side of the floor's reflection map (0: a matte floor)", _B, low=0),
    Setting("gloss_resolution", 16, "int", "side of the floor's gloss grid", _B, low=2),
    Setting("reflection_lr_scale", 0.3, "float", "the reflection map's lr relative to the background's", _B,
            positive=True),
    # read by the trainer (toolkit.pipelines.train_nerf)
    Setting("batch_rays", 4096, "int", "rays a step (with batch_samples: the most)", _T, low=1),
    Setting("batch_samples", 40960, "int", "with the sample filter, the field evaluations a step aims at: fewer "
            "rays while the grid holds most of the box (0: always batch_rays)", _T, low=0),
    Setting("lr", 5e-4, "float", "Adam's lr at the start", _T, positive=True),
    Setting("lr_final", 2.5e-4, "float", "the lr at the end of the run, decayed to exponentially (the MLP presets: 2x, "
            "as a 10x decay stalls a long run)", _T, positive=True),
)
#: every model-config setting, by name
SETTINGS: dict[str, Setting] = {s.name: s for s in _DECLARED}

_MLP = ("position_frequencies", "direction_frequencies", "width", "depth", "skips", "density_activation",
        "view_dependent", "num_samples", "background", *(s.name for s in _DECLARED if s.group == _B), "background_lr",
        "occupancy", "aabb", "field_extent", "occupancy_resolution", "occupancy_alpha_threshold", "occupancy_decay",
        "occupancy_update_every", "occupancy_warmup_steps", "occupancy_update_fraction", "early_stop_eps",
        "early_stop_min_drop", "grad_chunk", "batch_rays", "batch_samples", "lr", "lr_final")
_VOXEL = ("aabb", "resolution", "sh_degree", "view_sh_degree", "view_resolution", "view_lr_scale", "coarse_resolution",
          "upsample_steps", "upsample_fractions", "shrink_step", "shrink_alpha", "shrink_margin", "box_density_scale", "box_initial_density",
          "num_samples", "occupancy_resolution", "occupancy_alpha_threshold", "occupancy_decay", "occupancy_update_every",
          "occupancy_warmup_steps", "warmup_samples", "sparsity_weight", "tv_weight", "tv_color_weight", "tv_vertices",
          "early_stop_eps", "background", *(s.name for s in _DECLARED if s.group == _B), "batch_rays", "lr", "lr_final",
          "grid_lr_scale", "density_lr_scale", "sparse_adam")
#: per preset: its settings in config order, and the defaults it sets otherwise than the declaration.
#: hierarchical sizes its batch by both passes' evaluations, as vanilla does (a fixed 4096-ray batch
#: before the grid is carved is ~10^6 evaluations a step: benchmarks/results/mlp_first_minutes.md),
#: and evaluates in checkpointed chunks to bound its memory
PRESETS: dict[str, tuple[tuple, dict]] = {
    "vanilla": (_MLP, {}),
    "hierarchical": (_MLP + ("num_fine_samples", "coarse_width", "coarse_depth",
                                   "merge_coarse_samples"), {"grad_chunk": 131072}),
    "fast": (_VOXEL, {"num_samples": 192, "occupancy_warmup_steps": 64, "lr": 0.1, "lr_final": 0.01}),
}


def preset_defaults(name: str) -> dict:
    """The default config of preset ``name`` (a fresh dict, in the preset's order).

    Example:
        >>> list(preset_defaults("hierarchical"))[-4], preset_defaults("hierarchical")["grad_chunk"]
        ('num_fine_samples', 131072)
    """
    names, overrides = PRESETS[name]
    return {k: copy.deepcopy(overrides.get(k, SETTINGS[k].default)) for k in names}


NERF_DEFAULTS = preset_defaults("vanilla")
VOXEL_DEFAULTS = preset_defaults("fast")
#: the background settings every preset takes (:func:`toolkit.fields.background_field` reads them)
BACKGROUND_DEFAULTS = {s.name: copy.deepcopy(s.default) for s in _DECLARED if s.group == _B}

#: The camera optimiser's settings (``--pose-*``; :func:`toolkit.pipelines.camera_refine.make_camera_correction`),
#: chosen on Lego and the generated scene (the tables are in ``docs/pose_refinement.md``)
POSE_SETTINGS: dict[str, Setting] = {s.name: s for s in (
    Setting("lr", 1e-3, "float", "Adam lr of the se(3) tangents (radians and translation-scale units a step), "
            "decayed to lr_final like the field's", "pose", positive=True),
    Setting("lr_final", 1e-4, "float", "the camera lr at the end of the run", "pose", positive=True),
    Setting("warmup_steps", 100, "int", "the camera lr ramps up from 0 over these steps, so the field first fits "
            "something to align to", "pose", low=0),
    Setting("weight", 0.0, "float", "weight of the regulariser mean |correction|^2", "pose", low=0.0),
    Setting("pivot", "scene", "str", "turn each camera about the point of its axis nearest the scene centre, or "
            "its own centre", "pose", choices=("scene", "camera")),
    Setting("zero_mean", False, "bool", "remove the motion all frames' corrections share after each step", "pose"),
)}
POSE_DEFAULTS = {k: s.default for k, s in POSE_SETTINGS.items()}

#: the numeric ranges ``--set`` checks, as ``(type, low, high)``; and the settings that must be > 0
SETTING_RANGES = {s.name: (int if s.kind == "int" else float, s.low, s.high)
                  for s in _DECLARED if s.kind in ("int", "float") and s.low is not None}
POSITIVE_SETTINGS = tuple(s.name for s in _DECLARED if s.positive)


def starts_coarse(cfg: dict) -> bool:
    """Whether a config's grids start at ``coarse_resolution^3`` vertices: it is set and below ``resolution``'s count.

    Example:
        >>> starts_coarse({"coarse_resolution": 64, "resolution": 128}), starts_coarse({"coarse_resolution": 128, "resolution": [64, 64, 512]})
        (True, False)
    """
    coarse, res = cfg.get("coarse_resolution") or 0, cfg["resolution"]
    return bool(coarse) and coarse ** 3 < (res ** 3 if isinstance(res, int) else math.prod(res))


def check_setting(name: str, value, default=None, where: str = "--set ") -> None:
    """Raise :class:`~toolkit.errors.ToolkitError` unless ``value`` is allowed for setting ``name``.

    A name the table does not declare (a registered preset's own setting) must have the type of its
    ``default`` (an int where the default is a float is fine; ``None``: anything). ``where`` begins
    the message: ``"--set "`` for the command line, ``"checkpoint.pt: config "`` for a stored config.

    Example:
        >>> check_setting("width", 16)
        >>> check_setting("occupancy_decay", 1.5)
        Traceback (most recent call last):
        ...
        toolkit.errors.ToolkitError: --set occupancy_decay must be a number >= 0 and <= 1.0, got 1.5
        >>> check_setting("width", -1, where="c.pt: config ")
        Traceback (most recent call last):
        ...
        toolkit.errors.ToolkitError: c.pt: config width must be an integer >= 1, got -1
    """
    setting = SETTINGS.get(name)
    if setting is not None:
        expected = setting.check(value)
        if expected is not None:
            raise ToolkitError(f"{where}{name} must be {expected}, got {value!r}")
        return
    d = default
    if d is not None and not (isinstance(value, type(d)) or (isinstance(d, float) and isinstance(value, int))) \
            or (isinstance(d, int) and isinstance(value, bool) and not isinstance(d, bool)):
        raise ToolkitError(f"{where}{name} must be {type(d).__name__} like its default {d!r}, got {value!r}")


def check_lr_pair(cfg: dict, where: str = "--set ") -> None:
    """Refuse a config whose ``lr_final`` lies above its ``lr``: the learning rate decays from ``lr``
    to ``lr_final``, so the pair is checked as resolved (a value given, the other the preset's default).

    Example:
        >>> check_lr_pair({"lr": 1e-3, "lr_final": 1e-4})
        >>> check_lr_pair({"lr": 1e-4, "lr_final": 2.5e-4})
        Traceback (most recent call last):
        ...
        toolkit.errors.ToolkitError: --set lr_final=0.00025 lies above lr=0.0001: the learning rate decays from lr to lr_final (--lr, --lr-final; one not given is the preset's default); give lr_final <= lr
    """
    lr, final = cfg.get("lr"), cfg.get("lr_final")
    if _number(lr) and _number(final) and final > lr:
        raise ToolkitError(f"{where}lr_final={final:g} lies above lr={lr:g}: the learning rate decays from lr to "
                           "lr_final (--lr, --lr-final; one not given is the preset's default); give lr_final <= lr")


def resolve_lr_pair(given: dict, defaults: dict, lr: str = "lr", final: str = "lr_final") -> dict:
    """``given`` with its final rate filled in where only the starting rate was given and the default
    final rate lies above it: the default yields to the value the user gave (a constant rate), so
    ``--lr 1e-4`` alone trains; two values both given are left for :func:`check_lr_pair` to judge.

    Example:
        >>> resolve_lr_pair({"lr": 1e-4}, {"lr": 5e-4, "lr_final": 2.5e-4})
        {'lr': 0.0001, 'lr_final': 0.0001}
        >>> resolve_lr_pair({"lr": 1e-3}, {"lr": 5e-4, "lr_final": 2.5e-4})
        {'lr': 0.001}
    """
    start, default_final = given.get(lr), defaults.get(final)
    if final not in given and _number(start) and _number(default_final) and default_final > start:
        return dict(given, **{final: start})
    return given


def validate_config(cfg: dict, defaults: Optional[dict] = None, build: Optional[Callable[[dict], Any]] = None,
                    where: str = "--set ") -> dict:
    """Check a model config's values (from ``--set`` and the flags, or a checkpoint's) before any
    work: each setting against its declaration (:func:`check_setting`), then what no one setting
    tells (the coarse grid that never grows, :func:`check_lr_pair`).

    Args:
        cfg: a full config (``{"model": name, **settings}``).
        defaults: the preset's defaults (for settings the table does not declare; default: the
            built-in preset's).
        build: optionally, a builder whose ``ValueError``/``TypeError``/``KeyError`` is reported too
            (the constructors' own checks: :func:`toolkit.pipelines.commands.validate_config` builds
            the MLP presets, which are cheap to build).
        where: what the messages begin with (:func:`check_setting`).

    Raises:
        ToolkitError: naming the setting, its value and what was expected.

    Example:
        >>> validate_config(dict(preset_defaults("vanilla"), model="vanilla", width=16))["width"]
        16
        >>> validate_config(dict(preset_defaults("fast"), model="fast", upsample_steps=[], upsample_fractions=[]))
        Traceback (most recent call last):
        ...
        toolkit.errors.ToolkitError: --set upsample_steps=[] and upsample_fractions=[] need coarse_resolution=0 too (a coarse grid that never grows)
    """
    if defaults is None:
        defaults = preset_defaults(cfg["model"]) if cfg.get("model") in PRESETS else {}
    for k, v in cfg.items():
        if k == "model":
            continue
        check_setting(k, v, defaults.get(k), where)
        if k == "upsample_steps" and not v and not cfg.get("upsample_fractions") and starts_coarse(cfg):
            raise ToolkitError(f"{where}upsample_steps=[] and upsample_fractions=[] need coarse_resolution=0 too "
                               "(a coarse grid that never grows)")
    check_lr_pair(cfg, where)
    if build is not None:
        try:
            build(cfg)
        except (ValueError, TypeError, KeyError) as e:
            raise ToolkitError(f"{where.rstrip()}: {e}") from None
    return cfg


def _group_of(name: str) -> str:
    return SETTINGS[name].group if name in SETTINGS else "model"


def trainer_settings(cfg: dict) -> dict:
    """The settings of a flat config that the trainer reads (group ``trainer``: batch size, learning rates).

    Example:
        >>> trainer_settings(dict(preset_defaults("fast"), model="fast"))
        {'batch_rays': 4096, 'lr': 0.1, 'lr_final': 0.01}
    """
    return {k: v for k, v in cfg.items() if k != "model" and _group_of(k) == "trainer"}


def model_settings(cfg: dict) -> dict:
    """The rest of a flat config: the ``model`` key and the settings the preset's builder reads
    (groups ``model`` and ``background``). The MLP builders also read ``lr`` (the background
    field's lr is ``background_lr`` relative to it), which :func:`toolkit.models.model_config` fills in.

    Example:
        >>> sorted(model_settings({"model": "vanilla", "width": 16, "background_model": "room", "lr": 1e-3}))
        ['background_model', 'model', 'width']
    """
    return {k: v for k, v in cfg.items() if k == "model" or _group_of(k) != "trainer"}


def _plain(value) -> str:
    return json.dumps(value)


def _defaults_text(name: str, presets: tuple) -> str:
    """A setting's defaults over ``presets``: ``"64"``, or ``"64 (vanilla, hierarchical), 192 (fast)"``."""
    by_value: dict[str, list] = {}
    for p in presets:
        if name in PRESETS[p][0]:
            by_value.setdefault(_plain(preset_defaults(p)[name]), []).append(p)
    if len(by_value) == 1 and sum(map(len, by_value.values())) == len(presets):
        return next(iter(by_value))
    return ", ".join(f"{v} ({', '.join(ps)})" for v, ps in by_value.items())


def _help_groups() -> list[tuple[str, list]]:
    return [(g, [s for s in _DECLARED if s.group == g]) for g in GROUPS if g != "pose"]


def settings_help(width: int = 100) -> str:
    """``toolkit train --help``'s list of the ``--set`` settings, grouped model / background / trainer.

    Example:
        >>> text = settings_help()
        >>> "trainer settings" in text and "  batch_rays = 4096" in text
        True
    """
    import textwrap

    presets = tuple(PRESETS)
    lines = [f"settings (--set KEY=VALUE, values in JSON; defaults of {', '.join(presets)}; docs/settings.md):"]
    for group, settings in _help_groups():
        lines += ["", f"{group} settings:"]
        for s in settings:
            lines.append(f"  {s.name} = {_defaults_text(s.name, presets)}  [{s.values()}]")
            lines += textwrap.wrap(s.doc, width, initial_indent=" " * 6, subsequent_indent=" " * 6)
    return "\n".join(lines)


def _row(cells) -> str:
    return "| " + " | ".join(str(c).replace("|", "\\|") for c in cells) + " |"


def markdown_table() -> str:
    """The text of ``docs/settings.md``: every setting, one table a group (a test keeps the file equal to it).

    Example:
        >>> markdown_table().splitlines()[0]
        '# Settings'
    """
    presets = tuple(PRESETS)
    out = ["# Settings", "", "<!-- generated by toolkit.settings.markdown_table(): edit toolkit/settings.py, then",
           "     python -c 'import toolkit.settings as s; open(\"docs/settings.md\", \"w\").write(s.markdown_table())' -->",
           "", "A model config is one flat dict: `toolkit train --set KEY=VALUE` (values in JSON) sets any of these,",
           "and a checkpoint stores them all. The groups say who reads a setting: the model's builder (`model`,",
           "`background`) or the trainer (`trainer`). A dash: the preset has no such setting. The measurements",
           "behind the defaults are in [performance.md](performance.md), [capture.md](capture.md) and",
           "`benchmarks/results/`."]
    for group, settings in _help_groups():
        out += ["", f"## {group}", "", _row(("setting", *presets, "values", "what it does")),
                _row(("---",) * (len(presets) + 3))]
        for s in settings:
            cells = [_plain(preset_defaults(p)[s.name]) if s.name in PRESETS[p][0] else "-" for p in presets]
            out.append(_row((f"`{s.name}`", *(f"`{c}`" if c != "-" else c for c in cells), s.values(), s.doc)))
    out += ["", "## pose", "", "The camera optimiser's (`toolkit train --refine-poses`, flags `--pose-*`; "
            "[pose_refinement.md](pose_refinement.md)).", "", _row(("setting", "flag", "default", "values", "what it does")),
            _row(("---",) * 5)]
    for s in POSE_SETTINGS.values():
        flag = "--pose-" + s.name.replace("_", "-")
        out.append(_row((f"`{s.name}`", f"`{flag}`", f"`{_plain(s.default)}`", s.values(), s.doc)))
    return "\n".join(out) + "\n"
