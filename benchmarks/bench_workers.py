"""Scale-out benchmark: the lift (view chunks of ``lift_views``, then one
reduction per block) and the chunked render on one and on two dask workers
(one thread per task), same pipeline, same workspace, one benchmark run
(issue 19: >= 1.6x with two workers).

A synthetic town and a surfel scene of it (``fpgs-flow synth city`` and
``synth surfels``: no training) enter the pipeline ingest -> import_scene ->
partition (2x2 blocks) -> index_scene -> features -> autoencoder ->
lift_views (``view_chunks`` parts) -> lift (per block, from the parts' sums)
-> render (``view_chunks`` chunks of the views) -> collect_views, as in
pipeline_city_large.yaml. Everything up to the autoencoder runs once; then
the lift (``lift_views`` and ``lift``) and ``render_chunks`` are re-executed
(``force``) alternately with 1 and 2
workers, ``--repeats`` times each, and the wall clock of each forced run
(cluster start included: both counts pay it) is reported with the ratio of
the medians.

    python benchmarks/bench_workers.py --size small --gaussians 400000 --out /tmp/bench_workers
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import time
from pathlib import Path

from fpgs_flow.samples.city_pipelines import (
    LABEL_FEATURES,
    chunked_lift,
    city_manifest,
    pipeline_head,
    stage,
)


def pipeline(chunks: int) -> str:
    """The measured pipeline (pipeline_city_large.yaml's lift and render) on ``chunks`` view chunks."""
    return (pipeline_head(extra=f"view_chunks: {chunks}\nscheduler: {{workers: 1, threads_per_task: 1}}\n")
            + stage("import_scene", "import_scene", inputs="manifest: ingest.manifest")
            + stage("partition", "partition", inputs="manifest: ingest.manifest", params="grid: [2, 2]")
            + stage("index_scene", "index_scene", inputs="store: import_scene.store, blocks: partition.blocks")
            + LABEL_FEATURES
            + stage("autoencoder", "autoencoder", inputs="features: features", params="epochs: 1, min_steps: 60")
            + chunked_lift("index_scene.store")
            + stage("render_chunks", "render", partition="chunk", inputs="store: index_scene.store, manifest: ingest.manifest",
                    params="split: all, trajectory_runs: 0, render_latents: false")
            + stage("render", "collect_views", inputs="views: render_chunks"))


def prepare(out: Path, size: str, gaussians: int, chunks: int) -> Path:
    """The dataset, its surfel scene and the pipeline (made once, reused)."""
    data, ply = out / f"city_{size}", out / f"surfels_{size}_{gaussians}.ply"
    cli = [sys.executable, "-m", "fpgs_flow.cli"]
    if not data.is_dir():
        subprocess.run(cli + ["synth", "city", "--size", size, "--out", str(data)], check=True)
    if not ply.is_file():
        subprocess.run(cli + ["synth", "surfels", "--dataset", str(data), "--out", str(ply),
                              "--gaussians", str(gaussians)], check=True)
    project = out / f"project_{size}_{gaussians}_{chunks}"
    project.mkdir(parents=True, exist_ok=True)
    (project / "city.yaml").write_text(city_manifest(data, extra=f"scene: {{ply: {ply}, format: inria}}\n"))
    (project / "pipeline.yaml").write_text(pipeline(chunks))
    return project / "pipeline.yaml"


#: The stages each measured part re-executes.
PARTS = {"lift": ["lift_views", "lift"], "render_chunks": ["render_chunks"]}


def timed_run(pipeline: Path, workers: int, force: list[str]) -> float:
    from fpgs_flow.engine.config import load_pipeline
    from fpgs_flow.engine.execute import run_pipeline

    t0 = time.perf_counter()
    res = run_pipeline(load_pipeline(pipeline), workers=workers, force=force)
    wall = time.perf_counter() - t0
    if not res.ok:
        raise SystemExit(f"{force} with {workers} worker(s) failed: {res.errors}")
    return wall


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--size", default="small", choices=["tiny", "small", "medium", "large"])
    ap.add_argument("--gaussians", type=int, default=400_000)
    ap.add_argument("--chunks", type=int, default=4, help="view_chunks of the render")
    ap.add_argument("--repeats", type=int, default=2)
    ap.add_argument("--out", type=Path, default=Path("/tmp/bench_workers"))
    a = ap.parse_args()
    os.environ.setdefault("FPGS_FLOW_WEIGHTS", str(Path(__file__).resolve().parents[2] / "shared" / "weights"))
    pipeline = prepare(a.out.resolve(), a.size, a.gaussians, a.chunks)  # city.yaml's paths are read from its folder
    from fpgs_flow.engine.config import load_pipeline
    from fpgs_flow.engine.execute import run_pipeline

    t0 = time.perf_counter()
    first = run_pipeline(load_pipeline(pipeline), workers=1)
    if not first.ok:
        raise SystemExit(f"pipeline failed: {first.errors}")
    setup_s = time.perf_counter() - t0
    walls: dict[str, dict[int, list[float]]] = {part: {1: [], 2: []} for part in PARTS}
    for _ in range(a.repeats):
        for part, stages in PARTS.items():
            for w in (1, 2):
                walls[part][w].append(round(timed_run(pipeline, w, stages), 2))
    result = {
        "size": a.size, "gaussians": a.gaussians, "view_chunks": a.chunks, "blocks": 4, "repeats": a.repeats,
        "cpu_count": os.cpu_count(), "first_run_seconds": round(setup_s, 1),
        "stages": {s: {"re_executed": PARTS[s], "workers_1_seconds": v[1], "workers_2_seconds": v[2],
                       "speedup": round(statistics.median(v[1]) / statistics.median(v[2]), 3)}
                   for s, v in walls.items()},
    }
    print(json.dumps(result, indent=1))


if __name__ == "__main__":
    main()
