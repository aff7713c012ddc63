"""Forward + backward throughput of the NeRF MLP (NeRFField defaults: width 256, depth 8, skip at 4,
PE 10/4) in samples per second, for batches of rays x samples, on this machine's CPU.

    python benchmarks/mlp_throughput.py [--threads 2] [--iters 3]

Prints samples/s per batch shape and the load average before and after (the machine may be shared).
"""

from __future__ import annotations

import argparse
import time

import torch

from toolkit.fields import NeRFField


def loadavg() -> str:
    with open("/proc/loadavg") as f:
        return " ".join(f.read().split()[:3])


def bench(field, n_rays, n_samples, iters):
    g = torch.Generator().manual_seed(0)
    pos = torch.rand(n_rays, n_samples, 3, generator=g) * 2 - 1
    dirs = torch.nn.functional.normalize(torch.randn(n_rays, 1, 3, generator=g), dim=-1).expand(n_rays, n_samples, 3)
    # one warm-up step
    out = field(pos, dirs)
    (out.density.sum() + out.rgb.sum()).backward()
    field.zero_grad(set_to_none=True)
    times = []
    for _ in range(iters):
        t0 = time.perf_counter()
        out = field(pos, dirs)
        (out.density.sum() + out.rgb.sum()).backward()
        times.append(time.perf_counter() - t0)
        field.zero_grad(set_to_none=True)
    n = n_rays * n_samples
    return n / min(times), n / (sum(times) / len(times)), min(times)


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--iters", type=int, default=3)
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    torch.manual_seed(0)
    field = NeRFField()
    n_params = sum(p.numel() for p in field.parameters())
    print(f"torch {torch.__version__}, threads {torch.get_num_threads()}, NeRFField defaults ({n_params} parameters), float32 CPU")
    print(f"load average before: {loadavg()}")
    print("| batch (rays x samples) | samples | best samples/s | mean samples/s | best s/step |")
    print("|---|---:|---:|---:|---:|")
    for n_rays, n_samples in [(1024, 64), (4096, 64)]:
        best, mean, t = bench(field, n_rays, n_samples, args.iters)
        print(f"| {n_rays} x {n_samples} | {n_rays * n_samples} | {best:,.0f} | {mean:,.0f} | {t:.2f} |")
    print(f"load average after: {loadavg()}")


if __name__ == "__main__":
    main()
