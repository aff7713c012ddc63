"""The static HTML share (toolkit.viewer.static_html): the file itself, then the page in headless chromium.

The browser tests skip when ``/usr/bin/chromium`` or the ``playwright`` package is missing; they
share one browser per module. The Lego test needs ``lego_200x200.npz`` (``$TOOLKIT_DATA``, else the
first ``shared/data`` folder above this file) and writes its screenshot to
``docs/images/view_static_lego.png`` only when ``TOOLKIT_WRITE_DOC_IMAGES=1``.
"""

from __future__ import annotations

import json
import os
import re
from pathlib import Path

import numpy as np
import pytest
import torch

from toolkit.cameras import Cameras, orbit_poses
from toolkit.data import SceneDataset, Split
from toolkit.errors import ToolkitError
from toolkit.viewer.content import ViewContent, content_from_dataset
from toolkit.viewer.static_html import MAX_EDGES, MAX_POINTS, write_scene_html

from .browser import launch_browser

REPO = Path(__file__).resolve().parents[2]
LEGO_FILE = "lego_200x200.npz"


def _content(n_train=6, n_val=2, n_points=500) -> ViewContent:
    """Synthetic: train and val cameras on an orbit, a box, coloured points, a tetrahedron, a tag, one view."""
    g = torch.Generator().manual_seed(0)
    train = Split(Cameras.from_focal(12.0, orbit_poses(n_train, 4.0), 10, 12), torch.rand(n_train, 10, 12, 3, generator=g))
    val = Split(Cameras.from_focal(12.0, orbit_poses(n_val, 3.5), 10, 12), torch.rand(n_val, 10, 12, 3, generator=g))
    rng = np.random.default_rng(0)
    points = (rng.uniform(-1, 1, (n_points, 3)).astype(np.float32), rng.integers(0, 256, (n_points, 3), dtype=np.uint8))
    ds = SceneDataset(train, val=val, aabb=(-1.0, -1.0, -1.0, 1.0, 1.0, 1.0), sparse_points=points)
    c = content_from_dataset(ds, tag=np.array([[-0.3, -0.3, -1], [0.3, -0.3, -1], [0.3, 0.3, -1], [-0.3, 0.3, -1.0]]))
    c.mesh = (np.array([[0, 0, 0], [0.8, 0, 0], [0, 0.8, 0], [0, 0, 0.8]]), np.array([[0, 1, 2], [0, 1, 3], [0, 2, 3], [1, 2, 3]]),
              None)
    c.views = [("val/0000 render", (rng.uniform(0, 1, (16, 20, 3)) * 255).astype(np.uint8))]
    return c


def _scene_data(path: Path) -> dict:
    text = path.read_text(encoding="utf-8")
    m = re.search(r'<script type="application/json" id="scene-data">(.*?)</script>', text, re.S)
    return json.loads(m.group(1))


@pytest.fixture(scope="module")
def content():
    return _content()


# ---------------------------------------------------------------- the file


def test_the_file_is_self_contained_small_and_written_atomically(tmp_path, content):
    p = write_scene_html(tmp_path / "sub" / "scene.html", content, title="a <test> scene")
    assert p == tmp_path / "sub" / "scene.html" and os.listdir(p.parent) == ["scene.html"]
    text = p.read_text(encoding="utf-8")
    assert "http://" not in text and "https://" not in text
    assert not re.search(r"<(script|link|img)[^>]+(src|href)=\"(?!data:)", text)  # nothing loaded from elsewhere
    assert "<title>a &lt;test&gt; scene</title>" in text
    assert p.stat().st_size < 60_000
    d = _scene_data(p)
    assert len(d["cameras"]) == 8 and {c["split"] for c in d["cameras"]} == {"train", "val"}
    assert all(c["thumb"].startswith("data:image/jpeg;base64,") for c in d["cameras"])
    assert d["views"][0]["src"].startswith("data:image/png;base64,") and d["views"][0]["name"] == "val/0000 render"
    assert d["points"]["n"] == 500 and d["mesh"]["faces"] == 4 and d["mesh"]["edges"] == 6 and len(d["tag"]) == 12
    write_scene_html(tmp_path / "again.html", content, title="a <test> scene")
    assert (tmp_path / "again.html").read_bytes() == p.read_bytes()  # deterministic


