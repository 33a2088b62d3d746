"""One pipeline on a local workspace and on an ``s3://`` workspace (moto's S3
server, started here), each on a ``dask scheduler`` with N workers; on the
store, the workers run in folders of their own and, where the machine
allows, cannot see the project or the client's cache at all. Prints JSON:
both wall times and their ratio, whether every artifact's key and digest
agree, the tasks a second run executes, and the bytes each stage moved.

    python benchmarks/bench_object_store.py --tiny-city [--workers 2]
    python benchmarks/bench_object_store.py --pipeline pipeline.yaml --workers 2
    python benchmarks/bench_object_store.py --tiny-city --keep --out /dev/null   # keeps both workspaces

``--tiny-city`` builds the tiny synthetic city with every built-in stage
type (the pipeline of tests/faults/test_reproducible.py). Needs the style
weights (``FPGS_FLOW_WEIGHTS``) for pipelines that stylise.

``--city-views N`` renders the test views of the city-scale town
(``workspace/datasets/city_large``, made by ``fpgs-flow synth city --size
large``) from a surfel scene of N Gaussians (placed once, kept beside the
town), imported, indexed in space and rendered in ``view_chunks`` parallel
tasks: the bytes each worker downloads per rendered view against the bytes
that view draws (and reads, on a local workspace):

    python benchmarks/bench_object_store.py --city-views 1000000 --workers 2

``--datasets DIR`` puts DIR at the copied project's ``workspace/datasets``
(a link), for pipelines whose datasets take long to make: the city-scale
file's town and fitted 3M surfels. The workers on the store see DIR empty,
so they read the datasets only through what the client ships:

    python benchmarks/bench_object_store.py --pipeline pipeline_city_large.yaml --datasets workspace/datasets
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import shutil
import sys
import tempfile
import time
from collections import defaultdict
from pathlib import Path

HERE = Path(__file__).resolve().parent
REPO = HERE.parent
sys.path.insert(0, str(REPO / "tests"))

#: stages whose key holds the run's timings: another run, another key (docs/reliability.md)
TIMED = {"report"}


def _by_label(metas: list[dict]) -> dict[str, dict]:
    from fpgs_flow.engine.artifacts import partition_label

    return {f"{m['stage']}[{partition_label(m['partition'])}]": m for m in metas if m["stage"] not in TIMED}


def _differing_files(a: dict, b: dict, limit: int = 8) -> list[str]:
    """The files of one artifact whose digests differ between two builds (what to look at first)."""
    fa, fb = a.get("outputs_files") or {}, b.get("outputs_files") or {}
    return sorted(f for f in set(fa) | set(fb) if fa.get(f) != fb.get(f))[:limit]


def _local_metas(ws: Path) -> list[dict]:
    return [json.loads(p.read_text()) for p in sorted((ws / "artifacts").glob("*/*/*/_meta.json"))]


def _remote_metas(fs, prefix: str) -> list[dict]:
    return [json.loads(fs.cat_file(n)) for n in sorted(fs.glob(f"{prefix}/artifacts/*/*/*/_meta.json"))]


def _run(pipeline: Path, workspace: str, address: str) -> tuple[float, object]:
    from fpgs_flow.engine.config import load_pipeline
    from fpgs_flow.engine.execute import run_pipeline
    from fpgs_flow.engine.prepare import load_prepared

    load_prepared(pipeline, workspace=workspace)  # a dataset made first is not part of either time
    t0 = time.perf_counter()
    res = run_pipeline(load_pipeline(pipeline, workspace=workspace), address=address)
    return time.perf_counter() - t0, res


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--pipeline", type=Path)
    ap.add_argument("--tiny-city", action="store_true")
    ap.add_argument("--city-views", type=int, default=None, metavar="N",
                    help="render the city-scale town's test views from N surfels (bytes per view)")
    ap.add_argument("--town", type=Path, default=REPO / "workspace" / "datasets" / "city_large")
    ap.add_argument("--datasets", type=Path, default=None, metavar="DIR",
                    help="link DIR as the copied project's workspace/datasets (datasets made before, not remade)")
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--out", type=Path, default=HERE / "results" / "object_store.json")
    ap.add_argument("--keep", action="store_true", help="keep both workspaces (printed) to compare artifacts that differ")
    args = ap.parse_args()
    from support.dask_cluster import can_hide_folders, local_dask
    from support.s3_server import s3_server

    scratch = Path(tempfile.mkdtemp(prefix="bench-object-store-"))
    if args.tiny_city:
        from support.closure_pipelines import city_project

        from fpgs_flow.samples.city import generate_city

        generate_city(scratch / "tiny_city", "tiny", 0)
        pipeline = city_project(scratch / "project", scratch / "tiny_city")
        name = "tiny city (every built-in stage type)"
    elif args.city_views:
        pipeline = city_views_project(scratch / "project", args.town.resolve(), args.city_views)
        name = f"city-scale town's test views, {args.city_views:,} surfels, imported, indexed, rendered in 8 chunks"
    else:  # a copy of the pipeline's folder (not its workspace): its publish links stay as they are
        src = args.pipeline.resolve().parent
        shutil.copytree(src, scratch / "project", symlinks=True, ignore=shutil.ignore_patterns(
            "workspace", ".fpgs", ".git", ".ci-venv", "__pycache__", "outputs", "report", "*.egg-info"))
        pipeline = scratch / "project" / args.pipeline.name
        name = str(args.pipeline)
        if args.datasets:
            (scratch / "project" / "workspace").mkdir()
            (scratch / "project" / "workspace" / "datasets").symlink_to(args.datasets.resolve())
    os.environ["FPGS_FLOW_CACHE"] = str(scratch / "client-cache")
    out: dict = {"bench": "object_store", "pipeline": name, "workers": args.workers, "host": platform.node(),
                 "cpus": os.cpu_count(), "load_before": os.getloadavg()[0]}
    with s3_server() as s3:  # it sets the AWS_* variables the workers inherit
        env = {k: v for k, v in os.environ.items() if k != "FPGS_FLOW_CACHE"}
        env["PYTHONPATH"] = os.pathsep.join([str(REPO), str(pipeline.parent)])
        local_ws = scratch / "local-ws"
        with local_dask(scratch, env, n_workers=args.workers) as cluster:
            out["local_s"], local = _run(pipeline, str(local_ws), cluster.address)
        assert local.ok, local.errors
        dirs = [scratch / f"worker{i}" for i in range(args.workers)]
        for d in dirs:
            d.mkdir()
        (scratch / "client-cache").mkdir(exist_ok=True)
        seen_by_client = [pipeline.parent, scratch / "client-cache"] + ([args.datasets.resolve()] if args.datasets else [])
        hide = seen_by_client if can_hide_folders() else None
        out["workers_see_the_project"] = hide is None
        url = f"s3://{s3.bucket}/ws"
        with local_dask(scratch, env, n_workers=args.workers, worker_dirs=dirs, hide=hide) as cluster:
            out["s3_s"], remote = _run(pipeline, url, cluster.address)
            assert remote.ok, remote.errors
            out["s3_second_run_s"], again = _run(pipeline, url, cluster.address)
        out["s3_over_local"] = round(out["s3_s"] / out["local_s"], 3)
        out["second_run_executed"] = len(again.ids("executed"))
        fs = s3.fs()
        ma, mb = _by_label(_local_metas(local_ws)), _by_label(_remote_metas(fs, f"{s3.bucket}/ws"))
        a = {k: (m["key"], m["outputs_digest"]) for k, m in ma.items()}
        b = {k: (m["key"], m["outputs_digest"]) for k, m in mb.items()}
        out["artifacts"] = len(a)
        out["digests_equal"] = a == b
        out["differ"] = sorted(k for k in set(a) | set(b) if a.get(k) != b.get(k))[:20]
        out["differing_files"] = {k: _differing_files(ma.get(k, {}), mb.get(k, {})) for k in out["differ"]}
        if args.keep:
            fs.get(f"{s3.bucket}/ws", str(scratch / "s3-ws"), recursive=True)
        record = json.loads(fs.cat_file(f"{s3.bucket}/ws/runs/{remote.run_id}.json"))
        moved: dict[str, dict[str, int]] = defaultdict(lambda: {"uploaded_bytes": 0, "downloaded_bytes": 0, "tasks": 0})
        for entry in record["tasks"].values():
            if entry.get("transfer"):
                row = moved[entry["stage"]]
                row["tasks"] += 1
                for k in ("uploaded_bytes", "downloaded_bytes"):
                    row[k] += int(entry["transfer"].get(k, 0))
        out["bytes_by_stage"] = dict(sorted(moved.items()))
        if args.city_views:
            out["per_view"] = bytes_per_view(_local_metas(local_ws), record, _remote_metas(fs, f"{s3.bucket}/ws"))
    out["load_after"] = os.getloadavg()[0]
    if args.keep:
        print(f"kept: {scratch} (local-ws, s3-ws)", file=sys.stderr)
    else:
        shutil.rmtree(scratch, ignore_errors=True)
    print(json.dumps(out, indent=1))
    _append(args.out, out, " ".join(["python", "benchmarks/bench_object_store.py", *sys.argv[1:]]))


def city_views_project(folder: Path, town: Path, n: int) -> Path:
    """A project that imports N surfels of ``town`` and renders its test views in 8 chunks."""
    import subprocess

    if not (town / "sparse").is_dir():
        sys.exit(f"{town}: no town there; make it with `fpgs-flow synth city --size large --seed 0 --out {town}`")
    ply = town.parent / f"{town.name}_surfels_{n}.ply"
    if not ply.is_file():  # placed, not fitted: the bytes a view draws do not depend on the fit
        subprocess.run([sys.executable, "-m", "fpgs_flow.cli", "synth", "surfels", "--dataset", str(town),
                        "--gaussians", str(n), "--out", str(ply)], check=True)
    (folder / "data_manifests").mkdir(parents=True)
    (folder / "data_manifests" / "town.yaml").write_text(
        f"name: town\nreader: colmap\nroot: {town}\nsequences: ['0']\ntest_every: 8\n"
        f"scene: {{ply: {ply}, format: inria}}\n")
    path = folder / "pipeline.yaml"
    path.write_text("""workspace: ws
