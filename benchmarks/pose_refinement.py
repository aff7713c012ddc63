"""Pose refinement on Lego with perturbed training poses: val PSNR and rotation error against training seconds.

Three runs of the same model and budget: on the clean poses, on seeded perturbed poses (each camera
turned by ``--rotation-deg`` about a random axis, its centre moved by ``--translation`` of its
distance to the scene centre in a random direction) without refinement, and on the perturbed poses
with ``refine_poses``. Each run's val PSNR curve comes from its ``metrics.csv`` (the refined run
validates with the val cameras moved into its frame); the rotation error of the training cameras
(mean over frames, after a similarity alignment to the clean poses) from the refined run's
``cameras.csv``. At the end every run is evaluated on all val views with ``align_poses`` (and, with
``--align-steps``, the per-view photometric alignment too).

    python benchmarks/pose_refinement.py --seconds 300          # the issue's 5-minute runs
    python benchmarks/pose_refinement.py --steps 300 --tag short   # a check on a shared machine

Writes ``benchmarks/results/pose_refinement[_TAG].csv`` (curves), ``..._summary.json`` and ``.png``.
"""

from __future__ import annotations

import argparse
import csv
import json
import os
import sys
import time
from pathlib import Path

import torch

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from toolkit.camera_opt import perturb_poses, pose_errors  # noqa: E402
from toolkit.cameras import Cameras  # noqa: E402
from toolkit.data import Split, load_dataset  # noqa: E402
from toolkit.pipelines.camera_refine import scene_centre  # noqa: E402
from toolkit.pipelines.commands import POSE_FLAGS  # noqa: E402
from toolkit.pipelines.evaluate import evaluate_checkpoint  # noqa: E402
from toolkit.pipelines.train_nerf import train_nerf  # noqa: E402


def perturbed_dataset(data, rotation_deg, translation, seed):
    ds = load_dataset(data)
    clean = ds.train.cameras
    noisy = perturb_poses(clean.c2w, rotation_deg, translation, seed=seed, center=scene_centre(ds.aabb))
    ds.train = Split(Cameras(clean.K, noisy, clean.height, clean.width), ds.train.images)
    ds.extras = dict(ds.extras, reference_c2ws=clean.c2w.clone())
    return ds, clean.c2w


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--data", default=str(ROOT.parent / "shared" / "data" / "lego_200x200.npz"))
    p.add_argument("--seconds", type=float, default=300.0, help="training seconds per run")
    p.add_argument("--steps", type=int, help="a step budget instead (same work whatever the machine's load; the lr decays over it)")
    p.add_argument("--rotation-deg", type=float, default=3.0)
    p.add_argument("--translation", type=float, default=0.03, help="fraction of the camera distance")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--model", default="fast")
    p.add_argument("--settings", default="{}", help='JSON of model settings for every run, e.g. \'{"upsample_steps": [300]}\'')
    p.add_argument("--pose-lr", type=float)
    p.add_argument("--pose-lr-final", type=float)
    p.add_argument("--pose-warmup-steps", type=int)
    p.add_argument("--pose-weight", type=float)
    p.add_argument("--pose-pivot", choices=("scene", "camera"))
    p.add_argument("--pose-zero-mean", action=argparse.BooleanOptionalAction, default=None)
    p.add_argument("--val-every", type=int, default=50)
    p.add_argument("--val-views", type=int, default=3)
    p.add_argument("--align-steps", type=int, default=0, help="also report the per-view photometric alignment")
    p.add_argument("--runs", default="clean,perturbed,refined,clean_refined",
                   help="clean_refined: refinement on the clean poses (it should change little)")
    p.add_argument("--tag", default="")
    p.add_argument("--update", action="store_true",
                   help="keep the other runs of an existing results file and replace only the runs named by --runs")
    p.add_argument("--work", default="/tmp/pose_refinement_runs")
    args = p.parse_args(argv)
    if not Path(args.data).exists():
        sys.exit(f"no dataset at {args.data} (pass --data)")
    torch.set_num_threads(int(os.environ.get("OMP_NUM_THREADS", "1")))
    settings = {k: getattr(args, f) for f, k in POSE_FLAGS.items() if getattr(args, f) is not None}  # as toolkit train reads them
    suffix = f"_{args.tag}" if args.tag else ""
    results = ROOT / "benchmarks" / "results"
    results.mkdir(parents=True, exist_ok=True)
    noisy_ds, clean_c2w = perturbed_dataset(args.data, args.rotation_deg, args.translation, args.seed)
    initial = pose_errors(noisy_ds.train.cameras.c2w, clean_c2w)
    # the machine's reference throughputs before and after the runs (figures compare within one machine)
    sys.path.insert(0, str(Path(__file__).resolve().parent))
    from reference_throughput import recorded

    with recorded(results / f"pose_refinement{suffix}_reference.json", torch.get_num_threads()) as reference:
        curves, summary = run_all(args, settings, suffix, results, noisy_ds, clean_c2w, initial, reference)
    write_outputs(curves, summary, results, suffix)  # with the throughputs after the runs


