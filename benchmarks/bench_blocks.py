"""Large-scale benchmark: the synthetic city split 2x2, per-block
reconstruction as dask tasks, merge; against one reconstruction of the whole
scene with the same total iterations.

Prints JSON with
- wall clock of the 4 block tasks with --workers 1 and --workers 2 (same
  pipeline, separate workspaces, one benchmark run) and their ratio;
- held-out PSNR of the merged scene and of the single-block scene;
- PSNR of test views that look across block boundaries versus views inside
  one block (a view is "across" when less than ``--inside-share`` of its
  rendered surface falls in one block's core), for the merged and the single
  scene, and the seam penalty: how much more the merged scene loses against
  the single one on the views across boundaries than on those inside.

    python benchmarks/bench_blocks.py --size small --iterations 600 --out /tmp/bench_blocks

``--figure PNG`` also writes the seam picture of the docs: for the test view
that looks most across block boundaries, the ground truth, the blocks
concatenated as trained (before: every block's Gaussians, overlapping
regions modelled twice, each block's floaters beyond its region kept), the
merged scene (after: each block cropped to its core) and the single scene.
"""

from __future__ import annotations

import argparse
import json
import shutil
import sys
import time
from pathlib import Path

import numpy as np

from fpgs_flow.samples.city_pipelines import (
    block_stages,
    city_manifest,
    pipeline_head,
    stage,
)


def scaled_schedule(params: dict, iterations: int, factor: int) -> dict:
    """The per-block schedule stretched to ``factor`` times the iterations
    for the single-scene run: the end of densification and the SH steps.
    The densification interval is not stretched, so the single scene
    densifies 4x as often; blocks densifying as often (every 25 of their
    300 iterations) scored lower, see docs/benchmarks.md."""
    out = {**params, "iterations": factor * iterations}
    for key in ("densify_until", "sh_increase_every"):
        if key in params:
            out[key] = factor * params[key]
    return out


def _inside(params: dict) -> str:
    """``params`` as the insides of a flow mapping, as ``stage`` takes them."""
    return json.dumps(params)[1:-1]


def write_pipeline(folder: Path, dataset: Path, params: dict, iterations: int, upto: str,
                   threads_per_task: int | None = None, single: dict | None = None,
                   prior: dict | None = None) -> Path:
    """The pipeline up to and including stage ``upto`` (partition, merge or
    single); ``threads_per_task`` None: the engine's default (cores / workers).
    ``single``: the single scene's params (default: the block schedule
    stretched 4x); ``prior``: params of a global prior that every block
    fine-tunes (trained with the partition, before the timed block tasks)."""
    folder.mkdir(parents=True, exist_ok=True)
    scheduler = f"scheduler: {{threads_per_task: {threads_per_task}}}\n" if threads_per_task else ""
    text = (pipeline_head(str(folder / "ws"), str(dataset), extra=scheduler)
            + block_stages(_inside({**params, "iterations": iterations}), grid="[2, 2]",
                           prior=_inside(prior) if prior else None)
            + stage("single", "reconstruct", inputs="manifest: ingest.manifest",
                    params=_inside(single or scaled_schedule(params, iterations, 4))))
    following = {"partition": "  - name: reconstruct", "merge": "  - name: single", "single": None}[upto]
    if following:
        text = text[: text.index(following)]
    path = folder / "pipeline.yaml"
    path.write_text(text)
    return path


def view_psnrs(store: Path, manifest: Path, layout, inside_share: float) -> list[dict]:
    import torch

    from fpgs_flow.gaussians.render import render
    from fpgs_flow.gaussians.tensors import GaussianTensors
    from fpgs_flow.recon.losses import psnr
    from fpgs_flow.recon.views import load_views

    g = GaussianTensors.from_store(store)
    out = []
    with torch.no_grad():
        for v in load_views(manifest, "test"):
            r = render(g, v.camera)
            share = surface_block_share(r.depth.numpy(), r.alpha.numpy(), v.camera, layout)
            out.append({"psnr": psnr(r.rgb, v.image), "max_block_share": share, "across": bool(share < inside_share)})
    return out


def surface_block_share(depth: np.ndarray, alpha: np.ndarray, cam, layout) -> float:
    """The largest share of a rendered view's surface (alpha > 0.5) that one block's core holds."""
    h, w = depth.shape
    ys, xs = np.mgrid[0:h, 0:w]
    valid = alpha > 0.5
    rays = np.stack([(xs + 0.5 - cam.cx) / cam.fx, (ys + 0.5 - cam.cy) / cam.fy, np.ones_like(depth, dtype=np.float64)], -1)
    pts_cam = rays[valid] * depth[valid][:, None]
    pts = pts_cam @ cam.cam_to_world[:3, :3].T + cam.cam_to_world[:3, 3]
    share = np.bincount(layout.assign_core(pts), minlength=len(layout.blocks)) / max(1, len(pts))
    return float(share.max())