def test_points_and_mesh_are_subsampled_deterministically(tmp_path):
    c = _content(n_train=2, n_val=1, n_points=MAX_POINTS * 3 + 7)
    n = 120  # a grid of n x n quads: 2 n^2 faces, ~3 n^2 edges > MAX_EDGES
    ij = np.stack(np.meshgrid(np.arange(n + 1), np.arange(n + 1), indexing="ij"), -1).reshape(-1, 2)
    v = np.concatenate([ij / n, np.zeros((len(ij), 1))], 1)
    k = (np.arange(n)[:, None] * (n + 1) + np.arange(n)[None]).ravel()
    faces = np.concatenate([np.stack([k, k + 1, k + n + 1], 1), np.stack([k + 1, k + n + 2, k + n + 1], 1)])
    c.mesh = (v, faces, np.full((len(v), 3), 128, np.uint8))
    d1, d2 = (_scene_data(write_scene_html(tmp_path / f"{i}.html", c)) for i in range(2))
    assert d1 == d2
    assert (d1["points"]["n"], d1["points"]["total"]) == (MAX_POINTS, MAX_POINTS * 3 + 7)
    assert d1["mesh"]["faces"] == 2 * n * n and d1["mesh"]["edges_total"] > MAX_EDGES >= d1["mesh"]["edges"] > 0.99 * MAX_EDGES


@pytest.mark.parametrize("spoil, message", [
    (lambda c: ViewContent(), "nothing to show"),
    (lambda c: c.cameras[1].c2w.__setitem__((0, 3), np.nan), "camera train/0001: its pose or intrinsics are not finite"),
    (lambda c: c.cameras[0].K.__setitem__((1, 1), np.inf), "camera train/0000: its pose"),
    (lambda c: setattr(c, "aabb", [0, 0, 0, np.nan, 1, 1]), "the scene box is not usable"),
    (lambda c: setattr(c, "mesh", (np.full((3, 3), np.inf), np.array([[0, 1, 2]]), None)), "mesh vertices"),
    (lambda c: setattr(c, "up", np.zeros(3)), "the world's up"),
])
def test_bad_content_is_a_toolkit_error(tmp_path, spoil, message):
    c = _content(n_train=2, n_val=1, n_points=5)
    c = spoil(c) or c
    with pytest.raises(ToolkitError, match=re.escape(message)):
        write_scene_html(tmp_path / "bad.html", c)
    assert not list(tmp_path.iterdir())  # nothing written, not even a temporary file


def test_wrong_shapes_are_value_errors(tmp_path):
    c = _content(n_train=2, n_val=1, n_points=5)
    c.mesh = (np.zeros((3, 3)), np.array([[0, 1, 5]]), None)
    with pytest.raises(ValueError, match="mesh faces index vertices 0..2"):
        write_scene_html(tmp_path / "bad.html", c)
    c = _content(n_train=2, n_val=1, n_points=5)
    c.views = [("v", np.zeros((4, 4, 2), np.uint8))]
    with pytest.raises(ValueError, match="an image must be"):
        write_scene_html(tmp_path / "bad.html", c)


# ---------------------------------------------------------------- in the browser


@pytest.fixture(scope="module")
def browser():
    pw, b = launch_browser()  # skips, saying why, without chromium or playwright
    yield b
    b.close()
    pw.stop()


class Page:
    """A page opened from disk, with its console errors, page errors and requests collected."""

    def __init__(self, browser, path: Path):
        self.context = browser.new_context(viewport={"width": 1280, "height": 900})
        self.page = self.context.new_page()
        self.errors, self.requests = [], []
        self.page.on("console", lambda m: self.errors.append(m.text) if m.type == "error" else None)
        self.page.on("pageerror", lambda e: self.errors.append(str(e)))
        self.page.on("request", lambda r: self.requests.append(r.url))
        self.page.goto(path.resolve().as_uri())
        self.page.wait_for_function("window.TOOLKIT_SCENE && window.TOOLKIT_SCENE.ready", timeout=10_000)

    def scene(self) -> dict:
        return self.page.evaluate("() => JSON.parse(JSON.stringify(window.TOOLKIT_SCENE))")

    def canvas_pixels(self) -> np.ndarray:
        return _png(self.page.locator("#view").screenshot())

    def assert_clean(self):
        assert self.errors == []
        assert all(u.startswith(("file:", "data:")) for u in self.requests), self.requests


