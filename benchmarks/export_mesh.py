"""Mesh export: accuracy against a known surface, time and peak memory at 256^3 and 512^3, and Lego.

1. Accuracy: spheres whose level set is known in closed form (a smooth one, density
   ``2000 sigmoid((0.6 - |x|) / 0.05)``, and a hard one, 2000 inside and 0 outside), exported at
   several resolutions over ``[-1, 1]^3`` at the half-opacity level ``ln 2 / voxel``; the symmetric
   Chamfer distance (mesh vertices to the sphere, sphere points to the mesh), in voxels.
2. Cost: :func:`toolkit.export.extract_mesh` of the demo scene's closed-form density
   (:class:`toolkit.data.demo_scene.AnalyticScene`) over ``[-1.2, 1.2]^3`` at 256^3 and 512^3, each
   in a child process of its own so that ``peak_rss_mib`` (``ru_maxrss``) is that export's; the
   float32 volume alone is 64 MiB and 512 MiB. ``tracemalloc`` sees numpy's and Python's
   allocations (the volume, marching cubes' output), not torch's. The level is 25, half the
   scene's peak density: ``ln 2 / voxel`` is above the peak (50) from 256^3 on.
3. Lego (``--checkpoint``, a ``--model fast`` run on ``lego_200x200.npz``): meshes at fractions of
   ``ln 2 / voxel`` (the default level, ``-ln(0.9) / voxel``, is 0.152 of it), its depth rendered with pyvista from every val camera (:func:`toolkit.export.render_mesh`)
   against the field's depth normalised by opacity where the opacity is above 0.5: median and 90th
   percentile of the absolute difference, in scene units, and the share of those pixels the mesh
   misses.

Writes ``<out>/export_mesh.md`` (and prints it). Usage (from the repository root)::

    OMP_NUM_THREADS=1 python benchmarks/export_mesh.py --checkpoint runs/lego-fast/checkpoint.pt
"""

from __future__ import annotations

import argparse
import json
import math
import os
import platform
import resource
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))


def _uptime() -> str:
    try:
        return subprocess.run(["uptime"], capture_output=True, text=True).stdout.strip()
    except OSError:
        return "load: " + ", ".join(f"{v:.2f}" for v in os.getloadavg())


def accuracy(resolutions) -> list:
    import numpy as np
    import torch

    from toolkit.export import extract_mesh

    R, EDGE, BIG = 0.6, 0.05, 2000.0
    smooth = lambda x: BIG * torch.sigmoid((R - x.norm(dim=-1)) / EDGE)
    hard = lambda x: BIG * (x.norm(dim=-1) < R).float()
    n = 20000
    i = np.arange(n) + 0.5
    phi, theta = np.arccos(1 - 2 * i / n), math.pi * (1 + 5 ** 0.5) * i
    unit = np.stack([np.cos(theta) * np.sin(phi), np.sin(theta) * np.sin(phi), np.cos(phi)], -1)
    rows = []
    for name, fn in (("smooth", smooth), ("hard", hard)):
        for res in resolutions:
            mesh = extract_mesh(fn, [-1, -1, -1, 1, 1, 1], res)
            h, level = float(mesh.field_data["voxel"][0]), float(mesh.field_data["level"][0])
            r = R - EDGE * math.log(level / (BIG - level)) if name == "smooth" else R
            to_surface = np.abs(np.linalg.norm(mesh.points, axis=1) - r)
            _, closest = mesh.find_closest_cell(r * unit, return_closest_point=True)
            to_mesh = np.linalg.norm(closest - r * unit, axis=1)
            rows.append({"sphere": name, "resolution": res, "voxel": h, "level": level, "true_radius": r,
                         "chamfer_voxels": 0.5 * (to_surface.mean() + to_mesh.mean()) / h,
                         "max_vertex_error_voxels": to_surface.max() / h})
    return rows


def cost_child(resolution: int, chunk: int) -> dict:
    import tracemalloc

    import torch

    from toolkit.data.demo_scene import AnalyticScene
    from toolkit.export import extract_mesh, sample_density

    import pyvista  # noqa: F401  (imported before timing: it takes seconds)
    import skimage.measure  # noqa: F401

    torch.set_num_threads(int(os.environ.get("OMP_NUM_THREADS", "1")))
    scene = AnalyticScene()
    box = [-1.2, -1.2, -1.2, 1.2, 1.2, 1.2]
    extract_mesh(scene.density, box, 8, level=25.0)  # warm-up: first calls load VTK's filters
    base_rss = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024  # interpreter, torch, VTK
    tracemalloc.start()
    t0 = time.perf_counter()
    with torch.no_grad():
        vol, _ = sample_density(scene.density, box, resolution, chunk)
    sample_s = time.perf_counter() - t0
    del vol
    tracemalloc.reset_peak()
    t0 = time.perf_counter()
    with torch.no_grad():
        mesh = extract_mesh(scene.density, box, resolution, level=25.0, chunk=chunk)
    total_s = time.perf_counter() - t0
    _, peak = tracemalloc.get_traced_memory()
    return {"resolution": resolution, "vertices": mesh.n_points, "faces": mesh.n_cells, "sample_s": round(sample_s, 2),
            "export_s": round(total_s, 2),
            "volume_mib": round(resolution ** 3 * 4 / 2 ** 20, 1), "tracemalloc_peak_mib": round(peak / 2 ** 20, 1),
            "peak_rss_mib": round(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024, 1),
            "rss_before_mib": round(base_rss, 1), "chunk": chunk}


