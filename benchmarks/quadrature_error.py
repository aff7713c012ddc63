"""Quadrature error of the toolkit's volume rendering against closed forms, and its cost.

Scenes along a ray with [near, far] = [2, 6]:

* slab: sigma = 2 on [3.3, 4.1]; opacity 1 - e^{-sL}, expected depth (sum w t)
  a (1 - e^{-sL}) + (1 - e^{-sL}) / s - L e^{-sL}.
* blob: sigma(t) = 3 exp(-(t - 4)^2 / (2 * 0.3^2)); opacity from math.erf, depth by integration by
  parts with the closed-form transmittance: f (1 - T(f)) - int (1 - T) dt, 1e6-point Simpson (float64).

For S = 8 ... 1024 samples: StratifiedSampler (eval mode, no jitter) + volume_weights +
render_depth/render_opacity in float64 for the errors; the timing is float32 on a batch of rays,
sampler + weights + depth/opacity/rgb renderers (the density evaluation is excluded), reported as
seconds per 1e5 rays. Prints a Markdown table.

    python benchmarks/quadrature_error.py [--rays 8192] [--threads 2]
"""

from __future__ import annotations

import argparse
import math
import time

import torch

from toolkit.rays import RayBundle
from toolkit.rendering import render_depth, render_opacity, render_rgb, volume_weights
from toolkit.samplers import StratifiedSampler

NEAR, FAR = 2.0, 6.0
A_, B_, S_ = 3.3, 4.1, 2.0
AMP, MU, R = 3.0, 4.0, 0.3


def slab_sigma(t):
    return torch.where((t >= A_) & (t <= B_), torch.full_like(t, S_), torch.zeros_like(t))


def slab_truth():
    L = B_ - A_
    e = math.exp(-S_ * L)
    return 1 - e, A_ * (1 - e) + (1 - e) / S_ - L * e


def blob_sigma(t):
    return AMP * torch.exp(-((t - MU) ** 2) / (2 * R * R))


def blob_truth(m=1_000_000):
    k = AMP * R * math.sqrt(math.pi / 2)
    s2 = R * math.sqrt(2)
    opacity = 1 - math.exp(-k * (math.erf((FAR - MU) / s2) - math.erf((NEAR - MU) / s2)))
    t = torch.linspace(NEAR, FAR, m + 1, dtype=torch.float64)
    g = 1 - torch.exp(-k * (torch.erf((t - MU) / s2) - math.erf((NEAR - MU) / s2)))
    h = (FAR - NEAR) / m
    integral = float(h / 3 * (g[0] + g[-1] + 4 * g[1:-1:2].sum() + 2 * g[2:-1:2].sum()))
    return opacity, FAR * opacity - integral


def rays(n, dtype):
    d = torch.tensor([[0.0, 0.0, 1.0]], dtype=dtype).expand(n, 3)
    return RayBundle.from_tensors(torch.zeros(n, 3, dtype=dtype), d, NEAR, FAR)


def errors(sigma_fn, truth, S):
    samples = StratifiedSampler(S).eval()(rays(1, torch.float64))
    w = volume_weights(sigma_fn(samples.t_mids), samples.deltas)
    op = float(render_opacity(w))
    dep = float(render_depth(w, samples.t_mids))
    return abs(op - truth[0]), abs(dep - truth[1])


def seconds_per_1e5(sigma_fn, S, n_rays, repeats=5):
    bundle = rays(n_rays, torch.float32)
    sampler = StratifiedSampler(S).eval()
    sig = sigma_fn(sampler(bundle).t_mids)  # the field is not timed
    rgb = torch.rand(n_rays, S, 3)
    best = math.inf
    for _ in range(repeats + 1):  # the first run is a warm-up
        t0 = time.perf_counter()
        samples = sampler(bundle)
        w = volume_weights(sig, samples.deltas)
        render_depth(w, samples.t_mids)
        render_opacity(w)
        render_rgb(w, rgb, torch.ones(3))
        if _:
            best = min(best, time.perf_counter() - t0)
    return best * 1e5 / n_rays


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--rays", type=int, default=8192, help="rays per timed batch")
    ap.add_argument("--threads", type=int, default=2)
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    scenes = [("slab", slab_sigma, slab_truth()), ("blob", blob_sigma, blob_truth())]
    with open("/proc/loadavg") as f:
        load = f.read().split()[:3]
    print(f"torch {torch.__version__}, {torch.get_num_threads()} threads, load average {' '.join(load)}, "
          f"timing batch {args.rays} rays (float32), best of 5 after a warm-up\n")
    print("| scene | S | opacity error | depth error | s / 1e5 rays |")
    print("|---|---:|---:|---:|---:|")
    for name, fn, truth in scenes:
        for S in [8, 16, 32, 64, 128, 256, 512, 1024]:
            eo, ed = errors(fn, truth, S)
            n = max(256, min(args.rays, (args.rays * 64) // S))  # keep big-S batches in memory
            sec = seconds_per_1e5(fn, S, n)
            print(f"| {name} | {S} | {eo:.2e} | {ed:.2e} | {sec:.4f} |")
    print(f"\ntruths: slab opacity {scenes[0][2][0]:.10f} depth {scenes[0][2][1]:.10f}; "
          f"blob opacity {scenes[1][2][0]:.10f} depth {scenes[1][2][1]:.10f}")


if __name__ == "__main__":
    main()
