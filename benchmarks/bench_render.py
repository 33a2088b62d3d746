"""Render and training throughput of the CPU rasterizer, beside the plain-torch
pair rasterizer (reference) measured in the same run. Prints JSON.

    .venv/bin/python benchmarks/bench_render.py [--configs 5000x160x120,20000x256x192,100000x256x192]

Scene: N random Gaussians in the cube [-1, 1]^3 (log-scales uniform in
[-4.5, -3.5], random rotations/opacities, SH degree 3) seen from distance 2.5
with a 60 degree horizontal field of view. A training iteration is render +
L1 loss + backward + Adam step on every Gaussian parameter.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import time

import torch


def _time(fn, warmup: int, reps: int, max_s: float) -> float:
    for _ in range(warmup):
        fn()
    t0 = time.perf_counter()
    n = 0
    while n < reps and (n == 0 or time.perf_counter() - t0 < max_s):
        fn()
        n += 1
    return (time.perf_counter() - t0) / n


def bench(n: int, w: int, h: int, backend: str, reps: int, max_s: float) -> dict:
    from fpgs_flow.gaussians.camera import Camera
    from fpgs_flow.gaussians.render import render
    from fpgs_flow.gaussians.synthetic import random_gaussians

    g = random_gaussians(n, sh_degree=3, seed=0)
    params = [g.means, g.quats, g.log_scales, g.opacity_logits, g.sh]
    for p in params:
        p.requires_grad_(True)
    opt = torch.optim.Adam(params, lr=1e-3)
    cam = Camera.look_at([0, 0, -2.5], [0, 0, 0], width=w, height=h, fov_x_deg=60)
    target = torch.rand(h, w, 3, generator=torch.Generator().manual_seed(1))

    def step() -> None:
        out = render(g, cam, backend=backend)
        loss = (out.rgb - target).abs().mean()
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()

    def fwd() -> None:
        with torch.no_grad():
            render(g, cam, backend=backend)

    t_fwd = _time(fwd, 1, reps, max_s)
    t_it = _time(step, 1, reps, max_s)
    return {"render_fps": round(1.0 / t_fwd, 3), "train_it_per_s": round(1.0 / t_it, 3)}


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--configs", default="5000x160x120,20000x256x192,100000x256x192")
    ap.add_argument("--reps", type=int, default=5)
    ap.add_argument("--max-seconds", type=float, default=20.0, help="per measurement")
    ap.add_argument("--threads", type=int, default=int(os.environ.get("FPGS_THREADS", "0")) or None)
    ap.add_argument("--no-reference", action="store_true")
    a = ap.parse_args()
    if a.threads:
        torch.set_num_threads(a.threads)
    results = []
    for spec in a.configs.split(","):
        n, w, h = (int(x) for x in spec.lower().split("x"))
        row = {"n_gaussians": n, "width": w, "height": h, "cpu": bench(n, w, h, "cpu", a.reps, a.max_seconds)}
        if not a.no_reference:
            row["reference_torch_pairs"] = bench(n, w, h, "torch", max(2, a.reps // 2), a.max_seconds)
            row["speedup_train"] = round(row["cpu"]["train_it_per_s"] / row["reference_torch_pairs"]["train_it_per_s"], 2)
            row["speedup_render"] = round(row["cpu"]["render_fps"] / row["reference_torch_pairs"]["render_fps"], 2)
        results.append(row)
        print(json.dumps(row), flush=True)
    load = os.getloadavg()[0] if hasattr(os, "getloadavg") else None
    print(json.dumps({"benchmark": "render", "torch_threads": torch.get_num_threads(), "cpus": os.cpu_count(),
                      "load_avg_1min": load, "machine": platform.processor() or platform.machine(),
                      "results": results}))


if __name__ == "__main__":
    main()
