"""Control for the block fine-tune of a global prior: the whole scene
fine-tuned from the same prior for the same number of iterations, in one
task without blocks, masks or crops. Prints JSON with the held-out PSNR of
the prior and of the fine-tuned scene.

    python benchmarks/bench_finetune_control.py \
        --workspace /tmp/fpgs_bench_blocks_sat/w2/ws --prior-iterations 2400 --iterations 600 \
        [--densify-from 100 --densify-every 200 --densify-until 450]

``--workspace`` is a workspace of ``bench_blocks.py --prior-params``: its
ingest manifest and the prior trained there for ``--prior-iterations``. The
fine-tune uses the trainer exactly as a block of that benchmark does
(``schedule_offset`` = the prior's iterations, its SH degree, no opacity
reset); without ``--densify-until`` it does not densify.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path


def artifact_with(ws: Path, stage: str, params: dict) -> Path:
    """The artifact of an unpartitioned ``stage`` whose params include ``params``."""
    for p in sorted((ws / "artifacts" / stage / "_").iterdir()):
        meta = p / "_meta.json"
        if meta.is_file():
            used = json.loads(meta.read_text()).get("identity", {}).get("params", {})
            if all(used.get(k) == v for k, v in params.items()):
                return p
    raise SystemExit(f"{ws}: no {stage} artifact with params {params}")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--workspace", type=Path, required=True)
    ap.add_argument("--prior-iterations", type=int, required=True)
    ap.add_argument("--iterations", type=int, default=600)
    ap.add_argument("--densify-from", type=int, default=100)
    ap.add_argument("--densify-every", type=int, default=200)
    ap.add_argument("--densify-until", type=int, default=0, help="0: no densification")
    ap.add_argument("--threads", type=int, default=2, help="raster-kernel threads")
    args = ap.parse_args()

    import torch

    from fpgs_flow.gaussians.render.tiles_numba import set_threads
    from fpgs_flow.recon.prior import load_prior
    from fpgs_flow.recon.trainer import TrainConfig, evaluate, train
    from fpgs_flow.recon.views import load_views, scene_extent

    set_threads(args.threads)
    torch.set_num_threads(1)  # as the reconstruct stage: the kernels carry the parallel work
    manifest = next(p for p in sorted((args.workspace / "artifacts" / "ingest" / "_").iterdir())
                    if (p / "manifest").is_dir()) / "manifest"
    prior_store = artifact_with(args.workspace, "prior", {"iterations": args.prior_iterations}) / "store"
    views, test = load_views(manifest, "train"), load_views(manifest, "test")
    _, extent = scene_extent([v.camera for v in views])
    prior = load_prior(prior_store)  # the whole prior: no block box
    g = prior.gaussians
    cfg = TrainConfig(iterations=args.iterations, sh_degree=g.sh_degree, opacity_reset_every=0, checkpoint_every=0,
                      densify_from=args.densify_from, densify_every=args.densify_every,
                      densify_until=args.densify_until,
                      schedule_offset=prior.trained_iterations, initial_sh_degree=prior.sh_degree)
    t0 = time.perf_counter()
    result = train(views, g, cfg, extent)
    print(json.dumps({
        "prior": str(prior_store), "prior_gaussians": g.n, "psnr_prior": round(evaluate(g, test)["psnr"], 3),
        "iterations": args.iterations, "densify_until": args.densify_until,
        "psnr_finetuned": round(evaluate(result.gaussians, test)["psnr"], 3),
        "gaussians": result.n_gaussians, "seconds": round(time.perf_counter() - t0, 1),
    }, indent=1))


if __name__ == "__main__":
    main()
