"""Per-step metrics of short fixed-step trainings, to compare two revisions of the trainer exactly.

Runs ``fast`` (40 steps, and 20 steps then resumed to 40), ``fast`` with ``refine_poses`` and
``refine_focal`` (30 steps), ``vanilla`` (12 steps at 512 rays) and ``hierarchical`` (4 steps at 256
rays) on one thread with seed 0, and writes every logged row without its ``seconds`` (loss,
train/val PSNR, lr, rays) as JSON. Run it in a checkout of each revision and compare the files::

    git worktree add /tmp/before <rev>
    (cd /tmp/before && PYTHONPATH=$PWD python benchmarks/trainer_equivalence.py DATA before.json)
    PYTHONPATH=$PWD python benchmarks/trainer_equivalence.py DATA after.json
    python benchmarks/trainer_equivalence.py --compare before.json after.json

A refactor that keeps behaviour gives identical rows (results: ``benchmarks/results/structure_round.md``).
"""

import argparse
import json
import sys
import tempfile
from pathlib import Path

import torch

CASES = {
    "fast": ({"model": "fast"}, dict(steps=40, val_every=20, val_views=1)),
    "fast_poses": ({"model": "fast"}, dict(steps=30, val_every=15, val_views=1, refine_poses=True, refine_focal=True)),
    "vanilla": ({"model": "vanilla", "batch_rays": 512}, dict(steps=12, val_every=6, val_views=1)),
    "hier": ({"model": "hierarchical", "batch_rays": 256}, dict(steps=4, val_every=4, val_views=1)),
}


def rows(result) -> list:
    return [{k: v for k, v in row.items() if k != "seconds"} for row in result.history]


def run(data: str, out: str) -> None:
    from toolkit.data import load_dataset
    from toolkit.pipelines.train_nerf import train_nerf

    torch.set_num_threads(1)
    ds = load_dataset(data)
    found = {}
    for name, (cfg, kw) in CASES.items():
        work = Path(tempfile.mkdtemp())
        found[name] = rows(train_nerf(ds, cfg, work / "run", progress=False, log_every=1, **kw))
        if name == "fast":  # stopped at 20 and resumed to 40
            train_nerf(ds, cfg, work / "res", progress=False, log_every=1, **dict(kw, steps=20))
            found["fast_resumed"] = rows(train_nerf(ds, cfg, work / "res", progress=False, log_every=1, resume=True, **kw))
        print(name, found[name][-1], flush=True)
    Path(out).write_text(json.dumps(found, indent=0))


def compare(a: str, b: str) -> int:
    x, y = json.loads(Path(a).read_text()), json.loads(Path(b).read_text())
    same = True
    for name in x:
        equal = x[name] == y.get(name)
        same &= equal
        print(f"{name}: {len(x[name])} rows, {'identical' if equal else 'DIFFERENT'}")
    return 0 if same else 1


if __name__ == "__main__":
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("paths", nargs=2, help="DATA OUT.json, or with --compare two JSON files")
    p.add_argument("--compare", action="store_true")
    args = p.parse_args()
    sys.exit(compare(*args.paths) if args.compare else run(*args.paths))
