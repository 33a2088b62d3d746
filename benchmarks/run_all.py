"""Run the measured figures of every area and write them to one JSON file.

Each benchmark is its own script printing JSON (with a reference measured in
the same run where a ratio is reported); this runner calls them one after
another, so that nothing else competes for the cores, and collects what they
print:

    python benchmarks/run_all.py --out docs/benchmarks.json            # everything
    python benchmarks/run_all.py --only render,store --out /tmp/b.json # a subset
    python benchmarks/run_all.py --list

A benchmark that fails or times out is recorded with its error; the others
still run. Weights are found through FPGS_FLOW_WEIGHTS as everywhere else.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import subprocess
import sys
import time
from pathlib import Path

HERE = Path(__file__).resolve().parent
WORK = Path(os.environ.get("FPGS_BENCH_WORKDIR", "/tmp/fpgs_bench"))

#: the documented blocks run: 2x2 blocks of 300 iterations with a compressed schedule
BLOCKS_ARGS = ["--size", "small", "--iterations", "300", "--params",
               '{"sh_increase_every": 100, "densify_from": 100, "densify_every": 100, '
               '"densify_until": 250, "opacity_reset_every": 0, "sky_points": 2000}']

#: name -> (script, arguments, timeout in seconds, what it measures)
BENCHMARKS: dict[str, tuple[str, list[str], int, str]] = {
    "ingest": ("bench_ingest.py", ["--data", str(WORK / "data"), "--size", "small"], 1800,
               "issue 3: ingest of the small city and drive"),
    "render": ("bench_render.py", [], 1200, "issue 4: render and training iterations/s vs the dense reference"),
    "store": ("bench_store.py", ["--n", "10000000", "--workdir", str(WORK / "store")], 1800,
              "issue 4: 10M-Gaussian store write/read, peak RSS"),
    "recon": ("bench_recon.py", ["--out", str(WORK / "recon")], 1500,
              "issue 4: held-out PSNR on the small city within the time budget"),
    "blocks": ("bench_blocks.py", BLOCKS_ARGS + ["--out", str(WORK / "blocks"),
                                                 "--figure", str(WORK / "blocks" / "blocks_seams.png")], 5400,
               "issue 5: 2x2 blocks vs one scene, --workers 2 vs 1, boundary views"),
    "blocks_one_thread": ("bench_blocks.py", BLOCKS_ARGS + ["--threads-per-task", "1",
                                                            "--out", str(WORK / "blocks_one_thread")], 5400,
                          "issue 5: the same with one thread per task in both runs (block parallelism alone)"),
    "lifting": ("bench_lifting.py", ["--workdir", str(WORK / "lifting"), "--scenes", "surfels,recon", "--stop-at-match",
                                     "--eval-every", "10", "--distill",
                                     "official:0.0025:randn:200,adam:0.05:zeros:600:lr_final=0.005,"
                                     "sparse:0.05:zeros:600:optimizer=sparse_adam/lr_final=0.005"], 4800,
                "issue 6: average vs distill lifting on surfels and a trained scene, accuracy and time"),
    "4d": ("bench_4d.py", ["--work", str(WORK / "4d"), "--iterations", "1000"], 3600,
           "issue 8: 4D reconstruction PSNR (all / moving boxes vs static-only), temporal consistency, batch caching"),
    "semantic_ablation": ("bench_semantic_ablation.py", [], 900,
                          "issue 7: semantic vs semantic off on the palette ground truth (after `fpgs-flow run pipeline.yaml`)"),
    "stylize": ("bench_stylize.py", ["--n", "10000000", "--workdir", str(WORK / "stylize")], 3600,
                "issue 7: 10M Gaussians, 3 references, per-extra-style wall, peak RSS, FLOP share"),
}


def last_json(text: str) -> object | None:
    """The last top-level JSON value printed (benchmarks may log before it)."""
    dec = json.JSONDecoder()
    best = None
    i = 0
    while i < len(text):
        j = text.find("{", i)
        if j < 0:
            break
        try:
            obj, end = dec.raw_decode(text, j)
        except ValueError:
            i = j + 1
            continue
        best, i = obj, end
    return best


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--out", type=Path, default=HERE.parent / "docs" / "benchmarks.json")
    ap.add_argument("--only", default="", help="comma-separated names")
    ap.add_argument("--list", action="store_true")
    args = ap.parse_args()
    if args.list:
        for name, (_, _, timeout, what) in BENCHMARKS.items():
            print(f"{name:10s} (<= {timeout} s)  {what}")
        return
    names = [n for n in args.only.split(",") if n] or list(BENCHMARKS)
    unknown = set(names) - set(BENCHMARKS)
    if unknown:
        sys.exit(f"unknown benchmark(s): {', '.join(sorted(unknown))}; see --list")
    results: dict = json.loads(args.out.read_text()) if args.out.exists() else {}
    results.setdefault("runs", {})
    results["machine"] = {"cpus": os.cpu_count(), "platform": platform.platform(), "python": platform.python_version()}
    for name in names:
        script, extra, timeout, what = BENCHMARKS[name]
        cmd = [sys.executable, str(HERE / script), *extra]
        print(f"[{name}] {' '.join(cmd)}", file=sys.stderr, flush=True)
        t0 = time.time()
        try:
            proc = subprocess.run(cmd, capture_output=True, text=True, timeout=timeout)
            data = last_json(proc.stdout)
            entry = {"ok": proc.returncode == 0 and data is not None, "result": data}
            if proc.returncode != 0:
                entry["error"] = (proc.stderr.strip().splitlines() or ["exit code %d" % proc.returncode])[-1]
        except subprocess.TimeoutExpired:
            entry = {"ok": False, "error": f"timed out after {timeout} s"}
        entry.update(command=" ".join(["python", f"benchmarks/{script}", *extra]), what=what,
                     seconds=round(time.time() - t0, 1), date=time.strftime("%Y-%m-%d %H:%M:%S"))
        results["runs"][name] = entry
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(json.dumps(results, indent=1))
        print(f"[{name}] {'ok' if entry['ok'] else 'FAILED: ' + entry.get('error', '')} ({entry['seconds']} s)",
              file=sys.stderr, flush=True)


if __name__ == "__main__":
    main()
