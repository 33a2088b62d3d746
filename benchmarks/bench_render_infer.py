"""Issue 35, the inference-only forward renderer (render/infer.py) against the
numba autograd path it replaces when no gradient is needed
(``render(..., inference=False)``), interleaved view by view in one run, on 1
and 2 numba threads. Prints JSON (and appends a record with --record).

    python benchmarks/bench_render_infer.py --ply workspace/datasets/city_large_surfels.ply \\
        --dataset workspace/datasets/city_large --record benchmarks/results/render_infer.json

Town: the 3M-surfel scene seen from the town's test cameras (all of them by
default), each view rendered by old and new path at every thread count (the
order alternating from view to view), torch on one thread. Reported: the mean
seconds per view, the ratios (old / new on one thread; new one thread / new
two threads), how far the images differ, the load average before and after.
Roofline (every ``--roofline-every``-th view): the new path's blend phase
against ``roofline.blend_rate`` on the same threads, its work from
``render.work`` (the autograd path's counting pass, which decides alike).

Precision (the same views): the largest difference and the pixels over 1e-4
between the two float32 paths, and of each from the autograd path run on
the scene in float64.

Canyon: ``--canyon`` surfels (1M) on the ground and two facades of a 200 m
street, seen from 1.6 m above the road looking along it at 704x188 (KITTI-360's
perspective camera at half resolution), ``--canyon-frames`` frames driving
forward: frames per second of both paths on the largest thread count.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import subprocess
import sys
import time
from datetime import date
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))


def load_ply(path: Path):  # type: ignore[no-untyped-def]
    """GaussianTensors of a 3DGS .ply, read memory-mapped by property name."""
    from plyfile import PlyData

    from fpgs_flow.gaussians.tensors import GaussianTensors

    v = PlyData.read(str(path), mmap="r")["vertex"].data
    cols = lambda names: np.stack([np.asarray(v[nm], np.float32) for nm in names], axis=1)
    k = sum(1 for nm in v.dtype.names if nm.startswith("f_rest_")) // 3
    rest = cols([f"f_rest_{i}" for i in range(3 * k)]) if k else np.zeros((len(v), 0), np.float32)
    return GaussianTensors.from_arrays({
        "means": cols("xyz"), "quats": cols([f"rot_{i}" for i in range(4)]), "log_scales": cols([f"scale_{i}" for i in range(3)]),
        "opacity_logits": np.asarray(v["opacity"], np.float32), "sh_dc": cols([f"f_dc_{i}" for i in range(3)]),
        "sh_rest": rest.reshape(len(v), 3, k).transpose(0, 2, 1)})


def town_cameras(root: Path, limit: int) -> list:
    from fpgs_flow.gaussians.camera import Camera
    from fpgs_flow.samples.surfels import dataset_cameras

    cams = [Camera(c["width"], c["height"], c["fx"], c["fy"], c["cx"], c["cy"], np.asarray(c["cam_to_world"]))
            for c in dataset_cameras(root, "test")]
    return cams[:limit] if limit else cams


def canyon_scene(n: int, seed: int = 0):  # type: ignore[no-untyped-def]
    """Flat, opaque surfels on a 20 m wide, 200 m long road (z = 0) and on
    two 20 m high facades (x = +-10), area-uniform, SH degree 0."""
    from fpgs_flow.gaussians.tensors import GaussianTensors

    rng = np.random.default_rng(seed)
    part = rng.choice(3, n, p=[0.2, 0.4, 0.4])  # ground 4000 m^2, each facade 4000 m^2
    y = rng.uniform(0, 200, n)
    u = rng.uniform(0, 1, n)
    means = np.stack([np.where(part == 0, u * 20 - 10, np.where(part == 1, -10.0, 10.0)), y,
                      np.where(part == 0, 0.0, u * 20)], 1)
    # thin axis along the normal: z for the ground (identity), x for a facade (90 degrees about y)
    s = np.sqrt(0.5)
    quats = np.where((part == 0)[:, None], [1.0, 0, 0, 0], [s, 0, s, 0]) + rng.normal(0, 0.02, (n, 4))
    spacing = np.sqrt(12000.0 / n)
    log_scales = np.log(np.stack([np.full(n, spacing), np.full(n, spacing), np.full(n, 0.005)], 1) * rng.uniform(0.7, 1.3, (n, 1)))
    colour = rng.normal(0, 0.3, (n, 3)) + np.where(part[:, None] == 0, -0.4, 0.3)
    return GaussianTensors.from_arrays({"means": means, "quats": quats, "log_scales": log_scales,
                                        "opacity_logits": rng.uniform(1.0, 4.0, n), "sh_dc": colour / 0.28209479177387814})


def canyon_cameras(frames: int) -> list:
    from fpgs_flow.gaussians.camera import Camera

    fx = 552.55 / 2  # KITTI-360's perspective camera at 704x188
    out = []
    for i in range(frames):
        c = Camera.look_at([0.0, 20.0 + 2.0 * i, 1.6], [0.0, 60.0 + 2.0 * i, 1.6], up=(0, 0, 1), width=704, height=188)
        out.append(Camera(704, 188, fx, fx, 352.0, 94.0, c.cam_to_world))
    return out


def _timed(fn, cpu: list | None = None):  # type: ignore[no-untyped-def]
    """Wall seconds and result of fn(); its CPU seconds (this process, every thread) appended to ``cpu``."""
    t0, c0 = time.perf_counter(), time.process_time()
    out = fn()
    if cpu is not None:
        cpu.append(time.process_time() - c0)
    return time.perf_counter() - t0, out


def _diff(a, b) -> dict:  # type: ignore[no-untyped-def]
    d = (a.rgb - b.rgb).abs()
    return {"rgb_max": float(d.max()), "rgb_mean": float(d.mean()), "pixels_over_1e-4": int((d.amax(-1) > 1e-4).sum()),
            "alpha_max": float((a.alpha - b.alpha).abs().max())}


def compare(g, cams, threads: list[int]) -> dict:  # type: ignore[no-untyped-def]
    """Old and new path on every view and thread count, interleaved."""
    from fpgs_flow.gaussians.render import render
    from fpgs_flow.gaussians.render.tiles_numba import set_threads

    secs = {f"{p}_{t}": [] for p in ("old", "new") for t in threads}
    cpu = {f"{p}_{t}": [] for p in ("old", "new") for t in threads}
    diffs = []
    for i, cam in enumerate(cams):
        for t in threads:
            set_threads(t)
            paths = ("old", "new") if i % 2 == 0 else ("new", "old")
            out = {}
            for p in paths:
                s, out[p] = _timed(lambda p=p, cam=cam: render(g, cam, inference=p == "new"), cpu[f"{p}_{t}"])
                secs[f"{p}_{t}"].append(s)
            if t == threads[0]:
                diffs.append(_diff(out["new"], out["old"]))
    mean = {k: float(np.mean(v)) for k, v in secs.items()}
    mean_cpu = {k: float(np.mean(v)) for k, v in cpu.items()}
    t1, t2 = threads[0], threads[-1]
    return {"views": len(cams), "seconds_per_view": {k: round(v, 4) for k, v in mean.items()},
            # CPU seconds (every thread of this process): less disturbed by other jobs than wall time
            "cpu_seconds_per_view": {k: round(v, 4) for k, v in mean_cpu.items()},
            "speedup_one_thread_cpu": round(mean_cpu[f"old_{t1}"] / mean_cpu[f"new_{t1}"], 2),
            "speedup_one_thread": round(mean[f"old_{t1}"] / mean[f"new_{t1}"], 2),
            f"speedup_{t2}_threads": round(mean[f"old_{t2}"] / mean[f"new_{t2}"], 2),
            "new_thread_scaling": round(mean[f"new_{t1}"] / mean[f"new_{t2}"], 2),
            "old_thread_scaling": round(mean[f"old_{t1}"] / mean[f"old_{t2}"], 2),
            "per_view_speedup_one_thread_min_max": [round(min(o / n for o, n in zip(secs[f"old_{t1}"], secs[f"new_{t1}"])), 2),
                                                    round(max(o / n for o, n in zip(secs[f"old_{t1}"], secs[f"new_{t1}"])), 2)],
            "image_difference": {"rgb_max": max(d["rgb_max"] for d in diffs), "rgb_mean": float(np.mean([d["rgb_mean"] for d in diffs])),
                                 "alpha_max": max(d["alpha_max"] for d in diffs),
                                 "pixels_over_1e-4_per_view": float(np.mean([d["pixels_over_1e-4"] for d in diffs]))}}


def precision(g, cams) -> dict:  # type: ignore[no-untyped-def]
    """How far each float32 path is from the autograd path in float64, against how far they are from each other."""
    from fpgs_flow.gaussians.render import render
    from fpgs_flow.gaussians.tensors import GaussianTensors

    g64 = GaussianTensors(*(t.double() for t in (g.means, g.quats, g.log_scales, g.opacity_logits, g.sh)))
    pairs: dict[str, list] = {"new_vs_old": [], "old_vs_old_float64": [], "new_vs_old_float64": []}
    for c in cams:
        new, old, ref = render(g, c), render(g, c, inference=False), render(g64, c, inference=False)
        for key, (a, b) in zip(pairs, ((new, old), (old, ref), (new, ref))):
            d = (a.rgb.double() - b.rgb.double()).abs()
            pairs[key].append((float(d.max()), int((d.amax(-1) > 1e-4).sum())))
    return {k: {"rgb_max": max(m for m, _ in v), "pixels_over_1e-4_per_view": float(np.mean([n for _, n in v]))} for k, v in pairs.items()}


def roofline(g, cams, threads: list[int]) -> dict:  # type: ignore[no-untyped-def]
    """The new path's phases on these views against this run's limits."""
    from roofline import blend_rate, projection_rate

    from fpgs_flow.gaussians.render import infer
    from fpgs_flow.gaussians.render.tiles_numba import set_threads
    from fpgs_flow.gaussians.render.work import render_work

    work = [render_work(g, c) for c in cams]
    blends, projected, pairs = (sum(getattr(w, k) for w in work) for k in ("blends", "projected", "pairs"))
    bg = torch.zeros(4)
    out = {"views": len(cams), "work_per_view": {"projected": projected // len(cams), "pairs": pairs // len(cams),
                                                 "blends": blends // len(cams), "gaussians": g.n}}
    for t in threads:
        set_threads(t)
        phases: dict[str, float] = {}
        total = 0.0
        with torch.no_grad():
            for c in cams:
                s, _ = _timed(lambda c=c, ph=phases: infer.rasterize_inference(g, c, g.sh_degree, None, None, bg, None, 0.01, ph))
                total += s
        lim_blend, lim_proj = blend_rate(), projection_rate(max(projected // len(cams), 1 << 14))
        out[f"threads_{t}"] = {
            "phase_seconds_per_view": {k: round(v / len(cams), 4) for k, v in phases.items()},
            "blend_rate_per_s": round(blends / phases["blend"]), "blend_limit_per_s": round(lim_blend),
            "blend_fraction": round(blends / phases["blend"] / lim_blend, 3),
            "project_limit_per_s": round(lim_proj),
            "project_fraction": round(projected / phases["project"] / lim_proj, 3),
            "whole_render_blend_fraction": round(blends / total / lim_blend, 3)}
    return out


def canyon(n: int, frames: int, threads: int) -> dict:
    from fpgs_flow.gaussians.render import render
    from fpgs_flow.gaussians.render.tiles_numba import set_threads

    g, cams = canyon_scene(n), canyon_cameras(frames)
    set_threads(threads)
    render(g, cams[0])
    res = {"gaussians": n, "size": "704x188", "frames": frames, "threads": threads}
    for p in ("new", "old"):
        s, outs = _timed(lambda p=p: [render(g, c, inference=p == "new") for c in cams])
        res[f"{p}_fps"] = round(frames / s, 2)
        res["alpha_mean"] = round(float(outs[0].alpha.mean()), 3)
    res["drawn_first_frame"] = render(g, cams[0]).meta["drawn"]
    return res


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--ply", type=Path, default=Path("workspace/datasets/city_large_surfels.ply"))
    ap.add_argument("--dataset", type=Path, default=Path("workspace/datasets/city_large"))
    ap.add_argument("--views", type=int, default=0, help="test views (0: all)")
    ap.add_argument("--threads", default="1,2")
    ap.add_argument("--roofline-every", type=int, default=13)
    ap.add_argument("--canyon", type=int, default=1_000_000, help="surfels of the street canyon (0: skip)")
    ap.add_argument("--canyon-frames", type=int, default=10)
    ap.add_argument("--no-town", dest="town", action="store_false")
    ap.add_argument("--record", type=Path, default=None, help="append the result as a record to this results file")
    a = ap.parse_args()
    torch.set_num_threads(1)
    threads = [int(t) for t in a.threads.split(",")]
    from fpgs_flow.gaussians.render import render

    load_before = os.getloadavg()
    numbers: dict = {"torch_threads": 1, "numba_threads": threads}
    with torch.no_grad():
        if a.town:
            g = load_ply(a.ply)
            cams = town_cameras(a.dataset, a.views)
            render(g, cams[0]), render(g, cams[0], inference=False)  # compile / warm
            numbers["town"] = {"gaussians": g.n, "size": f"{cams[0].width}x{cams[0].height}", **compare(g, cams, threads)}
            print(json.dumps(numbers["town"]), flush=True)
            numbers["roofline"] = roofline(g, cams[::a.roofline_every], threads)
            print(json.dumps(numbers["roofline"]), flush=True)
            numbers["precision"] = {"views": len(cams[::a.roofline_every]), **precision(g, cams[::a.roofline_every])}
            print(json.dumps(numbers["precision"]), flush=True)
            del g
        if a.canyon:
            numbers["canyon"] = canyon(a.canyon, a.canyon_frames, threads[-1])
            print(json.dumps(numbers["canyon"]), flush=True)
    numbers["load_avg_before"], numbers["load_avg_after"] = [round(x, 2) for x in load_before], [round(x, 2) for x in os.getloadavg()]
    commit = subprocess.run(["git", "rev-parse", "--short", "HEAD"], capture_output=True, text=True, check=False).stdout.strip() or None
    record = {"date": date.today().isoformat(), "commit": commit, "what": "issue 35: inference-only forward renderer vs the numba autograd path",
              "command": "python benchmarks/bench_render_infer.py " + " ".join(sys.argv[1:]),
              "machine": {"cores": os.cpu_count(), "cpu": platform.processor() or platform.machine(), "gpu": None}, "numbers": numbers}
    print(json.dumps(record))
    if a.record is not None:
        records = json.loads(a.record.read_text()) if a.record.is_file() else []
        a.record.write_text(json.dumps(records + [record], indent=1) + "\n")


if __name__ == "__main__":
    main()
