"""Make the screenshots of docs/viewing.md: the live viewer in headless chromium, in each state the
browser tests check (loaded, looking through a val camera, moving, training).

Usage (from the repository root; needs the viewer extra, playwright and /usr/bin/chromium)::

    python docs/viewer_screenshots.py --lego ../shared/data/lego_200x200.npz --lego-run runs/lego_fast \\
        --capture runs/mouse_sfm.npz --capture-run runs/mouse_sfm15 --out docs/images

``--lego-run`` and ``--capture-run`` are run folders of ``toolkit train`` (``--model fast``) on those datasets.
"""

from __future__ import annotations

import argparse
import sys
import threading
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

VIEWPORT = {"width": 1100, "height": 700}


class Session:
    """A viewer served in a thread and one chromium page on it."""

    def __init__(self, browser, viewer):
        from tests.viewer.test_live_viewer import Page

        self.viewer, self.stop = viewer, threading.Event()
        self.thread = threading.Thread(target=self._loop, daemon=True)
        self.thread.start()
        self.page = Page(browser, viewer.url)
        self.page.page.set_viewport_size(VIEWPORT)
        self.page.wait_for("BackgroundImageMessage", after=self.page.opened, timeout=120) if viewer.renderer else None
        self.page.page.wait_for_timeout(3000)

    def _loop(self):
        while not self.stop.is_set():
            if self.viewer.poll() == 0.0:
                time.sleep(0.005)

    def client(self):
        return list(self.viewer.server.get_clients().values())[0]

    def hide(self, *kinds: str) -> None:
        for kind in kinds:
            handles = self.viewer.handles.get(kind)
            for h in handles if isinstance(handles, list) else [handles] if handles is not None else []:
                h.visible = False

    def shot(self, path: Path, wait_ms: int = 2500) -> None:
        self.page.page.wait_for_timeout(wait_ms)
        shoot(self.page.page, path)

    def close(self):
        self.page.page.close()
        self.stop.set()
        self.thread.join()
        self.viewer.close()


def shoot(page, path: Path) -> None:
    """A screenshot, the browser's "software WebGL" notice closed first (a GPU-less machine's, not the viewer's)."""
    for button in page.locator(".mantine-Notification-closeButton").all():
        try:
            button.click(timeout=1000)
        except Exception:
            pass
    page.wait_for_timeout(300)
    page.screenshot(path=str(path), type="jpeg", quality=85)
    print(f"wrote {path}")


def served(browser, target):
    from toolkit.viewer.server import Viewer

    return Session(browser, Viewer(target.content, target.renderer, port=0))


def lego_states(browser, run: Path, out: Path) -> None:
    from toolkit.viewer.server import look_through
    from toolkit.viewer.targets import open_target

    s = served(browser, open_target(run))
    s.shot(out / "view_lego_checkpoint.jpg")
    val = [c for c in s.viewer.content.cameras if c.split == "val"][0]
    s.hide("cameras", "axes", "box")
    look_through(s.client(), val.c2w, val.fov_y, s.viewer.content.centre())
    s.shot(out / "view_lego_val_pose.jpg", 4000)
    mouse = s.page.page.mouse
    mouse.move(200, 400)
    mouse.down()
    for i in range(12):
        mouse.move(200 + 12 * i, 400 + 2 * i)
        s.page.page.wait_for_timeout(40)
    shoot(s.page.page, out / "view_lego_moving.jpg")
    mouse.up()
    s.close()


def lego_training(browser, data: str, out: Path, seconds: float) -> None:
    from toolkit.data import load_dataset
    from toolkit.pipelines.train_nerf import train_nerf
    from toolkit.viewer.training import ViewerCallback, viewer_for_run

    cb = ViewerCallback(make_viewer=viewer_for_run("127.0.0.1", 0))
    th = threading.Thread(target=train_nerf, args=(load_dataset(data), {"model": "fast"}, "/tmp/viewer_shots_train"),
                          kwargs=dict(minutes=seconds / 60, val_every=200, progress=False, overwrite=True, callbacks=[cb]))
    th.start()
    while cb.viewer is None:
        time.sleep(0.05)
    from tests.viewer.test_live_viewer import Page

    page = Page(browser, cb.viewer.url)
    page.page.set_viewport_size(VIEWPORT)
    page.page.wait_for_timeout(int(seconds * 1000 * 0.8))
    shoot(page.page, out / "view_lego_training.jpg")
    th.join()
    page.page.close()
    cb.viewer.close()


def capture_states(browser, capture: str, run: Path, out: Path) -> None:
    from toolkit.viewer.server import look_through
    from toolkit.viewer.targets import open_target

    s = served(browser, open_target(capture))
    s.shot(out / "view_capture_cameras.jpg")
    s.close()
    s = served(browser, open_target(run))
    val = [c for c in s.viewer.content.cameras if c.split == "val"] or s.viewer.content.cameras
    s.hide("cameras", "points", "axes")
    look_through(s.client(), val[0].c2w, val[0].fov_y, s.viewer.content.centre())
    s.shot(out / "view_capture_trained.jpg", 6000)
    s.close()


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--lego", required=True)
    p.add_argument("--lego-run", required=True, type=Path)
    p.add_argument("--capture", required=True)
    p.add_argument("--capture-run", required=True, type=Path)
    p.add_argument("--train-seconds", type=float, default=60.0)
    p.add_argument("--out", default=str(ROOT / "docs" / "images"), type=Path)
    args = p.parse_args()
    from tests.viewer.browser import launch_browser

    pw, browser = launch_browser()
    try:
        lego_states(browser, args.lego_run, args.out)
        capture_states(browser, args.capture, args.capture_run, args.out)
        lego_training(browser, args.lego, args.out, args.train_seconds)
    finally:
        browser.close()
        pw.stop()


if __name__ == "__main__":
    main()