def run_all(args, settings, suffix, results, noisy_ds, clean_c2w, initial, reference):
    curves, summary = [], {"args": vars(args), "pose_settings": settings, "reference_throughputs": reference,
                           "load_before": os.getloadavg(),
                           "initial_rotation_error_deg": float(initial["rotation_deg"].mean()),
                           "initial_translation_error": float(initial["translation"].mean()), "runs": {}}
    if args.update and (results / f"pose_refinement{suffix}_summary.json").exists():
        rerun = set(args.runs.split(","))
        old = json.loads((results / f"pose_refinement{suffix}_summary.json").read_text())
        summary["runs"] = {k: v for k, v in old["runs"].items() if k not in rerun}
        summary["earlier"] = {k: old[k] for k in ("args", "pose_settings", "reference_throughputs") if k in old}
        with open(results / f"pose_refinement{suffix}.csv") as fh:
            curves = [{k: (float(v) if v not in ("", None) and k != "run" else v) for k, v in r.items()}
                      for r in csv.DictReader(fh) if r["run"].removesuffix("_pose") not in rerun]
    for run in args.runs.split(","):
        if run.startswith("clean"):
            ds = load_dataset(args.data)
            ds.extras = dict(ds.extras, reference_c2ws=clean_c2w.clone())
        else:
            ds = noisy_ds
        refine = run in ("refined", "clean_refined")
        out = Path(args.work) / f"{run}{suffix}"
        t0 = time.time()
        res = train_nerf(ds, {"model": args.model, **json.loads(args.settings)}, out, steps=args.steps, minutes=None if args.steps else args.seconds / 60.0, val_every=args.val_every,
                         val_views=args.val_views, checkpoint_minutes=None, overwrite=True, seed=args.seed, progress=False,
                         refine_poses=refine, pose_settings=settings if refine else None)
        wall = time.time() - t0
        for row in res.history:
            if row.get("val_psnr") is not None:
                curves.append({"run": run, "step": row["step"], "seconds": row["seconds"], "val_psnr": row["val_psnr"],
                               "rotation_error_deg": "", "translation_error": ""})
        if refine:
            with open(out / "cameras.csv") as fh:
                for r in csv.DictReader(fh):
                    curves.append({"run": f"{run}_pose", "step": int(r["step"]), "seconds": float(r["seconds"]),
                                   "val_psnr": "", "rotation_error_deg": float(r["rotation_error_deg"]),
                                   "translation_error": float(r["translation_error"])})
        ev = evaluate_checkpoint(out / "checkpoint.pt", args.data, "val", align_poses=True, notes=open(os.devnull, "w"))
        info = {"steps": res.step, "train_seconds": res.seconds, "wall_seconds": wall, "val_psnr_aligned": ev["psnr"],
                "val_ssim_aligned": ev["ssim"], "load_after": os.getloadavg()}
        if args.align_steps:
            ev2 = evaluate_checkpoint(out / "checkpoint.pt", args.data, "val", align_poses=True, align_steps=args.align_steps,
                                      notes=open(os.devnull, "w"))
            info["val_psnr_photometric_aligned"] = ev2["psnr"]
        if refine:
            ck = torch.load(out / "checkpoint.pt", weights_only=True)
            err = pose_errors(ck["camera"]["refined_c2ws"], clean_c2w)
            info["final_rotation_error_deg"] = float(err["rotation_deg"].mean())
            info["final_translation_error"] = float(err["translation"].mean())
            if run == "refined":
                info["rotation_error_reduction"] = summary["initial_rotation_error_deg"] / max(info["final_rotation_error_deg"], 1e-12)
        summary["runs"][run] = info
        print(run, json.dumps(info), flush=True)
        write_outputs(curves, summary, results, suffix)  # after every run: a stopped benchmark keeps what it measured
    return curves, summary