def lego(checkpoint: str, resolution: int, views: int, fractions, figure=None) -> dict:
    import numpy as np
    import torch

    from toolkit.data import load_dataset
    from toolkit.errors import ToolkitError
    from toolkit.export import default_level, mesh_from_volume, render_mesh, sample_density
    from toolkit.export.commands import scene_box
    from toolkit.pipelines.render import model_from_checkpoint

    torch.set_num_threads(int(os.environ.get("OMP_NUM_THREADS", "1")))
    model, ckpt = model_from_checkpoint(checkpoint)
    box = scene_box(None, ckpt)
    t0 = time.perf_counter()
    with torch.no_grad():
        vol, h = sample_density(model.density, box, resolution)
    sample_s = time.perf_counter() - t0
    scene = ckpt["scene"]
    ds = load_dataset(scene["data"])
    val = ds.split("val")
    n = min(views, len(val))
    fields = []
    for i in range(n):  # the field's depth, once per view
        out = model.render_image(val.cameras, i, ds.near, ds.far, ("depth", "opacity"))
        acc = out["opacity"][..., 0].numpy()
        fields.append((out["depth"][..., 0].numpy() / np.maximum(acc, 1e-6), acc > 0.5))
    rows = []
    pictures = [("val view 0", (val.images[0].numpy() * 255).astype(np.uint8))] if val.images is not None else []
    for frac in fractions:
        level = frac * default_level(h)
        t0 = time.perf_counter()
        try:
            mesh = mesh_from_volume(vol, box[:3], h, level)
        except ToolkitError as e:
            rows.append({"fraction": frac, "level": level, "error": str(e)})
            continue
        mc_s = time.perf_counter() - t0
        errs, missed, opaque = [], 0, 0
        for i, (field, m) in enumerate(fields):
            image, mdepth = render_mesh(mesh, val.cameras.c2w[i].numpy(), val.cameras.K[i].numpy(), val.cameras.height,
                                    val.cameras.width)
            opaque += int(m.sum())
            hit = m & np.isfinite(mdepth)
            missed += int((m & ~np.isfinite(mdepth)).sum())
            errs.append(np.abs(mdepth[hit] - field[hit]))
            if i == 0:
                pictures.append((f"mesh at level {level:.1f}: misses {100 * (m & ~np.isfinite(mdepth)).sum() / max(1, m.sum()):.0f} %"
                                 " of the opaque pixels", image))
        e = np.concatenate(errs)
        rows.append({"fraction": frac, "level": level, "vertices": mesh.n_points, "faces": mesh.n_cells,
                     "marching_cubes_s": mc_s, "opaque_pixels": opaque, "median": float(np.median(e)) if e.size else float("nan"),
                     "p90": float(np.percentile(e, 90)) if e.size else float("nan"), "missed": missed / max(1, opaque)})
    if figure is not None and pictures:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt

        fig, axes = plt.subplots(1, len(pictures), figsize=(3.2 * len(pictures), 3.6))
        for ax, (title, img) in zip(np.atleast_1d(axes), pictures):
            ax.imshow(img)
            ax.set_title(title, fontsize=7)
            ax.axis("off")
        fig.tight_layout()
        fig.savefig(figure, dpi=110)
        plt.close(fig)
    hist = ckpt.get("history") or []
    val_psnr = next((r.get("val_psnr") for r in reversed(hist) if r.get("val_psnr") not in (None, "")), None)
    return {"checkpoint": checkpoint, "train_step": ckpt.get("step"), "train_seconds": round(float(ckpt.get("seconds", 0)), 1),
            "val_psnr": val_psnr, "box": box, "resolution": resolution, "voxel": h, "sample_s": round(sample_s, 1),
            "views": n, "rows": rows}


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--out", default=str(ROOT / "benchmarks" / "results"))
    p.add_argument("--resolutions", default="256,512")
    p.add_argument("--accuracy-resolutions", default="32,64,128,256")
    p.add_argument("--chunk", type=int, default=262144)
    p.add_argument("--checkpoint", help="a --model fast run on Lego (optional)")
    p.add_argument("--lego-resolution", type=int, default=256)
    p.add_argument("--views", type=int, default=10)
    p.add_argument("--level-fractions", default="1,0.5,0.25,0.125", help="Lego levels, as fractions of ln 2 / voxel")
    p.add_argument("--note", help="a line for the report, e.g. how the checkpoint was trained")
    p.add_argument("--skip-synthetic", action="store_true", help="only the Lego part (prints it, writes nothing)")
    p.add_argument("--child", type=int, help=argparse.SUPPRESS)
    args = p.parse_args()
    if args.child:
        print(json.dumps(cost_child(args.child, args.chunk)))
        return
    load_before = _uptime()
    if args.skip_synthetic:
        print(json.dumps(lego(args.checkpoint, args.lego_resolution, args.views,
                              [float(f) for f in args.level_fractions.split(",")]), indent=1))
        return
    acc = accuracy([int(r) for r in args.accuracy_resolutions.split(",")])
    costs = []
    for res in (int(r) for r in args.resolutions.split(",")):
        proc = subprocess.run([sys.executable, __file__, "--child", str(res), "--chunk", str(args.chunk)],
                              capture_output=True, text=True, env=dict(os.environ, PYVISTA_OFF_SCREEN="true"))
        if proc.returncode:
            raise SystemExit(proc.stderr)
        costs.append(json.loads(proc.stdout.strip().splitlines()[-1]))
        print(costs[-1], flush=True)
    fractions = [float(f) for f in args.level_fractions.split(",")]
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    lg = lego(args.checkpoint, args.lego_resolution, args.views, fractions, out / "export_mesh_lego.png") if args.checkpoint else None
    load_after = _uptime()
    threads = os.environ.get("OMP_NUM_THREADS", "(unset)")
    lines = ["# Mesh export: accuracy, cost, Lego", "",
             f"Measured by `OMP_NUM_THREADS={threads} python benchmarks/export_mesh.py"
             f"{' --checkpoint ' + args.checkpoint if args.checkpoint else ''}` on {platform.processor() or platform.machine()}, "
             f"{os.cpu_count()} cores shared with other work, CPU only.", "",
             f"- load before: `{load_before}`", f"- load after: `{load_after}`", ""] + ([args.note, ""] if args.note else []) + [
             "## Accuracy against a known surface (default level ln 2 / voxel, box [-1, 1]^3)", "",
             "| sphere | resolution | voxel | level | true radius | Chamfer (voxels) | max vertex error (voxels) |",
             "|---|---|---|---|---|---|---|"]
    for r in acc:
        lines.append(f"| {r['sphere']} | {r['resolution']} | {r['voxel']:.5f} | {r['level']:.1f} | {r['true_radius']:.4f} | "
                     f"{r['chamfer_voxels']:.3f} | {r['max_vertex_error_voxels']:.3f} |")
    lines += ["", "## Time and memory (demo scene's closed-form density, level 25, box [-1.2, 1.2]^3)", "",
              "| resolution | vertices | faces | density sampling s | whole export s | float32 volume MiB | "
              "tracemalloc peak MiB | RSS before sampling MiB | peak RSS MiB |", "|---|---|---|---|---|---|---|---|---|"]
    for c in costs:
        lines.append(f"| {c['resolution']}^3 | {c['vertices']} | {c['faces']} | {c['sample_s']} | "
                     f"{c['export_s']} | {c['volume_mib']} | {c['tracemalloc_peak_mib']} | {c['rss_before_mib']} | {c['peak_rss_mib']} |")
    lines += ["", f"Density queries in chunks of {args.chunk} points; the sampling time is measured in a separate pass "
              "before the export (the export repeats it); the rest of the export is marching cubes and the mesh's normals. "
              "Each resolution runs in a child process of its own; 'RSS before sampling' is its peak after the imports "
              "and a tiny warm-up export (interpreter, torch, VTK)."]
    if lg:
        lines += ["", "## Lego: the mesh's depth against the field's", "",
                  f"Checkpoint `{lg['checkpoint']}`: `--model fast`, {lg['train_step']} steps, {lg['train_seconds']} s of "
                  f"training, val PSNR {lg['val_psnr']} dB. Density sampled at {lg['resolution']} samples along the box "
                  f"{lg['box']} (voxel {lg['voxel']:.4f}) in {lg['sample_s']} s; meshes at several levels (the first is "
                  f"the default, ln 2 / voxel), each rendered with pyvista from {lg['views']} val cameras and compared, on "
                  "the pixels where the field's opacity is above 0.5, with the field's depth / opacity (scene units; the "
                  "cameras are about 4 from the centre).", "",
                  "| level | fraction of default | vertices | faces | opaque pixels | median abs depth error | "
                  "90th percentile | share of those pixels the mesh misses |", "|---|---|---|---|---|---|---|---|"]
        for r in lg["rows"]:
            if "error" in r:
                lines.append(f"| {r['level']:.1f} | {r['fraction']} | {r['error']} | | | | | |")
                continue
            lines.append(f"| {r['level']:.1f} | {r['fraction']} | {r['vertices']} | {r['faces']} | {r['opaque_pixels']} | "
                         f"{r['median']:.4f} ({r['median'] / lg['voxel']:.2f} voxels) | {r['p90']:.4f} "
                         f"({r['p90'] / lg['voxel']:.1f} voxels) | {100 * r['missed']:.1f} % |")
        lines += ["", "![Lego val view 0 and the meshes at each level, rendered by pyvista](export_mesh_lego.png)"]
    text = "\n".join(lines) + "\n"
    from toolkit._atomic import atomic_path

    with atomic_path(out / "export_mesh.md") as tmp:
        Path(tmp).write_text(text)
    print(text)


if __name__ == "__main__":
    main()
