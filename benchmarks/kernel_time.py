"""Where a run's CPU time went: user and system seconds and page faults per
stage, summed over the tasks of a workspace's latest run (each task records
its own in ``usage``: fpgs_flow/engine/task.py), and the whole process tree
from ``/usr/bin/time -v``'s report when one is given (issue 35).

    /usr/bin/time -v -o time.txt fpgs-flow run pipeline.yaml
    python benchmarks/kernel_time.py --workspace workspace/run --time time.txt

Prints JSON; the system share is system / (user + system).
"""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import Any

FIELDS = ("user_s", "system_s", "minor_faults", "major_faults")
#: ``/usr/bin/time -v`` lines -> our names
TIME_V = {"User time (seconds)": "user_s", "System time (seconds)": "system_s",
          "Minor (reclaiming a frame) page faults": "minor_faults", "Major (requiring I/O) page faults": "major_faults",
          "Maximum resident set size (kbytes)": "max_rss_kb", "Elapsed (wall clock) time (h:mm:ss or m:ss)": "wall"}


def per_stage(record: dict[str, Any]) -> dict[str, dict[str, float]]:
    """The executed tasks' usage summed per stage, the stages in run order."""
    out: dict[str, dict[str, float]] = {}
    for task in record.get("tasks", {}).values():
        usage = task.get("usage")
        if task.get("status") != "executed" or not isinstance(usage, dict):
            continue
        s = out.setdefault(task["stage"], {"tasks": 0, "seconds": 0.0, **{f: 0 for f in FIELDS}})
        s["tasks"] += 1
        s["seconds"] = round(s["seconds"] + (task.get("seconds") or 0.0), 2)
        for f in FIELDS:
            s[f] = round(s[f] + usage.get(f, 0), 2)
    for s in out.values():
        s["system_share"] = round(s["system_s"] / max(1e-9, s["user_s"] + s["system_s"]), 3)
    return out


def read_time_v(path: Path) -> dict[str, Any]:
    """The numbers of a ``/usr/bin/time -v`` report."""
    out: dict[str, Any] = {}
    for line in path.read_text().splitlines():
        name, _, value = line.strip().rpartition(": ")
        if name in TIME_V:
            out[TIME_V[name]] = value if TIME_V[name] == "wall" else float(value)
    missing = [k for k in ("user_s", "system_s", "minor_faults") if k not in out]
    if missing:
        raise ValueError(f"{path}: not a /usr/bin/time -v report (no {', '.join(missing)})")
    out["system_share"] = round(out["system_s"] / max(1e-9, out["user_s"] + out["system_s"]), 3)
    return out


def latest_record(workspace: Path) -> dict[str, Any]:
    runs = workspace / "runs"
    try:
        run_id = (runs / "latest").read_text().strip()
        return json.loads((runs / f"{run_id}.json").read_text())
    except (OSError, ValueError) as exc:
        raise ValueError(f"{runs}: no readable latest run record ({exc})") from None


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--workspace", type=Path, required=True, help="the pipeline's workspace folder")
    ap.add_argument("--time", type=Path, help="the -o file of /usr/bin/time -v around the run")
    args = ap.parse_args(argv)
    try:
        record = latest_record(args.workspace)
        out: dict[str, Any] = {"run_id": record.get("run_id"), "stages": per_stage(record)}
        tasks = out["stages"].values()
        out["tasks_total"] = {f: round(sum(s[f] for s in tasks), 2) for f in FIELDS}
        if args.time is not None:
            out["time_v"] = read_time_v(args.time)
    except ValueError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    print(json.dumps(out, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
