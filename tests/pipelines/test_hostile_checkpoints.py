"""Hostile checkpoints and command lines that used to be silently wrong.

A checkpoint is checked on load as strictly as ``--set``: its config against the setting table, its
scene as a dataset's, every weight finite, a state dict that does not fit its model named tensor by
tensor. The crafted checkpoints are copies of one real tiny run, each with one thing broken. The
table drives ``render``, ``eval``, ``export`` and ``train --resume`` in-process, as
``test_hostile_input.py`` does: exit 2, one ``error:`` line holding the words, no traceback, nothing
on stdout, the fixture folder byte-identical, nothing created. Then the command-line cases (``--set``
given twice, ``model`` inside ``--set``, ``lr_final`` above ``lr``) and eval's strict JSON.
"""

from __future__ import annotations

import csv
import json
import shutil
from pathlib import Path

import numpy as np
import pytest
import torch

from toolkit.checkpoints import save_checkpoint
from toolkit.data import load_dataset
from toolkit.errors import ToolkitError
from toolkit.models.base import Model
from toolkit.pipelines import evaluate
from toolkit.pipelines.render import model_from_checkpoint

from hostile_fixtures import TINY, assert_refused, good_dataset_and_run, run_cli

NAN_AT = "field.density_head.weight"
INF_AT = "field.trunk.layers.0.weight"


def _craft(folder: Path, ck: dict, name: str, **changes) -> None:
    """A copy of the real checkpoint ``ck`` with ``changes`` applied, saved as ``folder/<name>.pt``."""
    payload = {k: v for k, v in ck.items() if k not in ("format", "version")}
    payload.update(changes)
    save_checkpoint(folder / f"{name}.pt", payload)


def _weights(ck: dict, edits: dict) -> dict:
    """The model state of ``ck`` with tensors replaced (a value) or removed (``None``)."""
    state = dict(ck["model"])
    for key, value in edits.items():
        if value is None:
            del state[key]
        else:
            state[key] = value
    return state


def _poisoned(t: torch.Tensor, value: float) -> torch.Tensor:
    t = t.clone()
    t.view(-1)[0] = value
    return t


@pytest.fixture(scope="module")
def G(tmp_path_factory):
    """A tiny trained run, checkpoints crafted from it, run folders holding them, an exactly matching dataset."""
    g = tmp_path_factory.mktemp("ckpt_fixtures")
    good_dataset_and_run(g)
    ck = torch.load(g / "run" / "checkpoint.pt", weights_only=True)
    c = g / "ckpt"
    c.mkdir()
    nan, inf = _poisoned(ck["model"][NAN_AT], float("nan")), _poisoned(ck["model"][INF_AT], float("inf"))
    _craft(c, ck, "nan", model=_weights(ck, {NAN_AT: nan}))
    _craft(c, ck, "inf", model=_weights(ck, {INF_AT: inf}))
    _craft(c, ck, "width_neg", config=dict(ck["config"], width=-1))
    _craft(c, ck, "unknown_setting", config=dict(ck["config"], wdith=16))
    _craft(c, ck, "model_unknown", config=dict(ck["config"], model="nope"))
    _craft(c, ck, "lr_pair", config=dict(ck["config"], lr=1e-4, lr_final=1e-2))
    _craft(c, ck, "shape", model=_weights(ck, {INF_AT: torch.zeros(3, 3)}))
    _craft(c, ck, "missing", model=_weights(ck, {INF_AT: None}))
    _craft(c, ck, "extra", model=_weights(ck, {"field.extra.weight": torch.zeros(2)}))
    K = ck["scene"]["K"].clone()
    K[0, 0] = -K[0, 0]
    _craft(c, ck, "focal_neg", scene=dict(ck["scene"], K=K))
    _craft(c, ck, "near_far", scene=dict(ck["scene"], near=6.0, far=2.0))
    _craft(c, ck, "box_flat", scene=dict(ck["scene"], aabb=[0, 0, 0, 0, 1, 1]))
    c2ws = ck["scene"]["train_c2ws"].clone()
    c2ws[0, :3, :3] *= 2.0
    _craft(c, ck, "pose_scaled", scene=dict(ck["scene"], train_c2ws=c2ws))
    for name in ("nan", "shape"):  # run folders whose checkpoint a resume would continue from
        shutil.copytree(g / "run", g / f"run_{name}")
        shutil.copy(c / f"{name}.pt", g / f"run_{name}" / "checkpoint.pt")
    # the val view replaced by the model's own render of it: PSNR of an exact match
    model, _ = model_from_checkpoint(g / "run" / "checkpoint.pt")
    ds = load_dataset(g / "good.npz")
    with torch.no_grad():
        rgb = model.render_image(ds.val.cameras, 0, ds.near, ds.far, ("rgb",))["rgb"]
    with np.load(g / "good.npz") as z:
        arrays = {k: z[k] for k in z.files}
    np.savez(g / "exact.npz", **dict(arrays, images_val=rgb.numpy().astype(np.float32)[None]))
    return g