def _png(data: bytes) -> np.ndarray:
    import cv2

    return cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR).astype(np.float32)


def test_the_page_draws_every_camera_and_looks_through_a_clicked_one(browser, content, tmp_path):
    page = Page(browser, write_scene_html(tmp_path / "scene.html", content))
    s = page.scene()
    n = len(content.cameras)
    assert (s["cameras"], s["frustums_drawn"], s["points"], s["views"], s["mesh_faces"]) == (n, n, 500, 1, 4)
    assert s["viewCamera"] is None and s["mode"] == "orbit"
    before = page.canvas_pixels()
    page.page.locator("#thumbs button").nth(3).click()
    s = page.scene()
    assert s["viewCamera"] == s["selected"] == content.cameras[3].name and s["mode"] == "camera"
    assert 0 <= s["frustums_drawn"] <= n and page.page.locator("#thumbs button.sel").count() == 1
    through = page.canvas_pixels()
    assert np.abs(through - before).mean() > 2.0
    shot = _png(page.page.screenshot(path=str(tmp_path / "shot.png")))
    assert shot.std() > 10.0
    assert page.page.locator("#views figure").count() == 1
    page.assert_clean()
    page.context.close()


def test_orbit_and_zoom_into_the_scene_stay_finite(browser, content, tmp_path):
    page = Page(browser, write_scene_html(tmp_path / "scene.html", content))
    box = page.page.locator("#view").bounding_box()
    cx, cy = box["x"] + box["width"] / 2, box["y"] + box["height"] / 2
    draws = page.scene()["draws"]
    page.page.mouse.move(cx, cy)
    page.page.mouse.down()
    page.page.mouse.move(cx + 150, cy + 60, steps=5)
    page.page.mouse.up()
    for _ in range(12):  # zoom all the way in: the eye ends inside the scene, cameras behind it are cut
        page.page.mouse.wheel(0, -400)
    page.page.wait_for_function(f"window.TOOLKIT_SCENE.draws > {draws + 1}")
    page.page.keyboard.press("]")
    page.page.keyboard.press("r")
    s = page.scene()
    assert s["mode"] == "orbit" and s["frustums_drawn"] == len(content.cameras)
    page.assert_clean()
    page.context.close()


def _lego_path() -> Path:
    if os.environ.get("TOOLKIT_DATA"):
        return Path(os.environ["TOOLKIT_DATA"]) / LEGO_FILE
    for folder in Path(__file__).resolve().parents:
        if (folder / "shared" / "data" / LEGO_FILE).is_file():
            return folder / "shared" / "data" / LEGO_FILE
    return REPO.parent / "shared" / "data" / LEGO_FILE


def test_lego_page(browser, tmp_path):
    path = _lego_path()
    if not path.is_file():
        pytest.skip(f"real data {path} not found (set TOOLKIT_DATA to the folder holding {LEGO_FILE})")
    from toolkit.data import load_dataset

    content = content_from_dataset(load_dataset(path))
    html_path = write_scene_html(tmp_path / "lego.html", content, title="Lego 200x200: train and val cameras")
    assert html_path.stat().st_size < 1_000_000
    page = Page(browser, html_path)
    s = page.scene()
    assert (s["cameras"], s["frustums_drawn"]) == (110, 110)
    write_doc = os.environ.get("TOOLKIT_WRITE_DOC_IMAGES") == "1"
    shot = REPO / "docs" / "images" / "view_static_lego.png" if write_doc else tmp_path / "view_static_lego.png"
    assert _png(page.page.screenshot(path=str(shot))).std() > 10.0
    page.assert_clean()
    page.context.close()
