"""Samples per second, forward+backward, of the candidate 3D encodings for the fast field (CPU).

Candidates: a dense 128^3 grid through ``grid_sample`` (the slow baseline of the issue), the dense
grid of :mod:`toolkit.encodings` (gather + ``index_add_``) with the fast field's channel counts
(1 density + 3 colour, or + 12 for SH degree 1), a TensoRF VM factorisation (``grid_sample`` on
three planes and lines), an instant-ngp hash grid (16 levels x 2 features, 2^19 rows) and, for
scale, a small MLP head (32-64-64-4). Writes ``<out>/encoding_throughput.csv``.

Usage: ``python benchmarks/encoding_throughput.py``
"""

from __future__ import annotations

import argparse
import csv
import os
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__)
    p.add_argument("--samples", type=int, default=2 ** 17)
    p.add_argument("--threads", type=int, default=min(os.cpu_count() or 1, 2))
    p.add_argument("--out", default=str(ROOT / "benchmarks" / "results"))
    args = p.parse_args()
    import torch
    from torch.nn import functional as F

    from toolkit.encodings import DenseGrid, MultiResGridEncoding

    torch.set_num_threads(args.threads)
    torch.manual_seed(0)
    N, G = args.samples, 128
    cands = {}
    vol = (torch.randn(1, 4, G, G, G) * 0.1).requires_grad_()
    cands["grid_sample dense 128^3 x4"] = (lambda x: F.grid_sample(vol, (x * 2 - 1).view(1, -1, 1, 1, 3), align_corners=True).view(4, -1).T, [vol])
    for C in (3, 12):
        dg, cg = DenseGrid((G, G, G), 1), DenseGrid((G, G, G), C)

        def dense(x, dg=dg, cg=cg):
            idx, w = dg.corners(x)
            return torch.cat([dg.interpolate(idx, w), cg.interpolate(idx, w)], -1)
        cands[f"toolkit DenseGrid 128^3 x(1+{C})"] = (dense, [dg.table, cg.table])
    for R in (8, 16):
        planes = (torch.randn(3, R, G, G) * 0.1).requires_grad_()
        lines = (torch.randn(3, R, G, 1) * 0.1).requires_grad_()

        def vm(x, planes=planes, lines=lines, R=R):
            x = x * 2 - 1
            pc = torch.stack([x[:, [0, 1]], x[:, [0, 2]], x[:, [1, 2]]]).view(3, -1, 1, 2)
            lc = torch.stack([x[:, 2], x[:, 1], x[:, 0]])
            lc = torch.stack([torch.zeros_like(lc), lc], -1).view(3, -1, 1, 2)
            pf = F.grid_sample(planes, pc, align_corners=True)[..., 0]
            lf = F.grid_sample(lines, lc, align_corners=True)[..., 0]
            return (pf * lf).permute(2, 0, 1).reshape(-1, 3 * R)
        cands[f"TensoRF VM R={R} 128^2 (grid_sample)"] = (vm, [planes, lines])
    hg = MultiResGridEncoding(3, num_levels=16, features_per_level=2, base_resolution=16, max_resolution=2048, log2_hashmap_size=19)
    cands["hash grid 16x2, 2^19 (gather)"] = (hg, [hg.table])
    mlp = torch.nn.Sequential(torch.nn.Linear(32, 64), torch.nn.ReLU(), torch.nn.Linear(64, 64), torch.nn.ReLU(), torch.nn.Linear(64, 4))
    feats = torch.rand(N, 32)
    cands["MLP head 32-64-64-4 (no encoding)"] = (lambda x: mlp(feats), list(mlp.parameters()))
    rows = []
    x = torch.rand(N, 3)
    for name, (fn, params) in cands.items():
        fn(x).square().sum().backward()
        reps = 2
        t = time.perf_counter()
        for _ in range(reps):
            for q in params:
                q.grad = None
            fn(x).square().sum().backward()
        dt = (time.perf_counter() - t) / reps
        rows.append({"candidate": name, "msamples_per_s_fwd_bwd": round(N / dt / 1e6, 3), "loadavg_1m": round(os.getloadavg()[0], 2)})
        print(rows[-1], flush=True)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    with open(out / "encoding_throughput.csv", "w", newline="") as fh:
        w = csv.DictWriter(fh, fieldnames=list(rows[0]))
        w.writeheader()
        w.writerows(rows)


if __name__ == "__main__":
    main()