# ------------------------------------------------------------------------------------- the table
# each crafted checkpoint: (name, the words of its one error line)
CRAFTED = [
    ("nan", [f"model weight '{NAN_AT}' holds NaN"]),
    ("inf", [f"model weight '{INF_AT}' holds inf"]),
    ("width_neg", ["config width must be an integer >= 1, got -1"]),
    ("unknown_setting", ["config holds settings", "'wdith'"]),
    ("model_unknown", ["config model 'nope' is not a known model", "vanilla"]),
    ("lr_pair", ["config lr_final=0.01 lies above lr=0.0001"]),
    ("shape", [f"'{INF_AT}' is (3, 3) in the checkpoint but (16, 63) in the model"]),
    ("missing", ["do not fit its model", f"missing '{INF_AT}'"]),
    ("extra", ["do not fit its model", "unexpected 'field.extra.weight'"]),
    ("focal_neg", ["scene K: focal lengths fx, fy must be positive"]),
    ("near_far", ["scene needs 0 <= near < far, got near=6, far=2"]),
    ("box_flat", ["scene aabb must be 6 finite numbers", "max > min"]),
    ("pose_scaled", ["scene train_c2ws", "not a rigid transform"]),
]
RENDER = ["render", "{G}/ckpt/{name}.pt", "--out", "{T}/r", "--frames", "2", "--quiet"]
EVAL = ["eval", "{G}/ckpt/{name}.pt", "--data", "{G}/good.npz"]
TRAIN = ["train", "{G}/good.npz", "--out", "{T}/o", "--steps", "1"]
CASES = [
    *[(f"render-{n}", [a.replace("{name}", n) for a in RENDER], [f"{n}.pt", *w]) for n, w in CRAFTED],
    *[(f"eval-{n}", [a.replace("{name}", n) for a in EVAL], [f"{n}.pt", *w]) for n, w in CRAFTED],
    ("export-mesh-nan", ["export", "mesh", "{G}/ckpt/nan.pt", "--out", "{T}/m.ply", "--resolution", "8"], ["nan.pt", "holds NaN"]),
    ("export-points-shape", ["export", "points", "{G}/ckpt/shape.pt", "--out", "{T}/p.ply"], ["shape.pt", "(3, 3) in the checkpoint"]),
    ("export-cameras-focal-neg", ["export", "cameras", "{G}/ckpt/focal_neg.pt", "--out", "{T}/c.ply", "--no-images"], ["focal_neg.pt", "scene K: focal lengths"]),
    ("resume-nan", ["train", "{G}/good.npz", "--out", "{G}/run_nan", "--resume", "--steps", "4", *TINY], ["run_nan/checkpoint.pt", f"'{NAN_AT}' holds NaN"]),
    ("resume-shape", ["train", "{G}/good.npz", "--out", "{G}/run_shape", "--resume", "--steps", "4", *TINY], ["run_shape/checkpoint.pt", "in the model"]),
    # command lines that trained something other than what they said
    ("set-twice-two-values", [*TRAIN, *TINY, "--set", "width=32"], ["--set width is given twice, as 16 and as 32"]),
    ("flag-and-set-disagree", [*TRAIN, "--width", "32", *TINY], ["--width 32 and --set width=16 disagree"]),
    ("set-model", [*TRAIN, "--model", "vanilla", *TINY, "--set", "model=fast"], ["--set model=fast is not a setting", "--model fast"]),
    ("lr-final-above-lr", [*TRAIN, "--lr", "1e-4", "--lr-final", "1e-2", *TINY], ["lr_final=0.01 lies above lr=0.0001"]),
    ("set-lr-final-above-default-lr", [*TRAIN, "--set", "lr_final=1e-3", *TINY[1:]], ["lr_final=0.001 lies above lr=0.0005", "default"]),
    ("pose-lr-final-above-pose-lr", [*TRAIN, "--refine-poses", "--pose-lr-final", "1e-2", *TINY], ["--pose-lr-final 0.01 lies above --pose-lr 0.001"]),
]


@pytest.mark.parametrize("argv, words", [pytest.param(a, w, id=i) for i, a, w in CASES])
def test_bad_checkpoint_or_command_line_gets_one_line_and_changes_nothing(G, tmp_path, monkeypatch, capsys, argv, words):
    assert_refused(G, argv, words, tmp_path, monkeypatch, capsys, "{G}")


