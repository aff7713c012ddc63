"""What total variation adds to a `fast` training step on Lego 200x200: the step's forward, backward
and optimizer times with ``tv_weight`` / ``tv_color_weight`` off and on, each after ``--warmup``
steps (the grids are at their final resolution by then), averaged over ``--steps`` steps.

    python benchmarks/tv_step_cost.py --data ../shared/data/lego_200x200.npz --tv 1e-3 --tv-color 1e-2

Prints one line per setting; the machine's reference throughputs are printed first.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "benchmarks"))


def step_times(ds, cfg: dict, warmup: int, steps: int) -> dict:
    """Mean milliseconds of a step's phases over ``steps`` steps after ``warmup``."""
    import torch

    from toolkit import value_checks
    from toolkit.data import PixelRaySampler
    from toolkit.models import build_model

    torch.manual_seed(0)
    model = build_model(cfg)
    opt = model.make_optimizer(float(cfg["lr"]))
    train = ds.split("train")
    gen = torch.Generator().manual_seed(0)
    sampler = PixelRaySampler(train.images, train.cameras, ds.near, ds.far, gen)
    sums = dict.fromkeys(("forward", "backward", "optimizer", "step"), 0.0)
    for n in range(1, warmup + steps + 1):
        t0 = time.perf_counter()
        model.before_step(n, opt, None)
        with value_checks(False):
            rays, target = sampler.sample(int(cfg["batch_rays"]))
        t1 = time.perf_counter()
        loss = sum(model.loss_dict(model(rays, outputs=("rgb",), generator=gen), target).values())
        t2 = time.perf_counter()
        opt.zero_grad(set_to_none=True)
        loss.backward()
        t3 = time.perf_counter()
        opt.step()
        t4 = time.perf_counter()
        if n > warmup:
            for k, v in zip(sums, (t2 - t1, t3 - t2, t4 - t3, t4 - t0)):
                sums[k] += 1000 * v / steps
    return {"resolution": list(model.field.resolution), **{k: round(v, 1) for k, v in sums.items()}}


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--data", default=str(ROOT.parent / "shared" / "data" / "lego_200x200.npz"))
    p.add_argument("--tv", type=float, default=1e-3, help="tv_weight of the second setting")
    p.add_argument("--tv-color", type=float, default=1e-2, help="tv_color_weight of the second setting")
    p.add_argument("--warmup", type=int, default=400)
    p.add_argument("--steps", type=int, default=30)
    p.add_argument("--threads", type=int, default=2)
    args = p.parse_args(argv)
    import torch

    from reference_throughput import format_reference, reference_throughputs
    from toolkit.data import load_dataset
    from toolkit.models import model_config

    torch.set_num_threads(args.threads)
    print(format_reference(reference_throughputs(args.threads)))
    ds = load_dataset(args.data)
    # one upsample, at step 150: the grids are at their final 192^3 after the warm-up
    for tv, tv_color in ((0.0, 0.0), (args.tv, args.tv_color)):
        cfg = model_config("fast", tv_weight=tv, tv_color_weight=tv_color, upsample_fractions=[])
        print(f"tv_weight={tv:g} tv_color_weight={tv_color:g}:", step_times(ds, cfg, args.warmup, args.steps), flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
