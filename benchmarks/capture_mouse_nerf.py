"""Val PSNR against training seconds on the real capture_mouse photos, for the models a user would try.

The whole user path, from the photos: ``toolkit calibrate`` on ``calibration/`` (6 cm tags),
``toolkit capture`` on ``object/`` (tag 0, 10 cm, width 200), then ``toolkit train`` on the
packaged dataset for each model with a ``--minutes`` budget, validating every ``--val-every``
steps on the held-out photos (the trainer's ``seconds`` column: training time, validation
excluded). Writes ``<out>/<tag>.csv`` (``model,settings,step,seconds,val_psnr``), ``<out>/<tag>.png``
(PSNR against seconds, log scale), ``<out>/<tag>.md`` (the figures at 1, 5 and 15 minutes, and
the machine's reference throughputs measured in the same run) and ``<out>/<tag>_reference.json``
(those throughputs, as every benchmark writes them: ``reference_throughput.recorded``).

Usage (from the repository root)::

    PYTHONPATH=$PWD python benchmarks/capture_mouse_nerf.py --minutes 15 --models fast vanilla --val-every 200 vanilla:40
    PYTHONPATH=$PWD python benchmarks/capture_mouse_nerf.py --minutes 5 --models fast \\
        --set fast:background_model=none --tag capture_mouse_nerf_nobg   # a variant
"""

from __future__ import annotations

import argparse
import csv
import os
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "benchmarks"))


def _toolkit(*args: str) -> None:
    env = dict(os.environ, PYTHONPATH=str(ROOT) + os.pathsep + os.environ.get("PYTHONPATH", ""))
    subprocess.run([sys.executable, "-m", "toolkit", *args], check=True, env=env)


def dataset(data: Path, work: Path, width: int) -> Path:
    """Calibrate and package capture_mouse into ``work`` (reused when already there)."""
    work.mkdir(parents=True, exist_ok=True)
    camera, npz = work / "camera.json", work / f"mouse_{width}.npz"
    if not camera.exists():
        _toolkit("calibrate", str(data / "calibration"), "--tag-size", "0.06", "--out", str(camera), "--quiet")
    if not npz.exists():
        _toolkit("capture", str(data / "object"), "--camera", str(camera), "--tag-id", "0", "--tag-size", "0.1",
                 "--width", str(width), "--out", str(npz), "--quiet")
    return npz


def read_curve(metrics: Path) -> list[dict]:
    with open(metrics) as fh:
        return [{"step": int(r["step"]), "seconds": float(r["seconds"]), "val_psnr": float(r["val_psnr"])}
                for r in csv.DictReader(fh) if r["val_psnr"]]


def at(curve: list[dict], seconds: float):
    """The last validation at or before ``seconds`` (None if none)."""
    before = [r for r in curve if r["seconds"] <= seconds + 1e-6]
    return before[-1] if before else None