dataset: data_manifests/town.yaml
view_chunks: 8
stages:
  - {name: ingest, uses: ingest}
  - {name: import_scene, uses: import_scene, inputs: {manifest: ingest.manifest}}
  - {name: partition, uses: partition, inputs: {manifest: ingest.manifest}, params: {grid: [3, 3], edges: point_quantiles}}
  - {name: index_scene, uses: index_scene, inputs: {store: import_scene.store, blocks: partition.blocks}}
  - {name: render, uses: render, partition: chunk, inputs: {store: index_scene.store, manifest: ingest.manifest},
     params: {trajectory_runs: 0, render_latents: false}}
""")
    return path


def bytes_per_view(local: list[dict], record: dict, remote: list[dict]) -> dict:
    """Per rendered view: what a local run reads and draws, and what the
    s3 run's workers downloaded for the render tasks (each worker fetches an
    input once and keeps it for its later tasks)."""
    def rec(metas: list[dict]) -> list[dict]:
        return [m["record"] for m in metas if m["stage"] == "render" and (m.get("record") or {}).get("views")]

    renders = rec(local)
    views = sum(r["views"] for r in renders)
    drawn = sum(r["bytes_drawn_per_view"] * r["views"] for r in renders) / max(1, views)
    read = sum(r["bytes_read_per_view"] * r["views"] for r in renders) / max(1, views)
    down = sum(int((e.get("transfer") or {}).get("downloaded_bytes", 0)) for e in record["tasks"].values()
               if e.get("stage") == "render")
    remote_views = sum(r["views"] for r in rec(remote))
    per_view = down / max(1, remote_views)
    return {"views": views, "drawn_bytes": int(drawn), "local_read_bytes": int(read),
            "local_read_over_drawn": round(read / max(1.0, drawn), 3), "s3_render_downloads_bytes": down,
            "s3_downloaded_bytes": int(per_view), "s3_downloaded_over_drawn": round(per_view / max(1.0, drawn), 3)}


def _append(path: Path, out: dict, command: str) -> None:
    """Add this run to the results file (a list of records, benchmarks/tables.py's format)."""
    import subprocess

    commit = subprocess.run(["git", "rev-parse", "--short", "HEAD"], cwd=REPO, capture_output=True, text=True).stdout.strip()
    records = json.loads(path.read_text()) if path.is_file() else []
    records.append({
        "date": time.strftime("%Y-%m-%d"), "commit": commit or None, "what": out["pipeline"], "command": command,
        "machine": {"cores": out["cpus"], "gpu": None, "load": f"{out['load_before']:.1f} before, {out['load_after']:.1f} after"},
        "numbers": {k: v for k, v in out.items() if k not in ("bench", "pipeline", "host", "cpus", "load_before", "load_after")},
    })
    path.write_text(json.dumps(records, indent=1) + "\n")


if __name__ == "__main__":
    main()
