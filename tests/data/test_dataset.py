"""SceneDataset and Split: what printing one shows."""

from __future__ import annotations

import torch

from toolkit.cameras import Cameras, orbit_poses
from toolkit.data import SceneDataset, Split


def test_printing_a_dataset_summarises_it_without_its_matrices():
    cams = Cameras.from_focal(138.0, orbit_poses(100, 4.0), 20, 30)
    ds = SceneDataset(train=Split(cams, torch.zeros(100, 20, 30, 3)), val=Split(cams[:10], torch.zeros(10, 20, 30, 3)),
                      test=Split(cams[:60]), near=2.0, far=6.0, background_model="room", view_dependence=False,
                      source="scene.npz", extras={"reference_c2ws": cams.c2w})
    assert str(ds) == repr(ds) == (
        "SceneDataset(train=100 views 20x30, val=10 views 20x30, test=60 poses 20x30, near=2, far=6, "
        "background_model='room', view_dependence=False, source='scene.npz', extras=['reference_c2ws'])")
    assert repr(ds.test) == "Split(cameras=Cameras(n=60, 20x30, fx=138, device=cpu), images=None)"
    assert "tensor" not in repr(ds) + repr(ds.train)
