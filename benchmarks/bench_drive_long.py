"""The long drive at growing lengths (issue 34): pipeline_drive_long.yaml on
the long synthetic drive's first 250, 500 and 1,000 frames (both cameras,
3 styles, the surfel stand-in imported), each length one ``fpgs-flow run``.

For each length N the stand-in of those frames is placed first when it is
missing (``fpgs-flow synth surfels --frames 4:N+3 --max-views ceil(N/8)``:
one static view in 8 frames, spread along the drive; timed on its own, it
stands in for a GPU training run), then the length's pipeline runs in a
fresh process: its wall time, its peak RSS (ru_maxrss of it and its reaped
descendants) and the psutil-sampled peak of the main process and of any dask
worker. The run record gives each stage's task seconds, and augment_frames'
records the images rendered, hence the render throughput. A log-log fit of
each stage's seconds against N gives its growth exponent, and from it the
projected seconds at 10,000 frames; the peak RSS is projected the same way.
Prints the JSON and appends it to benchmarks/results/drive_long.json.

    FPGS_FLOW_WEIGHTS=../shared/weights nice -n 5 python benchmarks/bench_drive_long.py --lengths 250,500

``--collect`` only reads the workspaces of lengths already run (no runs).
"""

from __future__ import annotations

import argparse
import json
import math
import os
import platform
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

HERE = Path(__file__).resolve().parent
ROOT = HERE.parent
sys.path.insert(0, str(HERE))

from bench_scale import fit_exponent, latest_run, stage_facts, timed  # noqa: E402

DRIVE = "workspace/datasets/sample_drive_long"
FIRST = 4  # the drive's first posed frame
STAGES = ["ingest", "reconstruct", "index", "features", "autoencoder", "lift", "scene_cache", "dictionary",
          "stylize", "augment_frames", "augment"]
TARGET = 10_000


def pipeline(n: int) -> Path:
    return ROOT / ("pipeline_drive_long.yaml" if n == 1000 else f"benchmarks/pipeline_drive_long_{n}.yaml")


def standin(n: int) -> Path:
    return ROOT / "workspace" / "standins" / ("sample_drive_long_4d.ply" if n == 1000 else f"sample_drive_long_{n}_4d.ply")


def workspace(n: int) -> Path:
    return ROOT / "workspace" / ("drive_long" if n == 1000 else f"drive_long_{n}")


def make_standin(n: int, env: dict[str, str], log: Path) -> dict[str, Any] | None:
    """Place the stand-in of the first n frames unless it exists; its timing."""
    ply = standin(n)
    if ply.is_file():
        return None
    ply.parent.mkdir(parents=True, exist_ok=True)
    cmd = [sys.executable, "-m", "fpgs_flow.cli", "synth", "surfels", "--dataset", str(ROOT / DRIVE), "--frames",
           f"{FIRST}:{FIRST + n - 1}", "--max-views", str(math.ceil(n / 8)), "--out", str(ply)]
    t = timed(cmd, env, log)
    if t["rc"] != 0:
        raise SystemExit(f"stand-in of {n} frames failed (see {log})")
    return t


def length_facts(n: int, run: dict[str, Any] | None) -> dict[str, Any]:
    ws = workspace(n)
    stages = {s: stage_facts(ws, s) for s in STAGES}
    images = 0
    for meta in ws.glob("artifacts/augment_frames/*/*/_meta.json"):
        keys = {v.get("key") for t, v in latest_run(ws)["tasks"].items() if t.startswith("augment_frames[")}
        if meta.parent.name in keys:
            images += int((json.loads(meta.read_text()).get("record") or {}).get("images") or 0)
    render_s = stages["augment_frames"]["task_seconds"]
    out: dict[str, Any] = {"frames": n, "stage_task_s": {s: f["task_seconds"] for s, f in stages.items()},
                           "stage_tasks": {s: f["tasks"] for s, f in stages.items()},
                           "images": images, "images_per_s": round(images / render_s, 3) if render_s else None,
                           # a frame is both cameras' images of one frame index
                           "frames_per_s": round(images / 2 / render_s, 3) if render_s else None}
    failed = {s: f["failed"] for s, f in stages.items() if "failed" in f}
    if failed:
        out["failed"] = failed
    reads = {s: {k: f[k] for k in ("bytes_read_per_view", "bytes_drawn_per_view") if k in f} for s, f in stages.items()}
    out["reads"] = {s: v for s, v in reads.items() if v}
    if run is not None:
        out.update({"wall_s": run["wall_s"], "rc": run["rc"], "peak_rss_mb": run["ru_maxrss_mb"],
                    "main_peak_rss_mb": run["main_peak_rss_mb"], "worker_peak_rss_mb": run["child_peak_rss_mb"]})
    return out


def project(lengths: list[dict[str, Any]]) -> dict[str, Any]:
    """Exponent per stage (log-log fit in N) and the seconds at TARGET frames."""
    ns = [r["frames"] for r in lengths]
    big = max(lengths, key=lambda r: r["frames"])
    exps, at = {}, {}
    for s in STAGES:
        k = fit_exponent(ns, [r["stage_task_s"].get(s) for r in lengths])
        exps[s] = k
        if k is not None:
            at[s] = round(big["stage_task_s"][s] * (TARGET / big["frames"]) ** k, 1)
    out = {"exponent_k": exps, "projected_task_s": at, "projected_task_s_sum": round(sum(at.values()), 1)}
    rss = [r.get("peak_rss_mb") for r in lengths]
    if all(rss):
        k = fit_exponent(ns, rss)
        out["rss_exponent_k"] = k
        out["projected_peak_rss_mb"] = round(big["peak_rss_mb"] * (TARGET / big["frames"]) ** (k or 0), 1)
    return out


