"""How far a ``fast`` training step is from what this machine's memory allows.

Measures, in one process and run:

1. the machine: streaming bandwidth (a 256 MB copy, read + write) and the rate of random trilinear
   gathers and scatter-adds from/into a table of the trained grid's size (the corners of random points, as
   ``grid_corners`` makes them), for 1 channel (density) and the colour grid's channels, by torch's
   ``index_select`` / ``index_add_`` and by the fused kernel (:mod:`toolkit.kernels`) where it
   builds; the floor takes the faster of the two (the fused kernel's rate is itself a
   measurement of what this machine's random access allows, not the hardware's limit);
2. the step: the fast model trained ``--warmup`` steps on Lego (so the occupancy grid has carved the
   box), then ``--steps`` steps timed, counting the samples whose density is looked up, those whose
   colour is, and the table rows the optimiser moves. Its schedule is that of a run of ``--warmup +
   --steps`` steps (``before_step`` gets the share spent), so the default's late upsample comes
   during the warm-up and the steps timed are those of its final grid, as most of a run's are; the
   gathers and scatters of point 1 are measured on a table of that grid's size;
3. the floor: each sample's 8 corner reads at the measured gather rate, their gradient at the
   scatter rate, the optimiser's rows streamed (parameter, gradient and two moments, read and
   written) at the measured bandwidth. The step's time over that floor is the ratio
   ``docs/performance.md`` reports.

Writes ``<out>/memory_bound.json`` with the machine's reference throughputs beside.

Usage: ``python benchmarks/memory_bound.py --warmup 1000 --steps 20`` (``--set sparse_adam=true``: other settings)
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "benchmarks"))


def best_of(fn, reps: int = 5) -> float:
    best = float("inf")
    for _ in range(reps):
        t0 = time.perf_counter()
        fn()
        best = min(best, time.perf_counter() - t0)
    return best


def machine(channels: list, samples: int = 2 ** 19, res=(128, 128, 128)) -> dict:
    """Streaming GB/s and random trilinear gathers / scatter-adds a second (corner reads, M a second),
    on a table of ``res`` vertices."""
    import torch

    from toolkit.encodings import grid_corners

    a, b = torch.rand(2 ** 26), torch.empty(2 ** 26)
    stream = 2 * a.numel() * 4 / best_of(lambda: b.copy_(a)) / 1e9
    idx, w = grid_corners(torch.rand(samples, 3), tuple(res))
    flat = idx.reshape(-1)
    out = {"stream_gb_s": round(stream, 2)}
    from toolkit import kernels
    from toolkit.encodings import grid_interpolate

    for C in channels:
        table = torch.rand(res[0] * res[1] * res[2], C)
        src = torch.rand(flat.numel(), C)
        g = best_of(lambda: table.index_select(0, flat))
        s = best_of(lambda: torch.zeros_like(table).index_add_(0, flat, src))
        rates = {"gather": flat.numel() / g, "scatter": flat.numel() / s}
        if kernels.can_fuse(table, idx, w):  # the fused kernel's rates, where it runs: the better of the two counts
            grad = torch.rand(samples, C)
            leaf = table.clone().requires_grad_()
            fg = best_of(lambda: grid_interpolate(table, idx, w))
            fb = best_of(lambda: grid_interpolate(leaf, idx, w).backward(grad)) - fg
            out[f"fused_gather_c{C}_m_s"] = round(flat.numel() / fg / 1e6, 1)
            out[f"fused_scatter_c{C}_m_s"] = round(flat.numel() / max(fb, 1e-9) / 1e6, 1)
            rates = {"gather": max(rates["gather"], flat.numel() / fg), "scatter": max(rates["scatter"], flat.numel() / max(fb, 1e-9))}
        out[f"torch_gather_c{C}_m_s"] = round(flat.numel() / g / 1e6, 1)
        out[f"torch_scatter_c{C}_m_s"] = round(flat.numel() / s / 1e6, 1)
        out[f"gather_c{C}_m_s"] = round(rates["gather"] / 1e6, 1)
        out[f"scatter_c{C}_m_s"] = round(rates["scatter"] / 1e6, 1)
    return out


def step_counts(args) -> dict:
    """Train the fast model, then time ``args.steps`` steps and count what each touches."""
    import torch

    from toolkit import value_checks
    from toolkit.data import PixelRaySampler, load_dataset
    from toolkit.models import build_model, model_config
    from fast_step_profile import parse_set

    torch.manual_seed(0)
    ds = load_dataset(args.data)
    cfg = model_config("fast", **parse_set(args.set))
    model = build_model(cfg)
    opt = model.make_optimizer(float(cfg["lr"]))
    train = ds.split("train")
    gen = torch.Generator().manual_seed(0)
    sampler = PixelRaySampler(train.images, train.cameras, ds.near, ds.far, gen)
    field = model.field
    counts = {"colour": 0}
    rgb_at = field.rgb_at

    def counted(idx, w, d):
        counts["colour"] += idx.shape[0]
        return rgb_at(idx, w, d)

    field.rgb_at = counted

    total = args.warmup + args.steps

    def step(n):
        model.before_step(n, opt, n / total)
        with value_checks(False):
            rays, target = sampler.sample(int(cfg["batch_rays"]))
        loss = sum(model.loss_dict(model(rays, outputs=("rgb",), generator=gen), target).values())
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        return model.samples_evaluated()

    for n in range(1, args.warmup + 1):
        step(n)
    counts["colour"], density, rows, seconds = 0, 0, 0, 0.0
    for n in range(args.warmup + 1, args.warmup + args.steps + 1):
        t0 = time.perf_counter()
        density += step(n)
        seconds += time.perf_counter() - t0
        grad = field.density_grid.table.grad  # the rows a row-sparse Adam moves (counted outside the timing)
        rows += int((grad != 0).any(1).sum()) if grad is not None else 0
    seconds /= args.steps
    return {"step_s": round(seconds, 4), "density_samples": density // args.steps, "colour_samples": counts["colour"] // args.steps,
            "rows_moved": rows // args.steps, "table_rows": field.density_grid.table.shape[0],
            "resolution": list(field.resolution),
            "colour_channels": field.color_grid.out_dim, "sparse_adam": bool(model.sparse_adam)}


def floor(m: dict, s: dict) -> dict:
    """Seconds of the step's memory work at this machine's measured rates."""
    C = s["colour_channels"]
    gathers = 8 * s["density_samples"] / (m["gather_c1_m_s"] * 1e6) + 8 * s["colour_samples"] / (m[f"gather_c{C}_m_s"] * 1e6)
    scatters = 8 * s["density_samples"] / (m["scatter_c1_m_s"] * 1e6) + 8 * s["colour_samples"] / (m[f"scatter_c{C}_m_s"] * 1e6)
    # Adam: parameter, gradient and two moments read and written for each row it moves; a row-sparse
    # Adam also reads the whole gradient once to find them (and a dense one moves every row)
    rows = s["rows_moved"] if s["sparse_adam"] else s["table_rows"]
    scan = s["table_rows"] * (1 + C) * 4 if s["sparse_adam"] else 0
    adam = (8 * rows * (1 + C) * 4 + scan) / (m["stream_gb_s"] * 1e9)
    total = gathers + scatters + adam
    return {"gathers_s": round(gathers, 4), "scatters_s": round(scatters, 4), "optimizer_s": round(adam, 4),
            "floor_s": round(total, 4), "ratio": round(s["step_s"] / total, 1)}


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--data", default=str(ROOT.parent / "shared" / "data" / "lego_200x200.npz"))
    p.add_argument("--warmup", type=int, default=300)
    p.add_argument("--steps", type=int, default=20)
    p.add_argument("--out", default=str(ROOT / "benchmarks" / "results"))
    p.add_argument("--tag", default="memory_bound")
    p.add_argument("--set", nargs="*", default=[], metavar="KEY=VALUE", help="fast settings, values as JSON (sparse_adam=true)")
    args = p.parse_args()
    from reference_throughput import recorded

    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    with recorded(out / f"{args.tag}_reference.json") as ref:
        s = step_counts(args)
        m = machine([1, s["colour_channels"]], res=s["resolution"])
        f = floor(m, s)
    result = {"machine": m, "step": s, "floor": f, "reference": ref}
    (out / f"{args.tag}.json").write_text(json.dumps(result, indent=1) + "\n")
    print(json.dumps({"machine": m, "step": s, "floor": f}, indent=1))
    print(f"step {s['step_s'] * 1e3:.0f} ms against a memory floor of {f['floor_s'] * 1e3:.1f} ms: {f['ratio']}x")


if __name__ == "__main__":
    main()