def test_the_checkpoint_the_crafted_ones_come_from_renders_and_evaluates(G, tmp_path, capsys):
    rc, _, err = run_cli(["render", G / "run" / "checkpoint.pt", "--out", tmp_path / "r", "--frames", "2", "--quiet"], capsys)
    assert rc == 0, err
    rc, out, err = run_cli(["eval", G / "run" / "checkpoint.pt", "--data", G / "good.npz"], capsys)
    assert rc == 0 and json.loads(out)["num_images"] == 1, err


def test_a_checkpoint_with_nan_weights_never_reaches_a_render(G, monkeypatch, capsys):
    calls = []
    monkeypatch.setattr(Model, "render_image", lambda self, *a, **k: calls.append(a))
    for argv in (["eval", G / "ckpt" / "nan.pt", "--data", G / "good.npz"], ["render", G / "ckpt" / "nan.pt", "--out", G / "never"]):
        rc, _, err = run_cli(argv, capsys)
        assert rc == 2 and "holds NaN" in err[0]
    assert calls == [] and not (G / "never").exists()


# ------------------------------------------------------------------------------------- command lines
def test_every_set_list_applies(G, tmp_path, capsys):
    argv = ["train", G / "good.npz", "--out", tmp_path / "o", "--steps", "1", "--quiet",
            "--set", "width=16", "depth=2", "--set", "num_samples=8", "--set", "batch_rays=64", "width=16"]
    rc, _, err = run_cli(argv, capsys)
    assert rc == 0, err
    cfg = torch.load(tmp_path / "o" / "checkpoint.pt", weights_only=True)["config"]
    assert (cfg["model"], cfg["width"], cfg["depth"], cfg["num_samples"], cfg["batch_rays"]) == ("vanilla", 16, 2, 8, 64)


def test_lr_final_equal_to_lr_is_a_constant_rate_and_accepted(G, tmp_path, capsys):
    rc, _, err = run_cli(["train", G / "good.npz", "--out", tmp_path / "o", "--steps", "1", "--lr", "1e-3", "--lr-final", "1e-3",
                          *TINY], capsys)
    assert rc == 0, err


def test_lr_alone_below_the_default_final_rate_trains_at_that_rate(G, tmp_path, capsys):
    """The preset's default lr_final (above 1e-4) yields to the lr the user gave: a constant rate."""
    rc, _, err = run_cli(["train", G / "good.npz", "--out", tmp_path / "o", "--steps", "2", "--log-every", "1", "--lr", "1e-4",
                          *TINY], capsys)
    assert rc == 0, err
    cfg = torch.load(tmp_path / "o" / "checkpoint.pt", weights_only=True)["config"]
    assert cfg["lr"] == cfg["lr_final"] == 1e-4
    with open(tmp_path / "o" / "metrics.csv") as fh:
        assert {float(r["lr"]) for r in csv.DictReader(fh)} == {1e-4}


# ------------------------------------------------------------------------------------- eval's stdout
def _strict_json(text: str) -> dict:
    def refuse(constant):
        raise ValueError(f"not JSON: {constant}")

    return json.loads(text, parse_constant=refuse)


def test_eval_of_an_exact_match_prints_strict_json_at_the_cap(G, capsys):
    rc, out, err = run_cli(["eval", G / "run" / "checkpoint.pt", "--data", G / "exact.npz"], capsys)
    assert rc == 0, err
    report = _strict_json(out)
    assert report["psnr_per_image"] == [evaluate.PSNR_CAP_DB] and report["psnr"] == report["psnr_cap_db"] == evaluate.PSNR_CAP_DB


def test_eval_of_a_model_that_renders_nan_is_one_error_line(G, monkeypatch, capsys):
    def nan_render(self, cameras, index, near, far, outputs=("rgb",), *a, **k):
        return {"rgb": torch.full((cameras.height, cameras.width, 3), float("nan"))}

    monkeypatch.setattr(Model, "render_image", nan_render)
    rc, out, err = run_cli(["eval", G / "run" / "checkpoint.pt", "--data", G / "good.npz"], capsys)
    assert rc == 2 and out == ""
    assert len(err) == 1 and "view 0 of the 'val' split: the model renders NaN or inf" in err[0], err


def test_capped_psnr():
    img = torch.full((4, 4, 3), 0.25)
    assert evaluate.capped_psnr(img, img) == evaluate.PSNR_CAP_DB
    assert evaluate.capped_psnr(img, img + 0.1) == pytest.approx(20.0)
    with pytest.raises(ToolkitError, match="renders NaN or inf"):
        evaluate.capped_psnr(torch.full((4, 4, 3), float("inf")), img)
