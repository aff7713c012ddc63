"""query_field, the step of a NeRF loop of one's own between the sampler and the renderer: on the
package face of toolkit.models, with a runnable example, and the same outputs as the field itself."""

from __future__ import annotations

import torch

import toolkit.models
from toolkit.fields import NeRFField
from toolkit.models import query_field
from toolkit.rays import RayBundle
from toolkit.rendering import render_rgb, volume_weights
from toolkit.samplers import StratifiedSampler


def test_query_field_is_on_the_package_face_with_an_example():
    assert "query_field" in toolkit.models.__all__
    assert "Example:" in query_field.__doc__ and ">>> " in query_field.__doc__


def test_a_loop_of_ones_own_renders_through_query_field_and_trains_the_field():
    torch.manual_seed(0)
    field = NeRFField(width=16, depth=2, skips=())
    rays = RayBundle.from_tensors(torch.zeros(5, 3), torch.nn.functional.normalize(torch.randn(5, 3), dim=-1), 0.5, 2.0)
    samples = StratifiedSampler(8, jitter=False)(rays)
    out = query_field(field, samples)
    directions = samples.directions[:, None, :].expand(5, 8, 3)
    direct = field(samples.positions, directions)
    assert torch.equal(out.density, direct.density) and torch.equal(out.rgb, direct.rgb)
    assert torch.equal(query_field(field, samples, need_rgb=False).density, field.density(samples.positions))
    rgb = render_rgb(volume_weights(out.density, samples.deltas), out.rgb)
    rgb.sum().backward()
    assert rgb.shape == (5, 3) and all(p.grad is not None for p in field.parameters() if p.requires_grad)
