"""samples_evaluated(): the samples a training forward hands its fields, for every preset."""

from __future__ import annotations

import pytest
import torch
from torch.nn import functional as F

from toolkit.models import build_model
from toolkit.rays import RayBundle

TINY = {
    "vanilla": {"model": "vanilla", "width": 16, "depth": 2, "skips": [], "num_samples": 8, "occupancy_resolution": 8},
    "hierarchical": {"model": "hierarchical", "width": 16, "depth": 2, "skips": [], "num_samples": 8,
                     "num_fine_samples": 8, "occupancy_resolution": 8},
    "fast": {"model": "fast", "resolution": 16, "coarse_resolution": 0, "occupancy_resolution": 8, "num_samples": 32},
}


def _rays(n=48, seed=0):
    """Rays from (0, 0, -4) towards the box, a quarter of them turned away so that they miss it."""
    g = torch.Generator().manual_seed(seed)
    d = torch.randn(n, 3, generator=g) * 0.15 + torch.tensor([0.0, 0.0, 1.0])
    d[: n // 4] = torch.randn(n // 4, 3, generator=g) * 0.1 + torch.tensor([1.0, 0.0, -0.2])
    return RayBundle.from_tensors(torch.tensor([0.0, 0.0, -4.0]).expand(n, 3), F.normalize(d, dim=-1), 2.0, 6.0)


def _count_field_inputs(model) -> dict:
    """Wrap the fields' entry points to count the points they are handed with gradients on (a no-grad
    early-termination pre-pass or occupancy update is not an evaluation the count covers)."""
    seen = {"points": 0}
    fields = [model.field] + [f for f in (getattr(model, "fine_field", None),) if f is not None]
    names = ("lookup",) if hasattr(model.field, "lookup") else ("forward", "density")
    for field in fields:
        for name in names:
            inner = getattr(field, name)

            def counting(positions, *args, _inner=inner, **kwargs):
                if torch.is_grad_enabled():
                    seen["points"] += positions.numel() // 3
                return _inner(positions, *args, **kwargs)

            setattr(field, name, counting)
    return seen


@pytest.mark.parametrize("name", sorted(TINY))
@pytest.mark.parametrize("carved", [False, True])
def test_samples_evaluated_is_what_the_fields_were_handed(name, carved):
    torch.manual_seed(0)
    model = build_model(TINY[name]).train()
    if carved:  # half the occupancy cells empty: the filter masks samples too, not only the box
        model.sample_filter.occupied.view(-1)[::2] = False
    seen = _count_field_inputs(model)
    model(_rays(), outputs=("rgb",))
    assert seen["points"] > 0
    assert model.samples_evaluated() == seen["points"]
    seen["points"] = 0
    model(_rays(8, seed=1), outputs=("rgb",))  # each forward counts afresh
    assert model.samples_evaluated() == seen["points"]
