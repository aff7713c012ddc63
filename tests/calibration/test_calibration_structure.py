"""The calibration package's layout: every module imports on its own, and no two modules of
toolkit/calibration import each other (directly or through others), at module or function level."""

from __future__ import annotations

import ast
import importlib
from pathlib import Path

import toolkit.calibration as calibration

PACKAGE = Path(calibration.__file__).resolve().parent


def _graph() -> dict:
    graph = {}
    for f in sorted(PACKAGE.glob("*.py")):
        deps = set()
        for node in ast.walk(ast.parse(f.read_text())):
            if isinstance(node, ast.ImportFrom):
                mod = node.module or ""
                if node.level == 1:
                    deps.update([mod.split(".")[0]] if mod else [a.name for a in node.names])
                elif node.level == 0 and mod.startswith("toolkit.calibration."):
                    deps.add(mod.split(".")[2])
            elif isinstance(node, ast.Import):
                deps.update(a.name.split(".")[2] for a in node.names if a.name.startswith("toolkit.calibration."))
        graph[f.stem] = deps - {f.stem}
    return graph


def _cycles(graph: dict) -> list:
    state, found = {}, []

    def visit(u, path):
        state[u] = "open"
        for v in sorted(graph.get(u, ())):
            if state.get(v) == "open":
                found.append(path[path.index(v):] + [v])
            elif v not in state:
                visit(v, path + [v])
        state[u] = "done"

    for u in graph:
        if u not in state:
            visit(u, [u])
    return found


def test_no_import_cycle_inside_calibration():
    graph = _graph()
    assert {"board", "calibrate", "camera_io", "photos", "poses", "undistort", "capture", "synthetic",
            "commands", "detection"} <= set(graph)
    assert _cycles(graph) == []
    assert _cycles({"a": {"b"}, "b": {"a"}}) == [["a", "b", "a"]]  # the checker finds a cycle when there is one


def test_every_module_imports_and_public_names_stay():
    for name in sorted(_graph()):
        if name != "__init__":
            importlib.import_module(f"toolkit.calibration.{name}")
    for name in calibration.__all__:
        assert callable(getattr(calibration, name)), name
    for name in ("tag_object_points", "grid_board", "load_board", "infer_board", "calibrate_photos", "save_camera",
                 "load_camera", "detect_in_photos", "read_image", "list_images", "capture_dataset", "undistort"):
        assert name in calibration.__all__, name


def test_opencv_pixel_helpers_agree_with_the_toolkit_projection():
    """``cv2.projectPoints`` with ``K_to_opencv(K)``, shifted back by ``pixels_from_opencv``, lands
    where the toolkit's own (kornia) projection puts the points; the helpers keep batch dims."""
    import cv2
    import numpy as np
    import torch

    from toolkit.cameras import Cameras, K_from_opencv, K_to_opencv, look_at, pixels_from_opencv, pixels_to_opencv

    K = torch.tensor([[300.0, 0, 161.0], [0, 290.0, 119.0], [0, 0, 1]], dtype=torch.float64)
    c2w = look_at(torch.tensor([0.3, -1.0, 0.5], dtype=torch.float64), torch.zeros(3, dtype=torch.float64),
                  torch.tensor([0.0, 0, 1], dtype=torch.float64))
    pts = torch.tensor([[0.0, 0, 0], [0.1, 0.05, -0.02], [-0.1, 0.08, 0.03]], dtype=torch.float64)
    ours = Cameras.from_K(K[None], c2w[None], 240, 320).project(pts[None])[0].numpy()
    w2c = np.linalg.inv(c2w.numpy())
    cv, _ = cv2.projectPoints(pts.numpy(), cv2.Rodrigues(w2c[:3, :3])[0], w2c[:3, 3], K_to_opencv(K.numpy()), None)
    assert np.allclose(pixels_from_opencv(cv.reshape(-1, 2)), ours, atol=1e-9)
    assert np.allclose(pixels_to_opencv(ours), cv.reshape(-1, 2), atol=1e-9)
    Kb = K.expand(2, 5, 3, 3)
    assert K_to_opencv(Kb).shape == (2, 5, 3, 3) and torch.equal(K_from_opencv(K_to_opencv(Kb)), Kb)
    assert float(K_to_opencv(Kb)[1, 4, 0, 2]) == 160.5 and float(Kb[1, 4, 0, 2]) == 161.0  # a copy
