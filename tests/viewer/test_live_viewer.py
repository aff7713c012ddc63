"""The live viewer (``toolkit view``, ``toolkit train --viewer``) in a real browser: headless chromium
opens the page, the tests read what the page received (viser's websocket frames, decoded) and what
it shows (the browser's own render of its canvas, read back).

Skips with the reason when viser, playwright or chromium is missing (``.ci/run`` installs all three).
"""

from __future__ import annotations

import threading
import time
from pathlib import Path

import numpy as np
import pytest
import torch

from toolkit.camera_path import CameraPath, Keyframe, save_path
from toolkit.cli import main
from toolkit.data.demo_scene import make_demo_dataset
from toolkit.metrics import psnr

from .browser import launch_browser, viser_messages

pytest.importorskip("viser", reason="the viewer extra (viser) is not installed")

VIEWPORT = {"width": 480, "height": 480}  # square: the demo scene's aspect
TINY_FAST = ["--model", "fast", "--set", "resolution=48", "--quiet"]


@pytest.fixture(scope="module")
def browser():
    pw, b = launch_browser()
    yield b
    b.close()
    pw.stop()


@pytest.fixture(scope="module")
def run(tmp_path_factory) -> Path:
    """A demo scene (12 train, 2 val views of 32x32) and a fast model trained on it for 60 steps."""
    folder = tmp_path_factory.mktemp("live")
    make_demo_dataset(folder / "demo.npz", size=32, n_train=12, n_val=2, n_test=2)
    assert main(["train", str(folder / "demo.npz"), "--out", str(folder / "run"), "--steps", "60", "--val-every", "60",
                 *TINY_FAST]) == 0
    return folder / "run"


class Served:
    """A :class:`~toolkit.viewer.server.Viewer` polled in a thread, as ``toolkit view`` polls it."""

    def __init__(self, target):
        from toolkit.viewer.server import Viewer

        self.viewer = Viewer(target.content, target.renderer, port=0)
        self.stop = False
        self.thread = threading.Thread(target=self._loop, daemon=True)

    def _loop(self):
        while not self.stop:
            if self.viewer.poll() == 0.0:
                time.sleep(0.005)

    def __enter__(self):
        self.thread.start()
        return self.viewer

    def __exit__(self, *exc):
        self.stop = True
        self.thread.join()
        self.viewer.close()


class Page:
    """A browser page on ``url`` that records console errors and the messages viser sent it."""

    def __init__(self, browser, url: str):
        self.page = browser.new_page(viewport=VIEWPORT)
        self.errors, self.messages = [], []
        self.page.on("console", lambda m: self.errors.append(m.text) if m.type == "error" else None)
        self.page.on("pageerror", lambda e: self.errors.append(str(e)))
        self.page.on("websocket", lambda ws: ws.on("framereceived", self._frame))
        self.opened = time.monotonic()
        self.page.goto(url)

    def _frame(self, payload):
        now = time.monotonic()
        self.messages += [(now, m) for m in viser_messages(payload)]

    def count(self, kind: str, after: float = 0.0) -> int:
        return sum(1 for t, m in list(self.messages) if m.get("type") == kind and t >= after)

    def wait_for(self, kind: str, after: float = 0.0, timeout: float = 30.0) -> float:
        """Seconds until a ``kind`` message arrived after ``after`` (fails past ``timeout``)."""
        end = time.monotonic() + timeout
        while time.monotonic() < end:
            hits = [t for t, m in list(self.messages) if m.get("type") == kind and t >= after]
            if hits:
                return hits[0] - after
            self.page.wait_for_timeout(20)
        raise AssertionError(f"no {kind} within {timeout} s")


def _client(viewer, timeout=20.0):
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        clients = list(viewer.server.get_clients().values())
        if clients:
            return clients[0]
        time.sleep(0.02)
    raise AssertionError("the page never connected")


def test_page_loads_clean_with_one_frustum_per_frame_and_a_first_image(run, browser):
    from toolkit.viewer.targets import open_target

    target = open_target(run)
    with Served(target) as viewer:
        page = Page(browser, viewer.url)
        first = page.wait_for("BackgroundImageMessage", after=page.opened)
        page.page.wait_for_timeout(300)
        frustums = [m for _, m in page.messages if m.get("type") == "CameraFrustumMessage"]
        assert len(frustums) == len(target.content.cameras) == 14  # 12 train + 2 val
        assert first < 10.0, first
        page.page.close()
    assert page.errors == []


