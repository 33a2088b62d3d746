"""Render and training throughput of the CPU rasterizer, beside the plain-torch
pair rasterizer (reference) measured in the same run. Prints JSON.

    .venv/bin/python benchmarks/bench_render.py [--configs 5000x160x120,20000x256x192,100000x256x192]
    .venv/bin/python benchmarks/bench_render.py --configs 1000000x384x288 --no-reference --no-train

``render_fps`` is the numba autograd path's forward (``inference=False``, as
before issue 35's inference path), ``render_fps_inference`` the
inference-only path that ``render()`` takes without gradients
(benchmarks/bench_render_infer.py measures it at city scale).

Each config also gets a roofline (issue 35, ``roofline``): per phase of one
numba render (project, bin+sort, blend) its time, its work (Gaussians
projected, tile-Gaussian pairs, pixel-Gaussian blends: ``render.work``), the
achieved rate, the rate of :mod:`roofline`'s microbenchmark of the same
operation measured in the same run, and the fraction; in total, the time the
limits would take for the whole work over the measured render time. A
training iteration is scored in blend equivalents per second: the forward's
blends once and the backward's (the same pairs replayed, about twice the
arithmetic) twice, against the blend limit.

Scene: N random Gaussians in the cube [-1, 1]^3 (log-scales uniform in
[-4.5, -3.5], random rotations/opacities, SH degree 3) seen from distance 2.5
with a 60 degree horizontal field of view. A training iteration is render +
L1 loss + backward + Adam step on every Gaussian parameter (torch's fused Adam, as
the trainer's).
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import time

import torch


def _time(fn, warmup: int, reps: int, max_s: float, cpu: list | None = None) -> float:
    """Wall seconds per call; ``cpu`` gets the process's CPU seconds per call (a shared machine's wall time is noisy)."""
    for _ in range(warmup):
        fn()
    t0, c0 = time.perf_counter(), time.process_time()
    n = 0
    while n < reps and (n == 0 or time.perf_counter() - t0 < max_s):
        fn()
        n += 1
    if cpu is not None:
        cpu.append((time.process_time() - c0) / n)
    return (time.perf_counter() - t0) / n


def _rate(seconds: float, work: int, limit: float) -> dict:
    rate = work / seconds
    return {"seconds": round(seconds, 5), "work": work, "rate_per_s": round(rate), "limit_per_s": round(limit),
            "fraction": round(rate / limit, 4)}


def roofline(g, cam, t_render: float, reps: int, max_s: float) -> dict:
    """Phase times and work of one numba render against this run's limits."""
    import numpy as np
    from roofline import machine_rates

    from fpgs_flow.gaussians.render import prep_numba as pn
    from fpgs_flow.gaussians.render import tiles_kernels as tk
    from fpgs_flow.gaussians.render import tiles_numba as tn
    from fpgs_flow.gaussians.render.work import render_work

    w, h, tile = cam.width, cam.height, tn.TILE
    tiles_x, tiles_y = -(-w // tile), -(-h // tile)
    with torch.no_grad():
        opac = torch.sigmoid(g.opacity_logits)

        # the training render's numba projection (covariances, EWA, box) of all rows, then its visible rows;
        # without the SH colours it computes in the same loop (the limit's loop has none)
        def proj():
            m2d, conics, depth, _, bbox, vis, _ = pn._Prep.apply(g.means, g.quats, g.log_scales, g.sh, opac, 0, cam, 0.01)
            idx = torch.nonzero(vis, as_tuple=False)[:, 0]
            return [x[idx].contiguous().numpy() for x in (m2d, conics, opac, depth, bbox)]

        m2, cn, op, depths, bb = proj()
        values = np.random.default_rng(0).random((m2.shape[0], 4)).astype(np.float32)  # RGB | depth
        out = np.empty((h, w, 4), np.float32)
        t_final, n_contrib, bg = np.empty((h, w)), np.empty((h, w), np.int64), np.zeros(4)

        def sort():  # depth order, the rows packed in it, binned into tiles with one record per pair
            o = tn._depth_order(depths)
            m, c, q, b, v = (np.take(x, o, axis=0) for x in (m2, cn, op, bb, values))
            return tk.bin_records(b, m, c, q, v, tiles_x, tiles_x * tiles_y, tile)

        tile_start, _, rec = sort()

        def blend():
            with tn._LAUNCH_LOCK:
                tk.forward(rec, tile_start, w, h, tiles_x, tile, bg, out, t_final, n_contrib)

        times = {k: _time(f, 1, reps, max_s) for k, f in (("project", proj), ("bin_sort", sort), ("blend", blend))}
        work = render_work(g, cam)
    lim = machine_rates(work.projected, work.pairs)
    phases = {"project": _rate(times["project"], work.projected, lim["project_per_s"]),
              "bin_sort": _rate(times["bin_sort"], work.pairs, lim["sort_keys_per_s"]),
              "blend": _rate(times["blend"], work.blends, lim["blend_per_s"])}
    limit_s = work.projected / lim["project_per_s"] + work.pairs / lim["sort_keys_per_s"] + work.blends / lim["blend_per_s"]
    res = {"work": work.to_dict(), "phases": phases, "numba_threads": lim["numba_threads"],
           "total": {"seconds": round(t_render, 5), "phases_seconds": round(sum(times.values()), 5),
                     # covariances, SH colours and the autograd wrapper: outside the three phases, no limit
                     "other_seconds": round(t_render - sum(times.values()), 5),
                     "limit_seconds": round(limit_s, 5), "fraction": round(limit_s / t_render, 4)}}
    return res


def bench(n: int, w: int, h: int, backend: str, reps: int, max_s: float, train: bool = True,
          with_roofline: bool = False) -> dict:
    from fpgs_flow.gaussians.camera import Camera
    from fpgs_flow.gaussians.render import render
    from fpgs_flow.gaussians.synthetic import random_gaussians

    g = random_gaussians(n, sh_degree=3, seed=0)
    params = [g.means, g.quats, g.log_scales, g.opacity_logits, g.sh]
    for p in params:
        p.requires_grad_(True)
    opt = torch.optim.Adam(params, lr=1e-3, fused=True)  # as the trainer's (recon/model.py)
    cam = Camera.look_at([0, 0, -2.5], [0, 0, 0], width=w, height=h, fov_x_deg=60)
    target = torch.rand(h, w, 3, generator=torch.Generator().manual_seed(1))

    def step(marks: list | None = None) -> None:
        out = render(g, cam, backend=backend)
        loss = (out.rgb - target).abs().mean()
        if marks is not None:
            marks.append((time.perf_counter(), time.process_time()))
        opt.zero_grad(set_to_none=True)
        loss.backward()
        if marks is not None:
            marks.append((time.perf_counter(), time.process_time()))
        opt.step()
        if marks is not None:
            marks.append((time.perf_counter(), time.process_time()))

    def step_phases(n: int) -> dict:
        """Wall and CPU ms of a step's phases (render + loss, backward, Adam), means of ``n`` steps."""
        acc = {k: [0.0, 0.0] for k in ("render", "backward", "adam")}
        for _ in range(n):
            marks = [(time.perf_counter(), time.process_time())]
            step(marks)
            for k, a, b in zip(acc, marks, marks[1:]):
                acc[k][0] += b[0] - a[0]
                acc[k][1] += b[1] - a[1]
        return {k: {"wall_ms": round(1e3 * w / n, 2), "cpu_ms": round(1e3 * c / n, 2)} for k, (w, c) in acc.items()}

    def fwd(inference: bool = False) -> None:
        with torch.no_grad():
            render(g, cam, backend=backend, inference=inference)

    # the autograd path's forward (what the roofline's phases time); the inference-only path beside it
    t_fwd = _time(fwd, 1, reps, max_s)
    res = {"render_fps": round(1.0 / t_fwd, 3), "render_fps_inference": round(1.0 / _time(lambda: fwd(True), 1, reps, max_s), 3)}
    if with_roofline:  # before training moves the Gaussians
        res["roofline"] = roofline(g, cam, t_fwd, reps, max_s)
    if train:
        cpu: list[float] = []
        t_it = _time(step, 1, reps, max_s, cpu)
        res["train_it_per_s"] = round(1.0 / t_it, 3)
        res["train_cpu_ms_per_it"] = round(1e3 * cpu[0], 2)
        res["train_phases"] = step_phases(reps)
        if with_roofline:
            rf = res["roofline"]
            rf["train"] = _rate(t_it, 3 * rf["work"]["blends"], rf["phases"]["blend"]["limit_per_s"])
    return res


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--configs", default="5000x160x120,20000x256x192,100000x256x192")
    ap.add_argument("--reps", type=int, default=5)
    ap.add_argument("--max-seconds", type=float, default=20.0, help="per measurement")
    ap.add_argument("--threads", type=int, default=int(os.environ.get("FPGS_THREADS", "0")) or None)
    ap.add_argument("--no-reference", action="store_true")
    ap.add_argument("--no-train", dest="train", action="store_false", help="render only (no training iterations)")
    ap.add_argument("--no-roofline", dest="roofline", action="store_false")
    a = ap.parse_args()
    if a.threads:
        torch.set_num_threads(a.threads)
    results = []
    for spec in a.configs.split(","):
        n, w, h = (int(x) for x in spec.lower().split("x"))
        row = {"n_gaussians": n, "width": w, "height": h, "cpu": bench(n, w, h, "cpu", a.reps, a.max_seconds, a.train, a.roofline)}
        if not a.no_reference:
            row["reference_torch_pairs"] = bench(n, w, h, "torch", max(2, a.reps // 2), a.max_seconds, a.train)
            if a.train:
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