def render_rate(n: int, frames: int) -> dict[str, Any]:
    """augment_frames' renders of the first ``frames`` posed frames (both
    cameras) of the length's unstylised indexed store (its ``index`` stage),
    read frame by frame through a shard cache, then from the whole store held
    as tensors: seconds per image each way and the images compared."""
    import resource
    import tempfile

    import numpy as np

    from fpgs_flow.data.manifest import load_manifest
    from fpgs_flow.dynamic.augment import posed_frames, render_augmented_frames
    from fpgs_flow.dynamic.boxes import BoxTracks
    from fpgs_flow.gaussians.store import GaussianStore
    from fpgs_flow.gaussians.tensors import GaussianTensors
    from fpgs_flow.evaluation.views import read_rgb_float as read_rgb

    ws = workspace(n) / "artifacts"
    store = GaussianStore.open(sorted(ws.glob("index/*/*/store"), key=lambda p: p.stat().st_mtime)[-1])
    tracks = BoxTracks.load(sorted(ws.glob("reconstruct/*/*/boxes.json"), key=lambda p: p.stat().st_mtime)[-1])
    man = load_manifest(sorted(ws.glob("ingest/*/*/manifest"), key=lambda p: p.stat().st_mtime)[-1],
                        project=pipeline(n).parent)
    rows = posed_frames(man.frame_rows(), None, ["00", "01"])
    rows = [r for r in rows if int(r["frame_index"]) < FIRST + frames]
    out: dict[str, Any] = {"frames": frames, "images": len(rows), "gaussians": store.n}
    with tempfile.TemporaryDirectory(prefix="drive_long_render_") as tmp:
        for how, g in (("indexed", store), ("whole", None)):
            t0 = time.perf_counter()
            g = GaussianTensors.from_store(store) if g is None else g
            render_augmented_frames(g, tracks, rows, Path(tmp) / how, sequence=str(rows[0]["sequence"]), sh_degree=0)
            secs = time.perf_counter() - t0
            out[how] = {"seconds": round(secs, 2), "images_per_s": round(len(rows) / secs, 3),
                        "peak_rss_mb_so_far": round(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024, 1)}
        pngs = sorted(p.relative_to(Path(tmp) / "whole") for p in (Path(tmp) / "whole").rglob("*.png"))
        out["identical_images"] = all(np.array_equal(read_rgb(Path(tmp) / "whole" / p), read_rgb(Path(tmp) / "indexed" / p))
                                      for p in pngs)
    return out


def main(argv: list[str] | None = None) -> dict[str, Any]:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--lengths", default="250,500,1000", help="frame counts (125, 250, 500, 1000)")
    ap.add_argument("--collect", action="store_true", help="read the workspaces only, run nothing")
    ap.add_argument("--render-frames", type=int, default=0,
                    help="only time augment_frames' renders of this many frames of each length's built index store")
    ap.add_argument("--out", default=str(HERE / "results" / "drive_long.json"), help="results list to append to")
    a = ap.parse_args(argv)
    env = dict(os.environ)
    lengths, standins = [], {}
    for n in [int(x) for x in a.lengths.split(",")]:
        if not pipeline(n).is_file():
            raise SystemExit(f"{pipeline(n)}: no pipeline for {n} frames (125, 250, 500 or 1000)")
        if a.render_frames:
            lengths.append({"frames": n, "render": render_rate(n, a.render_frames)})
            print(json.dumps(lengths[-1]), flush=True)
            continue
        run = None
        if not a.collect:
            log = ROOT / "workspace" / f"bench_drive_long_{n}.log"
            log.parent.mkdir(parents=True, exist_ok=True)
            standins[n] = make_standin(n, env, log)
            run = timed([sys.executable, "-m", "fpgs_flow.cli", "run", str(pipeline(n)), "--no-progress"], env, log)
        lengths.append(length_facts(n, run))
        print(json.dumps(lengths[-1]), flush=True)
    numbers = {"lengths": lengths, "standins": {str(k): v for k, v in standins.items() if v},
               **({} if a.render_frames else project(lengths))}
    commit = subprocess.run(["git", "rev-parse", "--short", "HEAD"], cwd=ROOT, capture_output=True, text=True).stdout.strip()
    record = {"date": time.strftime("%Y-%m-%d"), "commit": commit or None,
              "what": "the long drive at growing lengths (pipeline_drive_long.yaml, both cameras, 3 styles, imported stand-in)",
              "command": "FPGS_FLOW_WEIGHTS=../shared/weights nice -n 5 python benchmarks/bench_drive_long.py "
                         f"--lengths {a.lengths}" + (" --collect" if a.collect else "")
                         + (f" --render-frames {a.render_frames}" if a.render_frames else ""),
              "machine": {"cores": os.cpu_count(), "cpu": platform.processor() or platform.machine(),
                          "load": "shared with other agents' jobs"},
              "numbers": numbers}
    print(json.dumps(record, indent=1))
    out = Path(a.out)
    prev = json.loads(out.read_text()) if out.is_file() else []
    out.write_text(json.dumps(prev + [record], indent=1) + "\n")
    return record


if __name__ == "__main__":
    main()
