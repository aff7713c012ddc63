"""The model registry: preset name -> (default config, builder), and models rebuilt from plain config.

Models are described by a plain ``dict`` with a ``"model"`` key (:func:`build_model`), so a
checkpoint holds tensors and plain config only. The built-in presets are imported here explicitly
(:data:`~toolkit.models.mlp.MLP_PRESETS`: ``vanilla``, ``hierarchical``;
:data:`~toolkit.models.voxel.VOXEL_PRESETS`: ``fast``): a preset module that fails to import raises
its own error. Your own presets join with :func:`register_model`.
"""

from __future__ import annotations

import copy
from typing import Callable, Optional

from torch import nn

from .mlp import HIERARCHICAL_LEGACY_SETTINGS, MLP_LEGACY_SETTINGS, MLP_PRESETS
from .voxel import VOXEL_PRESETS

__all__ = ["MODEL_PRESETS", "register_model", "model_config", "build_model", "stored_config"]

MODEL_PRESETS: dict[str, tuple[dict, Callable[[dict], nn.Module]]] = {**MLP_PRESETS, **VOXEL_PRESETS}
# per preset: settings added after checkpoints of it were written, and the value their absence means
# (every preset's room outside the box: the contraction's unit was the box before it was a setting,
# and the floor was matte before it reflected; the fast model was diffuse before its view grid,
# and its grids grew only at upsample_steps before upsample_fractions)
_BACKGROUND_LEGACY = {"outer_contraction": 1.0, "reflection_resolution": 0}
LEGACY_SETTINGS: dict[str, dict] = {"vanilla": {**MLP_LEGACY_SETTINGS, **_BACKGROUND_LEGACY},
                                    "hierarchical": {**MLP_LEGACY_SETTINGS, **_BACKGROUND_LEGACY,
                                                     **HIERARCHICAL_LEGACY_SETTINGS},
                                    "fast": {**_BACKGROUND_LEGACY, "view_sh_degree": 0, "upsample_fractions": []}}


def stored_config(config: dict, state: Optional[dict] = None) -> dict:
    """A model config read back from a checkpoint, with the settings it predates set as the old model had them.

    A checkpoint holds the full config of its day. A setting added to the preset later (the MLP
    presets' ``occupancy``) takes the value that rebuilds the model the checkpoint was trained as,
    not the new default, so old checkpoints still load and render as they did. Given the
    checkpoint's ``state`` (its model state dict), ``occupancy`` is read from it (whether it holds
    a sample filter's buffers); without it, the absence means the reference path.

    Example:
        >>> stored_config({"model": "vanilla", "width": 8})["occupancy"], stored_config({"model": "vanilla", "occupancy": True})["occupancy"]
        (False, True)
        >>> stored_config({"model": "vanilla"}, {"sample_filter.occupied": None})["occupancy"]
        True
        >>> stored_config({"model": "fast", "background_model": "room"})["outer_contraction"]
        1.0
        >>> stored_config({"model": "hierarchical", "width": 64})["coarse_width"]
        64
    """
    if not isinstance(config, dict):
        return config
    legacy = dict(LEGACY_SETTINGS.get(config.get("model"), {}))
    if "occupancy" in legacy and isinstance(state, dict):
        legacy["occupancy"] = any(str(k).startswith("sample_filter.") for k in state)
    return {**{k: v(config) if callable(v) else v for k, v in legacy.items() if k not in config}, **config}


def register_model(name: str, defaults: dict, builder: Callable[[dict], nn.Module]) -> None:
    """Register a model preset: ``defaults`` (plain config) and ``builder(config) -> Model``.

    Example:
        >>> defaults, builder = MODEL_PRESETS["vanilla"]
        >>> register_model("vanilla_small", dict(defaults, width=32, depth=2, skips=[]), builder)
        >>> build_model({"model": "vanilla_small"}).field.trunk.layers[0].out_features
        32
    """
    MODEL_PRESETS[name] = (dict(defaults), builder)


def model_config(name: str, **overrides) -> dict:
    """The full config of preset ``name`` with ``overrides`` applied (unknown keys are an error).

    Example:
        >>> model_config("vanilla", width=128)["width"], model_config("hierarchical")["num_fine_samples"]
        (128, 8)
    """
    if name not in MODEL_PRESETS:
        raise ValueError(f"unknown model {name!r}; choose from {sorted(MODEL_PRESETS)}")
    defaults = MODEL_PRESETS[name][0]
    unknown = set(overrides) - set(defaults) - {"model"}
    if unknown:
        raise ValueError(f"unknown settings for model {name!r}: {sorted(unknown)}")
    cfg = copy.deepcopy(defaults)
    cfg.update({k: v for k, v in overrides.items() if k != "model"})
    cfg["model"] = name
    return cfg


def build_model(config: dict) -> nn.Module:
    """Build a model from a plain config dict with a ``"model"`` key (missing keys take the preset's defaults).

    Example:
        >>> model = build_model({"model": "hierarchical", "width": 16, "depth": 2, "num_samples": 8, "num_fine_samples": 8})
        >>> type(model).__name__, model.fine_field is not None
        ('RadianceFieldModel', True)
    """
    if not isinstance(config, dict) or "model" not in config:
        raise ValueError("config must be a dict with a 'model' key")
    cfg = model_config(config["model"], **{k: v for k, v in config.items() if k != "model"})
    return MODEL_PRESETS[cfg["model"]][1](cfg)
