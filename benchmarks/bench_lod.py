"""The streamed LOD export (issue 38) of a random city-like slab of
Gaussians: time, peak memory and size of ``export_lod`` (lod-meta.json and
compressed .ply files), against the scene's .ply size. Prints JSON.

    python benchmarks/bench_lod.py --gaussians 1000000 --data DIR

(run it twice: the second run reuses the store in DIR, so that its peak
memory is the export's alone.)
The slab is ``--gaussians`` uniform over ``--extent`` metres square (x and
z) and 20 m high (y), SH degree 3 with random coefficients, log scales
uniform in -4..-1 (2 cm to 37 cm). With ``--splat-transform CLI`` (the
``bin/cli.mjs`` of an npm-installed @playcanvas/splat-transform) the
largest level-0 file is also read back by splat-transform (to .ply) and
timed.
"""

from __future__ import annotations

import argparse
import json
import resource
import shutil
import subprocess
import tempfile
import time
from pathlib import Path

import numpy as np


def _slab_store(n: int, extent: float, path: Path, seed: int = 0):  # type: ignore[no-untyped-def]
    import torch

    from fpgs_flow.gaussians.tensors import GaussianTensors

    rng = np.random.default_rng(seed)
    means = rng.uniform(-0.5, 0.5, (n, 3)).astype(np.float32) * np.array([extent, 20.0, extent], np.float32)
    sh = (rng.normal(size=(n, 16, 3)) * 0.3).astype(np.float32)
    sh[:, 0] *= 3.0
    g = GaussianTensors(means=torch.from_numpy(means), quats=torch.from_numpy(rng.normal(size=(n, 4)).astype(np.float32)),
                        log_scales=torch.from_numpy(rng.uniform(-4, -1, (n, 3)).astype(np.float32)),
                        opacity_logits=torch.from_numpy((rng.normal(size=n) * 2).astype(np.float32)),
                        sh=torch.from_numpy(sh))
    return g.to_store(path)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--gaussians", type=int, default=1_000_000)
    ap.add_argument("--extent", type=float, default=400.0, help="side of the slab, metres")
    ap.add_argument("--levels", type=int, default=4)
    ap.add_argument("--data", type=Path, default=None, help="working folder (default: a temporary one)")
    ap.add_argument("--splat-transform", type=Path, default=None)
    a = ap.parse_args()
    from fpgs_flow.gaussians.lod import export_lod
    from fpgs_flow.gaussians.store import GaussianStore, is_gaussian_store

    data = a.data or Path(tempfile.mkdtemp(prefix="bench_lod_"))
    data.mkdir(parents=True, exist_ok=True)
    store_path = data / f"slab_{a.gaussians}_{a.extent:g}.zarr"
    t0 = time.perf_counter()
    if is_gaussian_store(store_path):  # a second run measures the export alone (peak memory included)
        store = GaussianStore.open(store_path)
    else:
        store = _slab_store(a.gaussians, a.extent, store_path)
    facts: dict = {"gaussians": store.n, "sh_degree": store.sh_degree, "extent_m": a.extent,
                   "store_seconds": round(time.perf_counter() - t0, 2)}
    out = data / "lod"
    shutil.rmtree(out, ignore_errors=True)
    t0, c0 = time.perf_counter(), time.process_time()
    result = export_lod(store, out, levels=a.levels)
    facts.update(export_seconds=round(time.perf_counter() - t0, 2), export_cpu_seconds=round(time.process_time() - c0, 2),
                 peak_rss_mb=round(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024),
                 counts=result.counts, files=len(result.files), leaves=result.leaves,
                 lod_mb=round(result.bytes / 1e6, 2),
                 level_mb=[round(sum((out / f).stat().st_size for f in result.files if f.startswith(f"{lv}_")) / 1e6, 2)
                           for lv in range(a.levels)],
                 ply_mb=round(store.n * 62 * 4 / 1e6, 2))  # export --ply: 62 float32 a Gaussian at SH degree 3
    if a.splat_transform is not None:
        biggest = max((f for f in result.files if f.startswith("0_")), key=lambda f: (out / f).stat().st_size)
        t0 = time.perf_counter()
        subprocess.run(["node", str(a.splat_transform), "-w", str(out / biggest), str(data / "back.ply")], check=True,
                       stdout=subprocess.DEVNULL)
        facts["splat_transform_read"] = {"file": biggest, "gaussians": _vertices(out / biggest),
                                         "seconds": round(time.perf_counter() - t0, 2)}
    print(json.dumps(facts, indent=1))


def _vertices(path: Path) -> int:
    with open(path, "rb") as f:
        head = f.read(4096).split(b"end_header")[0].decode()
    return next(int(ln.split()[2]) for ln in head.splitlines() if ln.startswith("element vertex"))


if __name__ == "__main__":
    main()