def seam_figure(path: Path, arts: dict[str, Path], manifest: Path, layout, merged: list[dict]) -> dict:
    """Before/after picture of the merge on the most boundary-crossing test view."""
    import cv2
    import torch

    from fpgs_flow.gaussians.render import render
    from fpgs_flow.gaussians.tensors import GaussianTensors
    from fpgs_flow.recon.losses import psnr
    from fpgs_flow.recon.views import load_views

    views = load_views(manifest, "test")
    k = int(np.argmin([v["max_block_share"] for v in merged]))
    view = views[k]
    blocks = sorted(t for t in arts if t.startswith("reconstruct["))
    parts = [GaussianTensors.from_store(arts[t] / "store").to_arrays() for t in blocks]
    union = GaussianTensors.from_arrays({f: np.concatenate([a[f] for a in parts]) for f in parts[0]})
    scenes = {"ground truth": None, "before: blocks as trained": union,
              "after: merged (cores)": GaussianTensors.from_store(arts["merge[_]"] / "store"),
              "single scene": GaussianTensors.from_store(arts["single[_]"] / "store")}
    tiles, scores = [], {}
    with torch.no_grad():
        for name, g in scenes.items():
            img = view.image if g is None else render(g, view.camera).rgb.clamp(0, 1)
            if g is not None:
                scores[name] = round(psnr(img, view.image), 2)
            tile = (img.numpy() * 255).astype(np.uint8)[..., ::-1].copy()
            tile = cv2.resize(tile, (tile.shape[1] * 2, tile.shape[0] * 2), interpolation=cv2.INTER_NEAREST)
            label = name if g is None else f"{name} {scores[name]:.1f} dB"
            cv2.putText(tile, label, (4, 14), cv2.FONT_HERSHEY_SIMPLEX, 0.42, (255, 255, 255), 1, cv2.LINE_AA)
            tiles.append(tile)
    path.parent.mkdir(parents=True, exist_ok=True)
    cv2.imwrite(str(path), np.concatenate(tiles, axis=1))
    return {"figure": str(path), "figure_view": k, "figure_max_block_share": merged[k]["max_block_share"],
            "figure_psnr": scores}


