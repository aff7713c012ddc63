"""What watching a run costs: ``toolkit train`` alone, with ``--viewer`` and nobody connected, and with
one browser connected (headless chromium, turning the view for 2 s in every 10 s).

Each run is its own process (``toolkit train DATA --model fast --minutes M``), so its steps, val PSNR
and peak memory (max RSS) are its own. Writes ``<out>/viewer_training.csv`` and
``viewer_training_reference.json`` (the machine's reference throughputs before and after).

The browser renders the page in software (no GPU here), on the same 2 cores as the trainer: its
WebGL work is counted in the connected run's cost, as it would be on a laptop without a GPU.

Usage: ``python benchmarks/viewer_training.py --minutes 5``
"""

from __future__ import annotations

import argparse
import csv
import json
import os
import signal
import subprocess
import sys
import threading
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "benchmarks"))


def watch(url: str, stop: threading.Event, stats: dict) -> None:
    """A browser on ``url`` that turns the view for 2 s in every 10 s until ``stop``; counts frames received."""
    from tests.viewer.browser import launch_browser, viser_messages

    pw, browser = launch_browser()
    page = browser.new_page(viewport={"width": 800, "height": 600})
    stats["images"] = 0

    def frame(payload):
        stats["images"] += sum(m.get("type") == "BackgroundImageMessage" for m in viser_messages(payload))

    page.on("websocket", lambda ws: ws.on("framereceived", frame))
    page.goto(url)
    cpu0 = browser_cpu()
    mouse = page.mouse
    while not stop.is_set():
        mouse.move(150, 300)
        mouse.down()
        for i in range(40):  # 2 s of turning
            mouse.move(150 + 4 * (i % 20), 300 + (i % 7))
            page.wait_for_timeout(50)
        mouse.up()
        for _ in range(80):  # 8 s still
            if stop.is_set():
                break
            page.wait_for_timeout(100)
    stats["browser_cpu_s"] = round(browser_cpu() - cpu0, 1)
    browser.close()
    pw.stop()


def browser_cpu() -> float:
    """CPU seconds (user + system) of every chromium process so far."""
    total = 0.0
    for stat in Path("/proc").glob("[0-9]*/stat"):
        try:
            if b"chrom" not in (stat.parent / "cmdline").read_bytes():
                continue
            fields = stat.read_text().rsplit(")", 1)[1].split()
            total += (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")
        except (OSError, ValueError, IndexError):
            continue
    return total


def run(data: str, out_dir: Path, minutes: float, mode: str) -> dict:
    cmd = [sys.executable, "-m", "toolkit", "train", data, "--model", "fast", "--minutes", str(minutes), "--out",
           str(out_dir), "--overwrite", "--quiet", "--val-every", "100000"]
    if mode != "alone":
        cmd += ["--viewer", "--viewer-port", "0"]
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, text=True, cwd=ROOT)
    stop, stats, watcher, summary = threading.Event(), {}, None, ""
    for line in proc.stdout:
        if line.startswith("viewer: http") and mode == "browser":
            watcher = threading.Thread(target=watch, args=(line.split()[1], stop, stats), daemon=True)
            watcher.start()
        if line.startswith(("stopped at", "interrupted at")):
            summary = line.strip()
        if "frames rendered during the run" in line:
            stats["viewer"] = line.strip()
        if "still at" in line or (mode == "alone" and summary):
            break
    stop.set()
    if watcher is not None:
        watcher.join()
    if mode != "alone":
        proc.send_signal(signal.SIGTERM)  # a background job ignores SIGINT
    _, status, usage = os.wait4(proc.pid, 0)
    rows = list(csv.DictReader(open(out_dir / "metrics.csv")))
    last = rows[-1]
    return {"mode": mode, "minutes": minutes, "steps": int(last["step"]), "seconds": float(last["seconds"]),
            "val_psnr": float(last["val_psnr"]) if last.get("val_psnr") else None, "max_rss_mib": round(usage.ru_maxrss / 1024),
            "images_received": stats.get("images", 0), "browser_cpu_s": stats.get("browser_cpu_s"),
            "viewer": stats.get("viewer", ""), "summary": summary}


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--data", default=str(ROOT.parent / "shared" / "data" / "lego_200x200.npz"))
    p.add_argument("--minutes", type=float, default=5.0)
    p.add_argument("--modes", nargs="+", default=["alone", "nobody", "browser"])
    p.add_argument("--work-dir", default="/tmp/toolkit_bench_viewer")
    p.add_argument("--out", default=str(ROOT / "benchmarks" / "results"))
    args = p.parse_args()
    from reference_throughput import recorded

    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    rows = []
    with recorded(out / "viewer_training_reference.json"):
        for mode in args.modes:
            rows.append(run(args.data, Path(args.work_dir) / mode, args.minutes, mode))
            print(json.dumps(rows[-1]), flush=True)
    with open(out / "viewer_training.csv", "w", newline="") as fh:
        w = csv.DictWriter(fh, fieldnames=list(rows[0]))
        w.writeheader()
        w.writerows(rows)
    base = next((r for r in rows if r["mode"] == "alone"), None)
    for r in rows:
        if base and r is not base:
            print(f"{r['mode']}: {r['steps']} steps = {100 * (1 - r['steps'] / base['steps']):+.1f} % fewer than alone; "
                  f"max RSS {r['max_rss_mib'] - base['max_rss_mib']:+d} MiB")


if __name__ == "__main__":
    main()
