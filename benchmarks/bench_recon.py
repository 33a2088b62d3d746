"""Reconstruction of the synthetic city ``small`` within a time budget:
held-out PSNR and wall time of the ``reconstruct`` stage. Prints JSON.

    .venv/bin/python benchmarks/bench_recon.py --manifest /tmp/fpgs_city_small_manifest \
        [--out /tmp/bench_recon] [--budget 570] [--params '{"iterations": 1000}']

Without ``--manifest`` the city is generated (and ingested) first with
``fpgs_flow.samples.city.generate_city(size="small", seed=0)``. The
reference printed beside it is the PSNR of the initial Gaussians (before
training) on the same held-out views.
"""

from __future__ import annotations

import argparse
import json
import os
import time
from pathlib import Path

#: Schedule for about 10 minutes on 2 shared cores (INRIA's, compressed; no
#: opacity reset: with ~1000 iterations there is no time to recover from one,
#: it cost 5 dB here).
CITY_PARAMS = {
    "iterations": 1100, "sh_degree": 3, "sh_increase_every": 300, "densify_from": 100, "densify_every": 100,
    "densify_until": 900, "opacity_reset_every": 0, "checkpoint_every": 250, "sky_points": 4000,
}


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--manifest", type=Path)
    ap.add_argument("--out", type=Path, default=Path("/tmp/bench_recon"))
    ap.add_argument("--budget", type=float, default=570.0, help="training time budget in seconds")
    ap.add_argument("--params", default="{}", help="JSON overrides of the stage parameters")
    ap.add_argument("--threads", type=int, default=1, help="torch threads (numba kernels use all cores)")
    a = ap.parse_args()

    import shutil

    import torch

    torch.set_num_threads(a.threads)
    from fpgs_flow.engine import StageContext
    from stages.reconstruct import ReconstructParams, reconstruct

    if a.manifest is None:
        from fpgs_flow.data.ingest import ingest
        from fpgs_flow.samples.city import generate_city

        root = a.out / "city_small"
        generate_city(root, size="small", seed=0)
        a.manifest = a.out / "city_small_manifest"
        ingest("colmap", root, a.manifest)
    params = ReconstructParams(**{**CITY_PARAMS, "time_budget_s": a.budget, **json.loads(a.params)})
    run_dir = a.out / "run"
    shutil.rmtree(run_dir, ignore_errors=True)
    run_dir.mkdir(parents=True)
    t0 = time.perf_counter()
    last = [0.0]

    def progress(frac: float, msg: str) -> None:
        if time.perf_counter() - last[0] > 30:
            last[0] = time.perf_counter()
            print(f"# {time.perf_counter() - t0:6.0f}s {msg}", flush=True)

    ctx = StageContext(stage_name="reconstruct", params=params, inputs={"manifest": a.manifest}, out_dir=run_dir,
                       partition={}, num_threads=os.cpu_count() or 1, _progress=progress)
    reconstruct(ctx)
    wall = time.perf_counter() - t0
    m = json.loads((run_dir / "metrics.json").read_text())

    # Reference: the initial Gaussians on the same held-out views.
    from fpgs_flow.recon.init import gaussians_from_points
    from fpgs_flow.recon.trainer import evaluate
    from fpgs_flow.recon.views import load_points, load_views

    xyz, rgb = load_points(a.manifest)
    init_psnr = evaluate(gaussians_from_points(xyz, rgb, sh_degree=0), load_views(a.manifest, "test"))["psnr"]
    print(json.dumps({
        "benchmark": "recon_city_small", "psnr_test": m["psnr_test"], "psnr_test_per_view": m["psnr_test_per_view"],
        "reference_init_psnr_test": init_psnr, "iterations": m["iterations"], "train_seconds": m["train_seconds"],
        "stage_wall_seconds": round(wall, 1), "n_gaussians": m["n_gaussians"], "params": params.model_dump(),
        "torch_threads": a.threads, "load_avg_1min": os.getloadavg()[0],
    }))


if __name__ == "__main__":
    main()