def _wait_full_frame(viewer, client, timeout=30.0):
    """Until the viewer sent this browser its full-height frame for the camera it has now."""
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        view = viewer._views.get(client.client_id)
        state = viewer._camera_state(client)
        if view is not None and state is not None and view.height == viewer.levels.full:
            if time.monotonic() - view.moved_at > 0.5 and viewer._height_for(view, state) is None:
                return
        time.sleep(0.05)
    raise AssertionError("no full-resolution frame")


def test_the_page_shows_what_toolkit_render_draws_at_a_val_pose(run, browser, tmp_path):
    from toolkit.data import load_dataset
    from toolkit.viewer.server import look_through
    from toolkit.viewer.targets import open_target

    target = open_target(run)
    val = [c for c in target.content.cameras if c.split == "val"][0]
    save_path(tmp_path / "val.json", CameraPath([Keyframe(val.c2w, val.fov_y)], frames=1))
    assert main(["render", str(run / "checkpoint.pt"), "--path", str(tmp_path / "val.json"), "--out", str(tmp_path / "r"),
                 "--quiet"]) == 0
    import imageio.v3 as iio

    rendered = iio.imread(tmp_path / "r" / "rgb" / "0000.png")[..., :3].astype(np.float32) / 255
    truth = load_dataset(run.parent / "demo.npz").val.images[0].numpy()
    with Served(target) as viewer:
        page = Page(browser, viewer.url)
        client = _client(viewer)
        page.wait_for("BackgroundImageMessage", after=page.opened)
        for h in viewer.handles["cameras"] + [viewer.handles["axes"], viewer.handles["box"]]:
            h.visible = False
        look_through(client, val.c2w, val.fov_y)
        time.sleep(0.5)
        _wait_full_frame(viewer, client)
        time.sleep(0.5)
        shown = client.get_render(val.height, val.width, transport_format="png")[..., :3].astype(np.float32) / 255
        page.page.close()
    rendered, shown, truth = (torch.as_tensor(a) for a in (rendered, shown, truth))
    p_render, p_shown = psnr(rendered, truth), psnr(shown, truth)
    assert p_render > 15.0, p_render  # the model learnt the scene: the comparison means something
    assert abs(p_shown - p_render) <= 1.0, (p_shown, p_render)
    assert psnr(shown, rendered) >= 30.0, psnr(shown, rendered)
    assert page.errors == []


def test_moving_the_camera_sends_a_new_image(run, browser):
    from toolkit.viewer.targets import open_target

    with Served(open_target(run)) as viewer:
        page = Page(browser, viewer.url)
        page.wait_for("BackgroundImageMessage", after=page.opened)
        page.page.wait_for_timeout(1500)  # refined and still
        before = viewer.frames_sent
        t0 = time.monotonic()
        mouse = page.page.mouse  # a drag on the canvas, left of the panel: the browser's orbit controls turn
        mouse.move(120, 300)
        mouse.down()
        for i in range(1, 6):
            mouse.move(120 + 10 * i, 300 + 2 * i)
            page.page.wait_for_timeout(30)
        mouse.up()
        latency = page.wait_for("BackgroundImageMessage", after=t0)
        page.page.close()
    assert viewer.frames_sent > before
    assert latency < 5.0, latency


def test_training_with_a_watching_browser_reaches_the_same_val_psnr(tmp_path, browser):
    from toolkit.data import load_dataset
    from toolkit.pipelines.train_nerf import train_nerf
    from toolkit.viewer.training import ViewerCallback, viewer_for_run

    make_demo_dataset(tmp_path / "demo.npz", size=24, n_train=8, n_val=2, n_test=2)
    ds = load_dataset(tmp_path / "demo.npz")
    cfg = {"model": "vanilla", "width": 16, "depth": 2, "skips": [], "num_samples": 8, "batch_rays": 64}
    plain = train_nerf(ds, cfg, tmp_path / "plain", steps=150, val_every=150, progress=False)
    watcher = ViewerCallback(make_viewer=viewer_for_run("127.0.0.1", 0), share=0.5)
    result = {}
    th = threading.Thread(target=lambda: result.update(r=train_nerf(ds, cfg, tmp_path / "watched", steps=150, val_every=150,
                                                                      progress=False, callbacks=[watcher])))
    th.start()
    while watcher.viewer is None and th.is_alive():
        time.sleep(0.01)
    page = Page(browser, watcher.viewer.url)
    th.join()
    watcher.viewer.close()
    page.page.close()
    assert watcher.viewer.frames_sent > 0, "the browser connected too late to be served during training"
    assert result["r"].step == plain.step == 150
    assert abs(result["r"].val_psnr - plain.val_psnr) < 1e-6, (result["r"].val_psnr, plain.val_psnr)
    assert page.errors == []