def run_or_exit(pipeline_yaml: Path, workers: int | None = None):  # type: ignore[no-untyped-def]
    """Run a benchmark pipeline; on a failed task print its errors as JSON and exit 1."""
    from fpgs_flow.engine.config import load_pipeline
    from fpgs_flow.engine.execute import run_pipeline

    res = run_pipeline(load_pipeline(pipeline_yaml), workers=workers)
    if not res.ok:
        print(json.dumps({"error": res.errors}), file=sys.stderr)
        sys.exit(1)
    return res


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--size", default="small", choices=["tiny", "small", "medium"])
    ap.add_argument("--iterations", type=int, default=600,
                    help="per block (the single scene gets the prior's iterations + 4x)")
    ap.add_argument("--params", default="{}", help="extra reconstruct params of the blocks as JSON")
    ap.add_argument("--prior-params", default=None,
                    help="reconstruct params (JSON, with iterations) of a global prior that every block "
                         "fine-tunes; trained once, before the timed block tasks, and counted in the total")
    ap.add_argument("--single-params", default=None,
                    help="the single scene's params as JSON (default: the block params with the end of "
                         "densification, the SH steps and the iterations stretched 4x)")
    ap.add_argument("--inside-share", type=float, default=0.8)
    ap.add_argument("--out", type=Path, default=Path("/tmp/fpgs_bench_blocks"))
    ap.add_argument("--keep", action="store_true",
                    help="reuse earlier workspaces (the timing then covers only what is not cached)")
    ap.add_argument("--figure", type=Path, default=None, help="write the before/after seam picture here (PNG)")
    ap.add_argument("--threads-per-task", type=int, default=None,
                    help="threads of every task in both runs (default: the engine's cores / workers, so that "
                         "--workers 1 gives its one task all cores)")
    ap.add_argument("--workers-runs", default="2,1",
                    help="worker counts to time, comma separated; the PSNRs and the single scene come from the first")
    args = ap.parse_args()

    from fpgs_flow.blocks.manifest import read_blocks
    from fpgs_flow.samples.city import generate_city
    params = json.loads(args.params)
    prior = json.loads(args.prior_params) if args.prior_params else None
    single_params = json.loads(args.single_params) if args.single_params else scaled_schedule(params, args.iterations, 4)
    total_blocks = (prior or {}).get("iterations", 0) + 4 * args.iterations
    if single_params.get("iterations", 3000) != total_blocks:
        ap.error(f"the single scene gets {single_params.get('iterations', 3000)} iterations but the blocks "
                 f"{total_blocks} in total (prior + 4 x --iterations)")
    data_root = args.out / f"city_{args.size}"
    if not data_root.exists():
        generate_city(data_root, args.size, 0)
    dataset = args.out / "city.yaml"
    dataset.write_text(city_manifest(data_root))

    result: dict = {"size": args.size, "iterations_per_block": args.iterations, "params": params,
                    "prior_params": prior, "single_params": single_params, "total_iterations": total_blocks}
    walls = {}
    runs = [int(x) for x in args.workers_runs.split(",")]
    result["threads_per_task"] = args.threads_per_task or "cores / workers"
    first_ws = args.out / f"w{runs[0]}" / "ws"
    arts: dict[str, Path] = {}  # task id -> artifact folder, of the first workspace (its runs, cached or not)
    for workers in runs:
        folder = args.out / f"w{workers}"
        if folder.exists() and not args.keep:
            shutil.rmtree(folder)

        def pipeline(upto: str, threads: int | None = None) -> Path:
            return write_pipeline(folder, dataset, params, args.iterations, upto, threads, single_params, prior)

        prior_art = first_ws / "artifacts" / "prior"
        if prior and workers != runs[0] and prior_art.is_dir() and not (folder / "ws" / "artifacts" / "prior").exists():
            # the prior is content-addressed: a copy is a cache hit, so it is trained once per benchmark
            shutil.copytree(prior_art, folder / "ws" / "artifacts" / "prior")
        # ingest + partition (+ prior) first, so that the timed part is the block tasks (+ merge)
        t0 = time.perf_counter()
        res = run_or_exit(pipeline("partition"))
        if workers == runs[0]:
            arts.update(res.artifacts)
            if prior:
                result["prior_and_partition_seconds"] = round(time.perf_counter() - t0, 1)
        t0 = time.perf_counter()
        res = run_or_exit(pipeline("merge", args.threads_per_task), workers)
        walls[workers] = time.perf_counter() - t0
        if workers == runs[0]:
            arts.update(res.artifacts)
            t0 = time.perf_counter()
            res = run_or_exit(pipeline("single"))
            arts.update(res.artifacts)
            result["single_seconds"] = round(time.perf_counter() - t0, 1)
    result["blocks_wall_seconds"] = {f"workers_{k}": round(v, 1) for k, v in walls.items()}
    if 1 in walls and 2 in walls:
        result["speedup_workers_2"] = round(walls[1] / walls[2], 3)

    manifest = arts["ingest[_]"] / "manifest"
    layout = read_blocks(arts["partition[_]"] / "blocks")
    merged = view_psnrs(arts["merge[_]"] / "store", manifest, layout, args.inside_share)
    single = view_psnrs(arts["single[_]"] / "store", manifest, layout, args.inside_share)
    across = [v["psnr"] for v in merged if v["across"]]
    inside = [v["psnr"] for v in merged if not v["across"]]
    result.update({
        "psnr_merged": round(float(np.mean([v["psnr"] for v in merged])), 3),
        "psnr_single": round(float(np.mean([v["psnr"] for v in single])), 3),
        "psnr_merged_across_boundaries": round(float(np.mean(across)), 3) if across else None,
        "psnr_merged_inside_blocks": round(float(np.mean(inside)), 3) if inside else None,
        "n_views_across": len(across), "n_views_inside": len(inside),
        "cameras_per_block": {b.block_id: len(b.frame_ids) for b in layout.blocks},
    })
    result["merged_minus_single_db"] = round(result["psnr_merged"] - result["psnr_single"], 3)
    if prior:  # what the block fine-tuning adds to the prior it starts from
        result["psnr_prior"] = round(float(np.mean([v["psnr"] for v in view_psnrs(
            arts["prior[_]"] / "store", manifest, layout, args.inside_share)])), 3)
    if args.figure is not None:
        result.update(seam_figure(args.figure, arts, manifest, layout, merged))
    if across and inside:
        result["inside_minus_across_db"] = round(result["psnr_merged_inside_blocks"] - result["psnr_merged_across_boundaries"], 3)
        # The two view groups differ in content (the single scene scores them
        # several dB apart too), so a seam shows as a larger loss against the
        # single scene on the views across boundaries than on those inside.
        s_across = float(np.mean([v["psnr"] for v in single if v["across"]]))
        s_inside = float(np.mean([v["psnr"] for v in single if not v["across"]]))
        result["psnr_single_across_boundaries"] = round(s_across, 3)
        result["psnr_single_inside_blocks"] = round(s_inside, 3)
        result["seam_penalty_db"] = round((s_across - result["psnr_merged_across_boundaries"])
                                          - (s_inside - result["psnr_merged_inside_blocks"]), 3)
    print(json.dumps(result, indent=1))


if __name__ == "__main__":
    main()
