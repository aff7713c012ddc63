"""fit_image's public pieces, the ones a 2D training loop of one's own takes: the field it builds and
the whole-image prediction (the command end to end is in test_pipelines.py)."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from toolkit.errors import ToolkitError
from toolkit.pipelines.fit_image import fit_image, image_coordinates, image_field, predict_image


@pytest.mark.parametrize("encoding", ["sinusoidal", "grid"])
def test_fit_image_trains_the_field_image_field_builds(encoding):
    image = np.random.default_rng(0).random((6, 10, 3)).astype(np.float32)
    r = fit_image(image, steps=1, width=8, num_layers=3, num_frequencies=4, encoding=encoding, progress=False,
                  device="cpu")
    torch.manual_seed(0)  # fit_image's seed, set before it builds the field
    field = image_field(6, 10, encoding, hidden_width=8, num_layers=3, num_frequencies=4)
    assert type(field.encoding) is type(r.model.encoding)
    assert {k: v.shape for k, v in field.state_dict().items()} == {k: v.shape for k, v in r.model.state_dict().items()}
    # the same whole-image prediction fit_image reports, from the trained field
    coords = image_coordinates(6, 10)
    assert torch.equal(predict_image(r.model, coords, 6, 10), r.final)
    assert torch.allclose(predict_image(r.model, coords, 6, 10, chunk=7), r.final, atol=1e-6)  # in chunks: same image
    assert r.model.training


def test_image_field_names_the_encodings_it_knows():
    with pytest.raises(ToolkitError, match="encoding must be"):
        image_field(4, 4, "hash")
