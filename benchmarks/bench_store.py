"""Gaussian store write/read throughput and peak memory at 10M Gaussians
(SH degree 3), streamed in shard-sized blocks, beside a reference: the same
bytes written and read as one raw .npy file per field with numpy (no chunking,
no compression). Prints JSON. Peak RSS is measured in a child process per
phase so the phases do not hide each other.

    .venv/bin/python benchmarks/bench_store.py [--n 10000000] [--workdir /tmp/bench_store]
"""

from __future__ import annotations

import argparse
import json
import multiprocessing as mp
import resource
import shutil
import time
from pathlib import Path

import numpy as np


def _block(start: int, stop: int, k: int) -> dict[str, np.ndarray]:
    rng = np.random.default_rng(start)
    m = stop - start
    return {
        "means": rng.standard_normal((m, 3), dtype=np.float32),
        "log_scales": rng.standard_normal((m, 3), dtype=np.float32),
        "quats": rng.standard_normal((m, 4), dtype=np.float32),
        "opacity_logits": rng.standard_normal(m, dtype=np.float32),
        "sh_dc": rng.standard_normal((m, 3), dtype=np.float32),
        "sh_rest": rng.standard_normal((m, k, 3), dtype=np.float32),
    }


def _write_store(path: str, n: int, q) -> None:
    from fpgs_flow.gaussians.store import GaussianStore

    t0 = time.perf_counter()
    s = GaussianStore.create(path, n, sh_degree=3)
    for a, b in s.shard_ranges():
        s.write_rows(a, _block(a, b, 15))
    q.put({"seconds": time.perf_counter() - t0, "peak_rss_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024})


def _read_store(path: str, n: int, q) -> None:
    from fpgs_flow.gaussians.store import GaussianStore

    t0 = time.perf_counter()
    s = GaussianStore.open(path)
    total, checksum = 0, 0.0
    for a, b, c in s.iter_chunks(["means", "log_scales", "quats", "opacity_logits", "sh_dc", "sh_rest"],
                                 rows=s.shard_rows):
        total += b - a
        checksum += float(c["means"][0, 0])
    ok = total == n and abs(checksum - sum(float(_block(a, b, 15)["means"][0, 0]) for a, b in s.shard_ranges())) < 1e-3
    q.put({"seconds": time.perf_counter() - t0, "rows": total, "verified_first_rows": bool(ok),
           "peak_rss_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024})


def _write_npy(path: str, n: int, q) -> None:
    t0 = time.perf_counter()
    p = Path(path)
    p.mkdir(parents=True, exist_ok=True)
    step = 1 << 20
    first = _block(0, 1, 15)
    arrays = {k: np.lib.format.open_memmap(p / f"{k}.npy", mode="w+", dtype=v.dtype, shape=(n, *v.shape[1:]))
              for k, v in first.items()}
    for a in range(0, n, step):
        b = min(a + step, n)
        for k, v in _block(a, b, 15).items():
            arrays[k][a:b] = v
    for v in arrays.values():
        v.flush()
    del arrays
    q.put({"seconds": time.perf_counter() - t0, "peak_rss_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024})


def _read_npy(path: str, n: int, q) -> None:
    t0 = time.perf_counter()
    total = 0.0
    for f in sorted(Path(path).glob("*.npy")):
        a = np.load(f, mmap_mode="r")
        for s in range(0, n, 1 << 20):
            total += float(np.asarray(a[s:s + (1 << 20)], dtype=np.float32).sum())  # touches every byte
    q.put({"seconds": time.perf_counter() - t0, "peak_rss_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024})


def _run(fn, *args) -> dict:
    ctx = mp.get_context("spawn")
    q = ctx.Queue()
    p = ctx.Process(target=fn, args=(*args, q))
    p.start()
    out = q.get()
    p.join()
    return out


def _dir_mb(p: Path) -> float:
    return sum(f.stat().st_size for f in p.rglob("*") if f.is_file()) / 2**20


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--n", type=int, default=10_000_000)
    ap.add_argument("--workdir", default="/tmp/bench_store")
    ap.add_argument("--keep", action="store_true")
    a = ap.parse_args()
    work = Path(a.workdir)
    shutil.rmtree(work, ignore_errors=True)
    work.mkdir(parents=True)
    raw_mb = a.n * (3 + 3 + 4 + 1 + 3 + 45) * 4 / 2**20
    w = _run(_write_store, str(work / "store"), a.n)
    r = _run(_read_store, str(work / "store"), a.n)
    rw = _run(_write_npy, str(work / "npy"), a.n)
    rr = _run(_read_npy, str(work / "npy"), a.n)
    out = {
        "benchmark": "store", "n_gaussians": a.n, "raw_mb": round(raw_mb, 1),
        "store": {"write_s": round(w["seconds"], 2), "read_s": round(r["seconds"], 2),
                  "write_mb_s": round(raw_mb / w["seconds"], 1), "read_mb_s": round(raw_mb / r["seconds"], 1),
                  "write_gaussians_per_s": round(a.n / w["seconds"]), "read_gaussians_per_s": round(a.n / r["seconds"]),
                  "peak_rss_write_mb": round(w["peak_rss_mb"], 1), "peak_rss_read_mb": round(r["peak_rss_mb"], 1),
                  "rows_read": r["rows"], "verified": r["verified_first_rows"], "disk_mb": round(_dir_mb(work / "store"), 1)},
        "reference_npy_memmap": {"write_s": round(rw["seconds"], 2), "read_s": round(rr["seconds"], 2),
                                 "peak_rss_write_mb": round(rw["peak_rss_mb"], 1),
                                 "peak_rss_read_mb": round(rr["peak_rss_mb"], 1)},
    }
    out["store"]["peak_rss_under_2gb"] = max(w["peak_rss_mb"], r["peak_rss_mb"]) < 2048
    print(json.dumps(out))
    if not a.keep:
        shutil.rmtree(work, ignore_errors=True)


if __name__ == "__main__":
    main()
