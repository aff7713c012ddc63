"""How quickly the viewer answers: the first image after the page opens, frames while the camera
moves, the refinement when it stops, and the viewer's memory on top of the loaded model.

Two kinds of figure, both from one process and run:

* renderer alone (no browser): the lowest level's frame and a full-resolution frame (the first
  one included), median of repeats;
* through headless chromium on the same 2 cores (software WebGL: every image it shows costs it a
  frame in software, which a laptop's GPU does for nothing): the first image after ``goto``, the
  images received while the mouse turns the view for 3 s, and mouse-up to the full-resolution image.

Writes ``<out>/viewer_latency.json`` (with the machine's reference throughputs).

Usage: ``python benchmarks/viewer_latency.py --checkpoint runs/lego_fast/checkpoint.pt``
"""

from __future__ import annotations

import argparse
import json
import resource
import statistics
import sys
import threading
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "benchmarks"))


def rss_mib() -> float:
    for line in open("/proc/self/status"):
        if line.startswith("VmRSS:"):
            return int(line.split()[1]) / 1024
    return float("nan")


def renderer_alone(target, repeats: int) -> dict:
    """Seconds of the lowest level's frame and of a full one, from the first val camera."""
    from toolkit.viewer.frames import Levels

    cam = ([c for c in target.content.cameras if c.split == "val"] or target.content.cameras)[0]
    r, aspect = target.renderer, cam.width / cam.height
    t0 = time.perf_counter()
    r.render(cam.c2w, cam.fov_y, aspect, cam.height)
    first_full = time.perf_counter() - t0
    for h in (cam.height // 4, cam.height // 2, cam.height):  # sizes enough for the frame-cost line
        r.render(cam.c2w, cam.fov_y, aspect, h)
    levels = Levels(cam.height)
    levels.fit(r.cost_model(), aspect)
    times = {"lowest": [], "full": []}
    for _ in range(repeats):
        for name, h in (("lowest", levels.lowest), ("full", cam.height)):
            t0 = time.perf_counter()
            r.render(cam.c2w, cam.fov_y, aspect, h)
            times[name].append(time.perf_counter() - t0)
    fixed, per_ray = r.cost_model()
    return {"height": cam.height, "lowest_height": levels.lowest, "first_full_s": round(first_full, 3),
            "frame_fixed_s": round(fixed, 4), "ray_us": round(per_ray * 1e6, 2),
            "lowest_frame_s": round(statistics.median(times["lowest"]), 3),
            "full_frame_s": round(statistics.median(times["full"]), 3)}


def through_browser(viewer) -> dict:
    from tests.viewer.browser import launch_browser
    from tests.viewer.test_live_viewer import Page

    pw, browser = launch_browser()
    try:
        page = Page(browser, viewer.url)
        first = page.wait_for("BackgroundImageMessage", after=page.opened, timeout=60)
        page.page.wait_for_timeout(3000)
        sent0, t0 = viewer.frames_sent, time.monotonic()
        mouse = page.page.mouse
        mouse.move(150, 300)
        mouse.down()
        for i in range(60):  # 60 small moves (3 s at least; longer when the browser is busy)
            mouse.move(150 + 3 * (i % 30), 300 + (i % 5))
            page.page.wait_for_timeout(50)
        mouse.up()
        up = time.monotonic()
        moving = page.count("BackgroundImageMessage", after=t0) - page.count("BackgroundImageMessage", after=up)
        refined = _until_full(viewer, page, up)
        return {"first_image_s": round(first, 3), "turning_s": round(up - t0, 2), "images_while_moving": moving,
                "moving_images_per_s": round(moving / (up - t0), 2), "frames_rendered_while_moving": viewer.frames_sent - sent0,
                "mouse_up_to_full_s": None if refined is None else round(refined, 3), "console_errors": len(page.errors)}
    finally:
        browser.close()
        pw.stop()


def _until_full(viewer, page, since: float, timeout: float = 20.0):
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        views = list(viewer._views.values())
        if views and views[0].height == viewer.levels.full and views[0].sent_at >= since:
            page.page.wait_for_timeout(50)
            return views[0].sent_at - since
        page.page.wait_for_timeout(20)
    return None


def _serve(viewer, stop) -> None:
    """What ``toolkit view`` does: poll, and sleep a little when nothing needed rendering."""
    while not stop.is_set():
        if viewer.poll() == 0.0:
            time.sleep(0.005)


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--checkpoint", default="/tmp/toolkit_bench_viewer/alone/checkpoint.pt")
    p.add_argument("--repeats", type=int, default=5)
    p.add_argument("--out", default=str(ROOT / "benchmarks" / "results"))
    args = p.parse_args()
    from reference_throughput import recorded

    from toolkit.viewer.server import Viewer
    from toolkit.viewer.targets import open_target

    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    with recorded(out / "viewer_latency_reference.json") as ref:
        target = open_target(args.checkpoint)
        alone = renderer_alone(target, args.repeats)
        before = rss_mib()
        viewer = Viewer(target.content, target.renderer, port=0)
        stop = threading.Event()
        loop = threading.Thread(target=_serve, args=(viewer, stop))
        loop.start()
        browser = through_browser(viewer)
        stop.set()
        loop.join()
        viewer.close()
        result = {"checkpoint": str(args.checkpoint), "renderer_alone": alone, "browser": browser,
                  "viewer_rss_mib": round(rss_mib() - before, 1),
                  "process_max_rss_mib": round(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024), "reference": ref}
    (out / "viewer_latency.json").write_text(json.dumps(result, indent=1) + "\n")
    print(json.dumps({k: v for k, v in result.items() if k != "reference"}, indent=1))


if __name__ == "__main__":
    main()
