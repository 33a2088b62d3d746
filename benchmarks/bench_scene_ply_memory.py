"""Peak memory of render_frames' scene.ply and frames, per way of doing them.

Each way runs in a fresh process (its ru_maxrss, printed as one JSON line):

- ``imports``: the modules only (the floor under every other number);
- ``placed_whole``: the store loaded as tensors, placed whole at the frame,
  then written (what render_frames did before it streamed the .ply);
- ``streamed_tensors``: the store loaded as tensors, placed and written
  part by part (render_frames on a store without a spatial index);
- ``streamed_store``: placed and written part by part from the store;
- ``render_store`` / ``render_tensors`` (with ``--manifest``): ``--frames``
  frames of ``--camera`` rendered from the store (indexed: what each
  camera sees) or from the whole store as tensors.

    python benchmarks/bench_scene_ply_memory.py --store STORE --boxes boxes.json --frame 64 \\
        [--manifest MANIFEST --frames 60:69 --camera 00]
"""

from __future__ import annotations

import argparse
import json
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
PLY_WAYS = ("imports", "placed_whole", "streamed_tensors", "streamed_store")
RENDER_WAYS = ("render_store", "render_tensors")


def _one(a: argparse.Namespace, out: Path) -> dict:
    from fpgs_flow.dynamic.boxes import BoxTracks, parse_frame_selection
    from fpgs_flow.dynamic.ply_frames import write_scene_ply
    from fpgs_flow.dynamic.render import render_sequence
    from fpgs_flow.dynamic.scene import world_gaussians_at
    from fpgs_flow.gaussians.ply import write_tensors_ply
    from fpgs_flow.gaussians.store import GaussianStore
    from fpgs_flow.gaussians.render import render  # noqa: F401  (torch and the renderer: in every way's floor)
    from fpgs_flow.gaussians.tensors import GaussianTensors

    store, tracks = GaussianStore.open(a.store), BoxTracks.load(a.boxes)
    way, got = a.way, {}
    t = time.perf_counter()
    if way == "placed_whole":
        got["rows"] = write_tensors_ply(world_gaussians_at(GaussianTensors.from_store(store),
                                                           tracks.transforms_at(a.frame)), out / "scene.ply")
    elif way in ("streamed_tensors", "streamed_store"):
        src = store if way == "streamed_store" else GaussianTensors.from_store(store)
        got["rows"] = write_scene_ply(src, tracks, a.frame, out / "scene.ply")
    elif way in RENDER_WAYS:
        from fpgs_flow.data.manifest import load_manifest

        rows = [r for r in load_manifest(a.manifest).frame_rows() if str(r["camera"]) == a.camera]
        frames = parse_frame_selection(a.frames, [int(r["frame_index"]) for r in rows])
        src = store if way == "render_store" else GaussianTensors.from_store(store)
        got["frames"] = len(render_sequence(src, tracks, rows, frames, out, camera=a.camera, sh_degree=0))
    return {"way": way, "n": store.n, "indexed": store.row_bounds is not None, **got,
            "seconds": round(time.perf_counter() - t, 2),
            "peak_rss_mib": round(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024, 1)}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--store", required=True)
    ap.add_argument("--boxes", required=True, help="the reconstruct_4d boxes.json")
    ap.add_argument("--frame", type=float, required=True, help="the frame scene.ply is placed at")
    ap.add_argument("--manifest", help="an ingest manifest: also render --frames")
    ap.add_argument("--frames", default="60:69")
    ap.add_argument("--camera", default="00")
    ap.add_argument("--way", help=argparse.SUPPRESS)  # one way, in this process
    a = ap.parse_args()
    if a.way:
        with tempfile.TemporaryDirectory() as d:
            print(json.dumps(_one(a, Path(d))))
        return
    for way in PLY_WAYS + (RENDER_WAYS if a.manifest else ()):
        run = subprocess.run([sys.executable, __file__, *sys.argv[1:], "--way", way], capture_output=True, text=True,
                             cwd=Path.cwd())
        if run.returncode:
            sys.exit(f"{way}: {run.stderr.strip().splitlines()[-1] if run.stderr.strip() else run.returncode}")
        print(run.stdout.strip().splitlines()[-1], flush=True)


if __name__ == "__main__":
    sys.path.insert(0, str(ROOT))
    main()