def write_outputs(curves, summary, results, suffix):
    with open(results / f"pose_refinement{suffix}.csv", "w", newline="") as fh:
        w = csv.DictWriter(fh, fieldnames=["run", "step", "seconds", "val_psnr", "rotation_error_deg", "translation_error"])
        w.writeheader()
        w.writerows(curves)
    with open(results / f"pose_refinement{suffix}_summary.json", "w") as fh:
        json.dump(summary, fh, indent=2)
    plot(curves, summary, results / f"pose_refinement{suffix}.png")


def plot(curves, summary, path):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (a, b) = plt.subplots(1, 2, figsize=(11, 4))
    for run in ("clean", "perturbed", "refined", "clean_refined"):
        rows = [r for r in curves if r["run"] == run]
        if rows:
            line, = a.plot([r["seconds"] for r in rows], [r["val_psnr"] for r in rows], label=run, marker=".")
            end = summary["runs"].get(run, {})
            if "val_psnr_photometric_aligned" in end:  # the final score with each view's pose fitted too
                a.plot([end["train_seconds"]], [end["val_psnr_photometric_aligned"]], marker="*", ms=12, ls="",
                       color=line.get_color())
    a.set_xlabel("training seconds")
    a.set_ylabel("val PSNR, dB (aligned; *: each view fitted)")
    a.legend()
    a.grid(alpha=0.3)
    rows = [r for r in curves if r["run"] == "refined_pose"]
    clean_rows = [r for r in curves if r["run"] == "clean_refined_pose"]
    if clean_rows:
        b.plot([r["seconds"] for r in clean_rows], [max(r["rotation_error_deg"], 1e-4) for r in clean_rows],
               label="clean_refined (drift)", marker=".")
    zm_rows = [r for r in curves if r["run"] == "refined_zero_mean_pose"]  # an earlier pass with zero_mean, if kept
    if zm_rows:
        b.plot([r["seconds"] for r in zm_rows], [r["rotation_error_deg"] for r in zm_rows], label="refined, zero_mean", marker=".")
    if rows:  # the perturbed runs (a clean-only pass has neither)
        secs = [0.0] + [r["seconds"] for r in rows]
        b.plot(secs, [summary["initial_rotation_error_deg"]] + [r["rotation_error_deg"] for r in rows], label="refined", marker=".")
    if "perturbed" in summary["runs"] or rows:
        b.axhline(summary["initial_rotation_error_deg"], color="gray", ls="--", label="perturbed (no refinement)")
    b.set_yscale("log")
    b.set_xlabel("training seconds")
    b.set_ylabel("mean rotation error of training cameras (deg)")
    b.legend()
    b.grid(alpha=0.3, which="both")
    a_ = summary["args"]
    fig.suptitle(f"Lego, {a_['model']}, perturbation {a_['rotation_deg']} deg / {100 * a_['translation']:.0f} % (seed {a_['seed']})")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


if __name__ == "__main__":
    main()
