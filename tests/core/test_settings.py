"""toolkit.settings: one declaration per setting, and what is derived from it."""

from __future__ import annotations

from pathlib import Path

import pytest

from toolkit import settings
from toolkit.errors import ToolkitError

DOCS = Path(__file__).resolve().parents[2] / "docs" / "settings.md"


def test_the_docs_table_is_the_generated_one():
    # regenerate with: python -c 'import toolkit.settings as s; open("docs/settings.md", "w").write(s.markdown_table())'
    assert DOCS.read_text(encoding="utf-8") == settings.markdown_table()


def test_every_preset_setting_is_declared_once_with_a_doc_and_a_known_group():
    for name, (names, overrides) in settings.PRESETS.items():
        assert len(set(names)) == len(names), name
        assert set(overrides) <= set(names), name
        assert all(settings.SETTINGS[k].doc and settings.SETTINGS[k].group in settings.GROUPS for k in names)
    used = {k for names, _ in settings.PRESETS.values() for k in names}
    assert used == set(settings.SETTINGS)


def test_the_defaults_pass_their_own_checks():
    for name in settings.PRESETS:
        cfg = dict(settings.preset_defaults(name), model=name)
        assert settings.validate_config(cfg) is cfg
    for s in settings.POSE_SETTINGS.values():
        assert s.check(s.default) is None, s.name


def test_the_background_choices_are_the_fields_background_models():
    from toolkit.fields import BACKGROUND_MODELS

    assert settings.BACKGROUND_MODEL_CHOICES == BACKGROUND_MODELS


def test_a_flat_config_splits_into_model_and_trainer_settings():
    cfg = dict(settings.preset_defaults("vanilla"), model="vanilla")
    model, trainer = settings.model_settings(cfg), settings.trainer_settings(cfg)
    assert sorted(trainer) == ["batch_rays", "batch_samples", "lr", "lr_final"]
    assert model["model"] == "vanilla" and not set(model) & set(trainer)
    assert {**model, **trainer} == cfg


@pytest.mark.parametrize("name, value, message", [
    ("width", 0, "--set width must be an integer >= 1, got 0"),
    ("lr", "fast", "--set lr must be a positive number, got 'fast'"),
    ("field_extent", True, "--set field_extent must be a positive number or null (world units), got True"),
    ("background", [2, 0, 0], "--set background must be [r, g, b] in [0, 1] or null, got [2, 0, 0]"),
    ("skips", [-1], "--set skips must be a list of layer indices (integers >= 0), got [-1]"),
    ("upsample_steps", [5, 5], "--set upsample_steps must be a list of distinct steps (integers >= 1), got [5, 5]"),
    ("background_model", "sky", "--set background_model must be one of none, directional, ground, contracted, room"),
    ("aabb", [1, 1, 1, 0, 0, 0], "--set aabb must be 6 finite numbers"),
])
def test_a_bad_value_names_the_setting_and_what_it_must_be(name, value, message):
    with pytest.raises(ToolkitError) as err:
        settings.check_setting(name, value)
    assert str(err.value).startswith(message)


def test_train_help_lists_the_settings_by_group():
    from toolkit.cli import build_parser

    text = build_parser()._subparsers._group_actions[0].choices["train"].format_help()
    model, trainer = text.index("model settings:"), text.index("trainer settings:")
    assert model < text.index("  width = 256") < trainer < text.index("  batch_rays = 4096")
    assert all(f"  {k} = " in text for k in settings.SETTINGS)