def val_every(entries: list[str], model: str) -> str:
    """The validation interval for ``model`` from ``--val-every`` entries (``200`` or ``vanilla:40``).

    >>> val_every(["200", "vanilla:40"], "vanilla"), val_every(["200", "vanilla:40"], "fast")
    ('40', '200')
    """
    default, named = "200", {}
    for e in entries:
        name, _, steps = e.rpartition(":")
        if not steps.isdigit() or int(steps) < 1:
            raise SystemExit(f"--val-every: expected STEPS or MODEL:STEPS with STEPS >= 1, got {e!r}")
        if name:
            named[name] = steps
        else:
            default = steps
    return named.get(model, default)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--data", default=str(ROOT.parent / "shared" / "data" / "capture_mouse"))
    p.add_argument("--models", nargs="+", default=["fast"])
    p.add_argument("--minutes", type=float, default=15.0)
    p.add_argument("--val-every", nargs="+", default=["200"], metavar="[MODEL:]STEPS",
                   help="steps between validations: one number for every model, or MODEL:STEPS for one "
                        "(an MLP preset's step takes seconds and its validation minutes: e.g. vanilla:40)")
    p.add_argument("--width", type=int, default=200)
    p.add_argument("--set", nargs="*", default=[], metavar="MODEL:KEY=VALUE", help="settings for one model's run")
    p.add_argument("--out", default=str(ROOT / "benchmarks" / "results"))
    p.add_argument("--work-dir", default="/tmp/capture_mouse_nerf")
    p.add_argument("--tag", default="capture_mouse_nerf")
    args = p.parse_args(argv)
    data = Path(args.data)
    if not (data / "calibration").is_dir() or not (data / "object").is_dir():
        print(f"capture_mouse not found at {data} (needs calibration/ and object/)", file=sys.stderr)
        return 2
    from reference_throughput import format_reference, recorded

    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    work = Path(args.work_dir)
    rows, summary = [], []
    with recorded(out / f"{args.tag}_reference.json") as reference:  # before and after the runs
        npz = dataset(data, work, args.width)
        for model in args.models:
            settings = [s.split(":", 1)[1] for s in args.set if s.split(":", 1)[0] == model]
            run = work / f"run_{args.tag}_{model}"
            cmd = ["train", str(npz), "--model", model, "--minutes", str(args.minutes),
                   "--val-every", val_every(args.val_every, model), "--out", str(run), "--overwrite", "--quiet"]
            if settings:
                cmd += ["--set", *settings]
            _toolkit(*cmd)
            curve = read_curve(run / "metrics.csv")
            for r in curve:
                rows.append({"model": model, "settings": " ".join(settings), **r})
            marks = {m: at(curve, 60 * m) for m in (1, 5, 15) if m <= args.minutes}
            summary.append((model, " ".join(settings), marks, curve[-1], run))
    ref, ref_after = reference["before"], reference["after"]
    with open(out / f"{args.tag}.csv", "w", newline="") as fh:
        w = csv.DictWriter(fh, fieldnames=["model", "settings", "step", "seconds", "val_psnr"])
        w.writeheader()
        w.writerows(rows)
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6.4, 4.2))
    for model, settings, _, _, run in summary:
        c = read_curve(run / "metrics.csv")
        ax.plot([r["seconds"] for r in c], [r["val_psnr"] for r in c], marker="o", ms=3,
                label=model + (f" ({settings})" if settings else ""))
    ax.set_xscale("log")
    ax.set_xlabel("training seconds (validation excluded)")
    ax.set_ylabel("val PSNR (dB), held-out photos")
    ax.set_title("capture_mouse: PSNR against training time")
    ax.grid(True, alpha=0.3)
    ax.legend()
    fig.tight_layout()
    fig.savefig(out / f"{args.tag}.png", dpi=120)
    lines = [f"# capture_mouse: val PSNR against training time ({args.minutes:g} min per model)", "",
             f"Command: `PYTHONPATH=$PWD python benchmarks/capture_mouse_nerf.py {' '.join(argv or sys.argv[1:])}`", "",
             "Before: " + format_reference(ref), "After: " + format_reference(ref_after), "",
             "| model | settings | " + " | ".join(f"{m} min" for m in (1, 5, 15) if m <= args.minutes) + " | last (step, s) |",
             "|---|---|" + "---:|" * (len([m for m in (1, 5, 15) if m <= args.minutes]) + 1)]
    for model, settings, marks, last, _ in summary:
        cells = [f"{r['val_psnr']:.2f} dB (step {r['step']})" if r else "-" for r in marks.values()]
        lines.append(f"| {model} | {settings or 'defaults'} | " + " | ".join(cells)
                     + f" | {last['val_psnr']:.2f} dB ({last['step']}, {last['seconds']:.0f} s) |")
    (out / f"{args.tag}.md").write_text("\n".join(lines) + "\n")
    print("\n".join(lines))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
