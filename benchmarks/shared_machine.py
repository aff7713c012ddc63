"""Training steps on a shared machine: the fast model alone, and beside a second copy of itself, with
torch's default OpenMP waiting, with ``OMP_WAIT_POLICY=PASSIVE`` and with one thread a process.

Each run trains ``toolkit demo``'s generated scene (no data folder) for ``--seconds`` of wall clock in
a child process of its own (the environment variable must be set before torch loads); a pair
starts two at once. Prints, and writes to ``<out>/shared_machine.csv``, the steps each process made.

Usage (from the repository root)::

    python benchmarks/shared_machine.py --seconds 40 --out benchmarks/results
"""

from __future__ import annotations

import argparse
import csv
import os
import subprocess
import sys
import tempfile
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
CHILD = r"""
import sys, torch
sys.path.insert(0, sys.argv[4])
from toolkit.data import load_dataset
from toolkit.pipelines.demo import demo_config
from toolkit.pipelines.train_nerf import train_nerf
torch.set_num_threads(int(sys.argv[3]))
r = train_nerf(load_dataset(sys.argv[1]), demo_config("fast"), sys.argv[2], minutes=float(sys.argv[5]) / 60,
               val_every=10 ** 9, progress=False, seed=0)
print(r.step)
"""
CASES = [  # (name, processes, env, threads)
    ("alone, default", 1, {}, 2),
    ("alone, OMP_WAIT_POLICY=PASSIVE", 1, {"OMP_WAIT_POLICY": "PASSIVE"}, 2),
    ("pair, default", 2, {}, 2),
    ("pair, OMP_WAIT_POLICY=PASSIVE", 2, {"OMP_WAIT_POLICY": "PASSIVE"}, 2),
    ("pair, one thread each", 2, {}, 1),
]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seconds", type=float, default=40.0)
    ap.add_argument("--out", default="benchmarks/results")
    args = ap.parse_args()
    sys.path.insert(0, str(ROOT))
    from toolkit.data.demo_scene import make_demo_dataset

    work = Path(tempfile.mkdtemp(prefix="shared_machine_"))
    data = make_demo_dataset(work / "demo.npz", size=64, seed=0)
    rows = []
    for k, (name, n, env, threads) in enumerate(CASES):
        procs = [subprocess.Popen([sys.executable, "-c", CHILD, str(data), str(work / f"run{k}_{i}"), str(threads),
                                   str(ROOT), str(args.seconds)], env=dict(os.environ, **env),
                                  stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True) for i in range(n)]
        steps = [int(p.communicate()[0].split()[-1]) for p in procs]
        rows.append({"case": name, "processes": n, "threads": threads, "seconds": args.seconds,
                     "steps": " ".join(map(str, steps)), "total_steps": sum(steps), "loadavg_1m": round(os.getloadavg()[0], 2)})
        print(rows[-1], flush=True)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    with open(out / "shared_machine.csv", "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=list(rows[0]))
        w.writeheader()
        w.writerows(rows)
    print(f"wrote {out / 'shared_machine.csv'}")


if __name__ == "__main__":
    main()
