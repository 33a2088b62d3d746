"""The far limit's trade-off on a drive (issue 34): per far plane, the rows a
frame reads from the indexed store, seconds per image, peak RSS, and the
PSNR of the far-limited images against the unlimited ones (same cameras,
same store), over all pixels and over the pixels the unlimited image shows
nearer than the plane (its expected depth <= far).

Each far runs in a fresh process (its ru_maxrss) rendering what
augment_frames renders: the rows of the blocks that meet the frustum, read
through one ShardCache, the renderer culling the rest, the frame's boxes
placing the cars. Prints one JSON line per far and appends one record to
benchmarks/results/far_plane.json.

    python benchmarks/bench_far_plane.py --store STORE --boxes boxes.json --manifest MANIFEST \\
        --frames 4:128:4 --fars none,200,100,50,none [--label "what the store is"]
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]


def _one(a: argparse.Namespace, out: Path) -> dict:
    from fpgs_flow.data.manifest import load_manifest
    from fpgs_flow.dynamic.boxes import BoxTracks, parse_frame_selection
    from fpgs_flow.dynamic.render import render_at
    from fpgs_flow.gaussians.camera import Camera
    from fpgs_flow.gaussians.store import GaussianStore
    from fpgs_flow.gaussians.visible import COLOUR_FIELDS, ShardCache, read_view

    far = None if a.way == "none" else float(a.way)
    store, tracks = GaussianStore.open(a.store), BoxTracks.load(a.boxes)
    rows = [r for r in load_manifest(a.manifest).frame_rows() if str(r["camera"]) in a.cameras.split(",")]
    frames = set(parse_frame_selection(a.frames, sorted({int(r["frame_index"]) for r in rows})))
    rows = sorted((r for r in rows if int(r["frame_index"]) in frames), key=lambda r: (r["frame_index"], r["camera"]))
    cache = ShardCache(store)
    read, secs = [], []
    for i, r in enumerate(rows):
        cam = Camera.from_row(r)
        t = time.perf_counter()
        view = read_view(store, cam, fields=COLOUR_FIELDS, cache=cache, per_gaussian=False, far=far)
        fr = render_at(view.gaussians, tracks, cam, float(r["frame_index"]), far=far, sh_degree=0)
        secs.append(time.perf_counter() - t)
        read.append(int(view.rows.size))
        np.save(out / f"{i:04d}.npy", np.concatenate([fr.rgb, fr.depth[..., None]], axis=2).astype(np.float32))
    return {"far": far, "n": store.n, "images": len(rows), "rows_read_mean": round(float(np.mean(read))),
            "rows_read_max": int(np.max(read)), "s_per_image": round(float(np.mean(secs)), 3),
            "s_per_image_after_first": round(float(np.mean(secs[1:] or secs)), 3),
            "peak_rss_mib": round(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024, 1)}


def _psnr(sq: float, count: int) -> float | None:
    """PSNR (images in [0, 1]) of a summed squared error; None where equal."""
    return None if sq == 0 or count == 0 else round(float(10 * np.log10(count / sq)), 2)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--store", required=True, help="a spatially indexed store (index_scene, stylize of one)")
    ap.add_argument("--boxes", required=True, help="the reconstruct's boxes.json")
    ap.add_argument("--manifest", required=True)
    ap.add_argument("--frames", default="all", help="frame selection, as render_frames' frames")
    ap.add_argument("--cameras", default="00,01")
    ap.add_argument("--fars", default="none,200,100,50")
    ap.add_argument("--label", default="", help="what the store is, for the record")
    ap.add_argument("--way", help=argparse.SUPPRESS)  # one far, in this process, images to --out
    ap.add_argument("--out", help=argparse.SUPPRESS)
    a = ap.parse_args()
    if a.way:
        print(json.dumps(_one(a, Path(a.out))))
        return
    fars = [w.strip() for w in a.fars.split(",")]
    if fars[0] != "none":
        fars = ["none"] + fars  # the reference (a later "none" again shows how much the load moved the times)
    results = []
    with tempfile.TemporaryDirectory() as tmp:
        ref = Path(tmp) / "0"
        for k, w in enumerate(fars):
            d = Path(tmp) / str(k)
            d.mkdir()
            cmd = [sys.executable, __file__, "--store", a.store, "--boxes", a.boxes, "--manifest", a.manifest,
                   "--frames", a.frames, "--cameras", a.cameras, "--way", w, "--out", str(d)]
            res = json.loads(subprocess.run(cmd, check=True, capture_output=True, text=True).stdout.splitlines()[-1])
            sq = {"all": [0.0, 0], "near": [0.0, 0]}
            worst = None
            for f in sorted(ref.glob("*.npy")):
                r, g = np.load(f), np.load(d / f.name)
                err = ((r[..., :3].astype(np.float64) - g[..., :3]) ** 2).sum(axis=2)
                sel = (r[..., 3] > 0) & (r[..., 3] <= (res["far"] or np.inf))
                sq["all"][0] += float(err.sum())
                sq["all"][1] += err.size * 3
                sq["near"][0] += float(err[sel].sum())
                sq["near"][1] += int(sel.sum()) * 3
                one = _psnr(float(err.sum()), err.size * 3)
                worst = one if worst is None or (one is not None and one < worst) else worst
            res["psnr_all_db"] = _psnr(*sq["all"])  # over all pixels of all the images
            res["psnr_all_db_worst_image"] = worst
            res["psnr_nearer_than_far_db"] = _psnr(*sq["near"])
            res["pixels_nearer_than_far"] = round(sq["near"][1] / max(sq["all"][1], 1), 4)
            res["load_average_1min"] = round(os.getloadavg()[0], 2)
            print(json.dumps(res), flush=True)
            results.append(res)
    head = subprocess.run(["git", "rev-parse", "--short", "HEAD"], cwd=ROOT, capture_output=True, text=True,
                          check=False).stdout.strip()
    loads = [r["load_average_1min"] for r in results]
    record = {"date": time.strftime("%Y-%m-%d"), "commit": head or None,
              "what": f"{a.label or 'a store'} ({results[0]['n']:,} rows): {results[0]['images']} images of cameras "
                      f"{a.cameras}, frames {a.frames}, per far (the working tree on top of {head})",
              "command": "python benchmarks/bench_far_plane.py --store STORE --boxes boxes.json --manifest MANIFEST "
                         f"--frames {a.frames} --cameras {a.cameras} --fars {a.fars}",
              "machine": {"cores": os.cpu_count(), "cpu": platform.machine(),
                          "load": f"load average {min(loads):g}-{max(loads):g}, shared with other jobs"},
              "numbers": {"frames": a.frames, "cameras": a.cameras, "rows": results[0]["n"], "results": results}}
    out = ROOT / "benchmarks" / "results" / "far_plane.json"
    past = json.loads(out.read_text()) if out.is_file() else []
    out.write_text(json.dumps(past + [record], indent=1))


if __name__ == "__main__":
    main()
