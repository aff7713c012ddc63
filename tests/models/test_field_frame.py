"""The MLP presets' network frame (``field_extent``): a scene of any size looks to the network like Lego's."""

from __future__ import annotations

import pytest
import torch
from torch.nn import functional as F

from toolkit.fields import NeRFField, field_frame
from toolkit.models import build_model, stored_config
from toolkit.rays import RayBundle

TINY = {"width": 16, "depth": 3, "skips": [], "num_samples": 16}
LEGO_BOX = [-1.5, -1.5, -1.5, 1.5, 1.5, 1.5]


def _rays(k=1.0, shift=(0.0, 0.0, 0.0), n=48, seed=0):
    """Rays towards Lego's box from 4 units away, in a world ``k`` times larger and moved by ``shift``."""
    g = torch.Generator().manual_seed(seed)
    d = F.normalize(torch.randn(n, 3, generator=g) * 0.15 + torch.tensor([0.0, 0.0, 1.0]), dim=-1)
    o = torch.tensor([0.0, 0.0, -4.0]).expand(n, 3) * k + torch.tensor(shift)
    return RayBundle.from_tensors(o, d, 2.0 * k, 6.0 * k)


@pytest.mark.parametrize("name,occupancy", [("vanilla", False), ("vanilla", True), ("hierarchical", True)])
def test_a_scene_k_times_smaller_renders_the_same_colours_and_k_times_the_depth(name, occupancy):
    k, shift = 0.07, (0.3, -0.2, 0.05)  # Lego's box in metres, somewhere else
    box = [v * k + shift[i % 3] for i, v in enumerate(LEGO_BOX)]
    cfg = dict(TINY, occupancy=occupancy, **({"num_fine_samples": 8} if name == "hierarchical" else {}))
    torch.manual_seed(0)
    lego = build_model({"model": name, **cfg}).eval()
    small = build_model({"model": name, **cfg, "aabb": box}).eval()
    # the same weights and occupancy; the grid's box is the small scene's (a buffer of the state)
    small.load_state_dict({**lego.state_dict(), **{k: v for k, v in small.state_dict().items() if k.endswith(".aabb")}})
    assert small.field.scale == pytest.approx(1 / k) and lego.field.scale == 1.0
    with torch.no_grad():
        a = lego(_rays(), outputs=("rgb", "depth", "opacity"), generator=torch.Generator().manual_seed(1))
        b = small(_rays(k, shift), outputs=("rgb", "depth", "opacity"), generator=torch.Generator().manual_seed(1))
    assert float(a["opacity"].max()) > 0.05  # something is rendered at all
    # float32 positions, through PE L=10 (2^9 pi a unit), differ by 1e-3 rad: colours to 2e-4; the
    # hierarchical fine samples are drawn over the coarse bins the grid kept, a per-cell decision that
    # rounding flips for a sample on a cell's face (8e-5 apart even in float64): 1e-3
    tol = 1e-3 if name == "hierarchical" else 2e-4
    torch.testing.assert_close(b["rgb"], a["rgb"], atol=tol, rtol=0)
    torch.testing.assert_close(b["opacity"], a["opacity"], atol=tol, rtol=0)
    torch.testing.assert_close(b["depth"], a["depth"] * k, atol=tol * k * 6, rtol=0)


def test_in_a_box_ten_times_smaller_the_density_is_ten_times_the_networks():
    """Density stays per world unit: the network's density per Lego unit is ten times that per metre
    of a box of 0.3 m, so a step ten times shorter takes the same opacity (in world units the seeds'
    network starts ten times more transparent there, under the occupancy grid's threshold)."""
    box = [v * 0.1 for v in LEGO_BOX]
    torch.manual_seed(0)
    framed = build_model({"model": "vanilla", **TINY, "aabb": box})
    torch.manual_seed(0)
    world = build_model({"model": "vanilla", **TINY, "aabb": box, "field_extent": None})
    p = torch.rand(4096, 3) * 0.3 - 0.15
    with torch.no_grad():
        ratio = framed.field.density(p).mean() / world.field.density(p * 10).mean()
    assert world.field.scale == 1.0 and framed.field.scale == pytest.approx(10.0)
    assert float(ratio) == pytest.approx(10.0, rel=1e-4)  # the same network, per metre instead of per Lego unit


def test_lego_box_is_world_units_and_old_checkpoints_keep_world_units():
    assert field_frame(LEGO_BOX, 1.5) == ((0.0, 0.0, 0.0), 1.0)
    model = build_model({"model": "vanilla", **TINY})
    assert model.field.center == (0.0, 0.0, 0.0) and model.field.scale == 1.0
    # the identity frame is the seeds' network: the same weights give the same density
    plain = NeRFField(width=16, depth=3, skips=())
    plain.load_state_dict(model.field.state_dict())
    p = torch.randn(100, 3)
    torch.testing.assert_close(model.field.density(p), plain.density(p), atol=0, rtol=0)
    # a checkpoint written before the setting: world units, whatever its box
    old = stored_config({"model": "vanilla", "aabb": [0, 0, 0, 0.2, 0.2, 0.2]})
    assert old["field_extent"] is None
    assert build_model(old).field.scale == 1.0


def test_field_frame_rejects_bad_extents_and_scales():
    for bad in (0, -1.0, float("nan"), float("inf")):
        with pytest.raises(ValueError, match="field_extent"):
            field_frame(LEGO_BOX, bad)
        with pytest.raises(ValueError, match="scale"):
            NeRFField(width=8, depth=2, skips=(), scale=bad)
    with pytest.raises(ValueError, match="center"):
        NeRFField(width=8, depth=2, skips=(), center=(0.0, 1.0))
    with pytest.raises(ValueError, match="aabb"):
        field_frame([0, 0, 0, -1, 1, 1], 1.5)


def test_toolkit_train_takes_field_extent_as_a_number_or_null():
    from toolkit.errors import ToolkitError
    from toolkit.models import model_config
    from toolkit.pipelines.commands import validate_config

    assert validate_config(model_config("vanilla", **TINY, field_extent=None))["field_extent"] is None
    assert validate_config(model_config("vanilla", **TINY, field_extent=2))["field_extent"] == 2
    for bad in (0, -1.5, True, "1.5", float("nan")):
        with pytest.raises(ToolkitError, match="field_extent must be a positive number or null"):
            validate_config(model_config("vanilla", **TINY, field_extent=bad))
