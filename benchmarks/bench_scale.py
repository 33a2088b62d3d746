"""City scale cost curves (issue 19): every stage of pipeline_city_large.yaml
after reconstruction, on a synthetic town with a surfel scene of each
Gaussian count, each stage run in a fresh process.

For each count N: a surfel stand-in scene of N Gaussians is written (timed on
its own: it replaces a GPU training run), then the pipeline's stages are run
one prefix at a time (stages[:k+1]; the earlier ones are cached), each prefix
as ``python -m fpgs_flow.cli run`` in a fresh subprocess, so its wall time and
peak RSS (``os.wait4`` ru_maxrss, which covers the reaped descendants too;
plus the peak RSS of the main process and of each dask worker, sampled with
psutil) belong to that stage. The run record (``runs/*.json``) gives the
seconds of each task, the render records the bytes read and drawn per view.
Then a log-log fit of each stage's task seconds against N gives its growth
exponent. One JSON file (printed too) and a PNG of time against N per stage.

    python benchmarks/bench_scale.py --gaussians 1e5,3e5,1e6 --size medium --views 152 \\
        --data /tmp/bench_scale --out bench_scale.json --plot bench_scale.png

``--whole`` runs the whole file once per count instead (as users do; the
stages' seconds from the run record, the peak RSS of the main process and of
each dask worker), e.g. the large town at 3M with two workers:

    python benchmarks/bench_scale.py --whole --size large --gaussians 3e6 --workers 2 \\
        --data workspace/datasets --out bench_city_3m.json

``--only S1,S2`` times just those stages, each re-executed alone (``fpgs-flow
run --force``) in a run of its prefix whose earlier stages come from the
cache (of a ``--whole`` run before, with the same ``--data``): the growth of
a stage without the tasks a whole run schedules beside it, e.g.

    python benchmarks/bench_scale.py --size large --gaussians 1e6,3e6,1e7 --workers 2 --threads 1 \
        --only stylize,render_original_chunks --data workspace/datasets --out bench_city_isolated.json

``--views`` keeps evenly spaced runs of 8 consecutive views (so that every
kept test view is still one, with its style ground truth), by writing a COLMAP
model without the other frames beside links to the town's files; several
counts (``--views 150,300,all``) give a series in views at each N, and the
fitted exponent of each stage's time in the view count. ``--scene PLY``
runs a given scene (say the manifest's fitted one) instead of placed
surfels of each count, e.g. the view series at 3M:

    python benchmarks/bench_scale.py --whole --size large --views 150,300 --workers 2 \
        --scene workspace/datasets/city_large_surfels.ply --data workspace/datasets --out bench_city_views.json
"""

from __future__ import annotations

import argparse
import json
import math
import os
import subprocess
import sys
import threading
import time
from pathlib import Path
from typing import Any

import yaml

REPO = Path(__file__).resolve().parents[1]
TEST_EVERY = 8  # the synthetic city's test split (fpgs_flow.samples.city)


def counts(text: str) -> list[int]:
    return [int(float(x)) for x in text.split(",") if x.strip()]


def view_counts(text: str | None) -> list[int | None]:
    """``--views``: comma-separated counts, ``all`` (or nothing) for every view."""
    if not text:
        return [None]
    out: list[int | None] = []
    for x in (x.strip() for x in text.split(",")):
        if x == "all":
            out.append(None)
        elif x.isdigit() and int(x) > 0:
            out.append(int(x))
        elif x:
            raise ValueError(f"--views: {x!r} is not a positive view count or 'all'")
    return out or [None]


def ply_count(ply: Path) -> int:
    """The vertex count of a .ply's header."""
    with open(ply, "rb") as f:
        for _ in range(64):
            line = f.readline()
            if line.startswith(b"element vertex "):
                return int(line.split()[2])
            if not line or line.strip() == b"end_header":
                break
    raise ValueError(f"{ply}: no 'element vertex' line in its header")


def timed(cmd: list[str], env: dict[str, str], log: Path, sample: bool = True) -> dict[str, Any]:
    """Run ``cmd``; wall seconds, exit code, ru_maxrss of it and its reaped
    descendants (MB), and psutil-sampled peak RSS of the main process and of
    each descendant (dask nanny / worker processes)."""
    import psutil

    t0 = time.perf_counter()
    # through a small shell that forks the command (it does not exec it: a
    # command follows): a child forked straight from this process would start
    # its ru_maxrss at this process's RSS, which exec keeps
    with open(log, "ab") as out:
        proc = subprocess.Popen(["/bin/sh", "-c", '"$@"; exit $?', "sh", *cmd], stdout=out, stderr=subprocess.STDOUT,
                                env=env, cwd=str(log.parent))
    peaks: dict[int, tuple[str, float]] = {}
    main_pid: list[int] = []
    stop = threading.Event()

    def watch() -> None:
        try:
            shell = psutil.Process(proc.pid)
        except psutil.Error:
            return
        while not stop.is_set():
            try:
                procs = shell.children(recursive=True)
            except psutil.Error:
                break
            for p in procs:
                try:
                    rss = p.memory_info().rss / 2**20
                    if not main_pid and p.ppid() == proc.pid:
                        main_pid.append(p.pid)
                    name = " ".join(p.cmdline()[-2:])[-60:]
                except psutil.Error:
                    continue
                if rss > peaks.get(p.pid, ("", 0.0))[1]:
                    peaks[p.pid] = (name, rss)
            stop.wait(0.25)

    thread = threading.Thread(target=watch, daemon=True)
    if sample:
        thread.start()
    _, status, usage = os.wait4(proc.pid, 0)
    proc.returncode = os.waitstatus_to_exitcode(status)
    stop.set()
    if sample:
        thread.join()
    main = main_pid[0] if main_pid else -1
    children = [v for k, v in peaks.items() if k != main]
    return {"wall_s": round(time.perf_counter() - t0, 2), "rc": proc.returncode,
            "ru_maxrss_mb": round(usage.ru_maxrss / 1024, 1),  # KiB on Linux
            "main_peak_rss_mb": round(peaks.get(main, ("", 0.0))[1], 1),
            "child_peak_rss_mb": round(max((v[1] for v in children), default=0.0), 1),
            "children_sampled": len(children)}


def ensure_town(data: Path, size: str, seed: int, env: dict[str, str]) -> tuple[Path, dict[str, Any] | None]:
    """The synthetic town (generated and timed when absent)."""
    town = data / f"city_{size}"
    if (town / "scene.json").is_file():
        return town, None
    data.mkdir(parents=True, exist_ok=True)
    cmd = [sys.executable, "-m", "fpgs_flow.cli", "synth", "city", "--size", size, "--seed", str(seed), "--out", str(town)]
    return town, {"command": " ".join(cmd[2:]), **timed(cmd, env, data / f"gen_{size}.log")}


def view_subset(town: Path, views: int | None, out: Path) -> tuple[Path, int]:
    """``town`` itself, or a folder of links to its files with a COLMAP model
    of evenly spaced runs of 8 consecutive views (about ``views`` in all)."""
    import numpy as np
    import pycolmap

    rec = pycolmap.Reconstruction(str(town / "sparse" / "0"))
    names = sorted(im.name for im in rec.images.values())
    if views is None or views >= len(names):
        return town, len(names)
    groups = len(names) // TEST_EVERY
    take = max(1, round(views / TEST_EVERY))
    keep_groups = np.unique(np.linspace(0, groups - 1, take).round().astype(int))
    keep = {names[g * TEST_EVERY + j] for g in keep_groups for j in range(TEST_EVERY) if g * TEST_EVERY + j < len(names)}
    root = out / f"{town.name}_{len(keep)}views"
    if not (root / "sparse" / "0").is_dir():
        root.mkdir(parents=True, exist_ok=True)
        for entry in town.iterdir():
            if entry.name != "sparse" and not (root / entry.name).exists():
                (root / entry.name).symlink_to(entry.resolve())
        by_id = {i: im.name for i, im in rec.images.items()}
        for fid, frame in list(rec.frames.items()):
            if not any(by_id.get(d.id) in keep for d in frame.data_ids):
                rec.deregister_frame(fid)
        tmp = root / "sparse" / ".0.partial"
        tmp.mkdir(parents=True, exist_ok=True)
        rec.write(str(tmp))
        tmp.rename(root / "sparse" / "0")
    return root, len(keep)


def project(folder: Path, root: Path, ply: Path, workers: int, threads: int | str) -> tuple[dict, Path]:
    """The pipeline file with its dataset pointed at ``root`` and ``ply``."""
    pipe = yaml.safe_load((REPO / "pipeline_city_large.yaml").read_text())
    data = yaml.safe_load((REPO / pipe["dataset"]).read_text())
    data.update(name=f"bench_{root.name}", root=os.path.relpath(root, folder))
    data.pop("synthetic", None)  # the town and the scene are given
    data["scene"]["ply"] = os.path.relpath(ply, folder)
    folder.mkdir(parents=True, exist_ok=True)
    (folder / "city.yaml").write_text(yaml.safe_dump(data, sort_keys=False))
    pipe.update(workspace="ws", dataset="city.yaml")
    pipe["scheduler"].update(workers=workers, threads_per_task=threads)
    return pipe, folder / "pipeline.yaml"


def write_prefix(pipe: dict, path: Path, k: int) -> None:
    """stages[:k+1] (the file lists them in dependency order), publishing what they make."""
    prefix = dict(pipe, stages=pipe["stages"][: k + 1])
    names = {s["name"] for s in prefix["stages"]}
    prefix["publish"] = {d: s for d, s in (pipe.get("publish") or {}).items() if s.split(".", 1)[0] in names}
    path.write_text(yaml.safe_dump(prefix, sort_keys=False))


def latest_run(ws: Path) -> dict[str, Any]:
    from fpgs_flow.engine.runrecord import latest_record

    return latest_record(ws) or {"tasks": {}}


def artifact_metas(ws: Path, stage: str, tasks: dict[str, dict]) -> list[dict[str, Any]]:
    """The _meta.json of the artifacts these run-record tasks used (by key)."""
    out = []
    for v in tasks.values():
        for meta in (ws / "artifacts" / stage).glob(f"*/{v.get('key')}/_meta.json"):
            out.append(json.loads(meta.read_text()))
    return out


def stage_facts(ws: Path, stage: str) -> dict[str, Any]:
    """Seconds of the stage's tasks in the latest run (a cached task: those of
    the run that built it), and what render recorded."""
    tasks = {t: v for t, v in latest_run(ws)["tasks"].items() if t.split("[", 1)[0] == stage}
    out: dict[str, Any] = {"tasks": len(tasks), "executed": sum(v["status"] == "executed" for v in tasks.values()),
                           "task_seconds": round(sum(float(v.get("seconds") or 0) for v in tasks.values()), 2),
                           "max_task_seconds": round(max((float(v.get("seconds") or 0) for v in tasks.values()), default=0), 2)}
    bad = {t: v.get("error") for t, v in tasks.items() if v["status"] not in ("executed", "cached")}
    if bad:
        out["failed"] = bad
    reads = []
    for meta in artifact_metas(ws, stage, tasks):
        rec = meta.get("record") or {}
        if "bytes_read_per_view" in rec:
            reads.append((rec["bytes_read_per_view"], rec["bytes_drawn_per_view"], rec.get("seconds_per_view")))
    if reads:
        out["bytes_read_per_view"] = int(sum(r[0] for r in reads) / len(reads))
        out["bytes_drawn_per_view"] = int(sum(r[1] for r in reads) / len(reads))
        out["read_over_drawn"] = round(out["bytes_read_per_view"] / max(1, out["bytes_drawn_per_view"]), 3)
        out["seconds_per_view"] = round(sum(r[2] or 0 for r in reads) / len(reads), 4)
    return out


def artifact_dirs(ws: Path, stage: str) -> dict[str, Path]:
    """task id -> artifact folder of the stage's tasks in the latest run."""
    tasks = {t: v for t, v in latest_run(ws)["tasks"].items() if t.split("[", 1)[0] == stage}
    out = {}
    for t, v in tasks.items():
        for meta in (ws / "artifacts" / stage).glob(f"*/{v.get('key')}/_meta.json"):
            out[t] = meta.parent
    return out


def quality(ws: Path, town: Path, report: Path) -> dict[str, Any]:
    """What the run's results say of the scene: held-out PSNR of its test
    renders against the town's images, semantic accuracy of the lifted
    latents (evaluate), and whether the report's every image loads in
    headless Chromium (its own ``data-images-ok`` check)."""
    import re
    import shutil

    import numpy as np

    from fpgs_flow.evaluation.metrics import psnr
    from fpgs_flow.evaluation.views import ViewSet, read_rgb_float

    out: dict[str, Any] = {}
    renders = artifact_dirs(ws, "render_original")
    if renders:
        views = ViewSet.open(next(iter(renders.values())))
        tests = views.of_kind("test")
        scores = [psnr(views.image(r), read_rgb_float(town / r["image_path"])) for r in tests]
        out["heldout_psnr_db"] = round(float(np.mean(scores)), 3) if scores else None
        out["heldout_psnr_min_db"] = round(float(np.min(scores)), 3) if scores else None
        out["heldout_views"] = len(scores)
    for meta_dir in [*artifact_dirs(ws, "evaluate_semantics").values(), *artifact_dirs(ws, "evaluate").values()]:
        sem = json.loads((meta_dir / "metrics.json").read_text()).get("semantic_accuracy") or {}
        if "pixel_accuracy" in sem:
            out["semantic_pixel_accuracy"] = round(sem["pixel_accuracy"], 4)
            out["semantic_miou"] = round(sem.get("miou", float("nan")), 4)
            break
    chromium = next((shutil.which(n) for n in ("chromium", "chromium-browser", "google-chrome") if shutil.which(n)), None)
    index = report / "index.html"
    if chromium and index.is_file():
        cmd = [chromium, "--headless", "--no-sandbox", "--disable-gpu", "--disable-dev-shm-usage",
               "--allow-file-access-from-files", "--virtual-time-budget=20000", "--dump-dom", index.resolve().as_uri()]
        dom = subprocess.run(cmd, capture_output=True, text=True, timeout=300).stdout
        m = re.search(r'<body[^>]*data-images-ok="(\d+)"[^>]*data-images-failed="([^"]*)"', dom)
        out["report_images_ok"] = int(m.group(1)) if m else None
        out["report_images_failed"] = m.group(2) if m else "the page's image check did not run"
    return out


def fit_exponent(ns: list[int], ts: list[float]) -> float | None:
    """Slope of log t against log N (least squares); None with < 2 usable points."""
    pts = [(math.log(n), math.log(t)) for n, t in zip(ns, ts) if t and t > 0]
    if len(pts) < 2:
        return None
    mx = sum(p[0] for p in pts) / len(pts)
    my = sum(p[1] for p in pts) / len(pts)
    sxx = sum((p[0] - mx) ** 2 for p in pts)
    return round(sum((p[0] - mx) * (p[1] - my) for p in pts) / sxx, 3) if sxx > 0 else None


def plot(result: dict[str, Any], path: Path) -> str:
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        return "matplotlib is not installed: no plot"
    runs = [r for r in result["runs"] if "failed_at" not in r]
    in_views = "growth_in_views" in result
    ns = [r["views"] if in_views else r.get("gaussians_exact", r["gaussians"]) for r in runs]
    fig, ax = plt.subplots(figsize=(7, 5))
    for i, (stage, fit) in enumerate(result["growth_in_views" if in_views else "growth"].items()):
        ts = [r["stages"][stage]["task_seconds"] for r in runs]
        if any(t > 0 for t in ts):  # a line style per 10 stages: the colour cycle repeats
            ax.plot(ns, ts, marker="o", linestyle=("-", "--", ":")[i // 10 % 3], label=f"{stage} (k={fit})")
    ax.set_xscale("log")
    ax.set_yscale("log")
    ax.set_xlabel("views" if in_views else "Gaussians (surfel scene)")
    ax.set_ylabel("task seconds (sum over partitions)")
    fixed = f"{runs[0]['gaussians']:,} Gaussians" if in_views else f"{result['views']} views"
    ax.set_title(f"pipeline_city_large stages, {fixed} ({result['size']} town)")
    ax.legend(fontsize=7, ncol=2)
    ax.grid(True, which="both", alpha=0.3)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    return str(path)


def main(argv: list[str] | None = None) -> dict[str, Any]:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--gaussians", default=None, help="comma-separated surfel counts (default 1e5,3e5,1e6)")
    ap.add_argument("--views", default=None,
                    help="about this many views (runs of 8), or several (150,300,all): a series in views; default: all")
    ap.add_argument("--scene", type=Path, default=None,
                    help="this scene (.ply) for every run instead of placed surfels of each --gaussians count")
    ap.add_argument("--size", default="medium", choices=["tiny", "small", "medium", "large"])
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--data", type=Path, default=REPO / "workspace" / "bench_scale", help="towns, scenes, projects")
    ap.add_argument("--workers", type=int, default=0, help="dask workers (0: in the stage's process)")
    ap.add_argument("--threads", type=lambda v: v if v == "share" else int(v), default=1,
                    help="threads per task, or 'share' (a task takes the cores / the busy workers)")
    ap.add_argument("--whole", action="store_true",
                    help="one `fpgs-flow run` of the whole file per count (wall and peak RSS of the main process and "
                         "of every dask worker; stage seconds from the run record) instead of one process per stage")
    ap.add_argument("--only", default=None,
                    help="comma-separated stages: time just these, each re-executed alone (earlier stages cached)")
    ap.add_argument("--out", type=Path, default=Path("bench_scale.json"))
    ap.add_argument("--plot", type=Path, default=Path("bench_scale.png"))
    a = ap.parse_args(argv)
    if a.only and a.whole:
        ap.error("--only times single stages: not with --whole")
    env = dict(os.environ)
    env.setdefault("FPGS_FLOW_WEIGHTS", str(REPO.parent / "shared" / "weights"))
    data = a.data.resolve()
    if a.scene and a.gaussians:
        ap.error("--scene runs that scene: not with --gaussians")
    try:
        view_list = view_counts(a.views)
        given = ply_count(a.scene) if a.scene else None
    except (OSError, ValueError) as e:
        ap.error(str(e))
    n_list = [given] if given else counts(a.gaussians or "1e5,3e5,1e6")
    if len(view_list) > 1 and len(n_list) > 1:
        ap.error("a series in views takes one scene: one --gaussians count, or --scene")
    town, generation = ensure_town(data, a.size, a.seed, env)
    subsets = [view_subset(town, v, data) for v in view_list]
    pipe_names = [s["name"] for s in yaml.safe_load((REPO / "pipeline_city_large.yaml").read_text())["stages"]]
    only = [x.strip() for x in a.only.split(",") if x.strip()] if a.only else None
    unknown = sorted(set(only or []) - set(pipe_names))
    if unknown:
        ap.error(f"--only: no such stage in pipeline_city_large.yaml: {', '.join(unknown)}")
    timed_names = only or pipe_names
    series = [n for _, n in subsets]
    result: dict[str, Any] = {"size": a.size, "views": series[0] if len(series) == 1 else series, "town": str(town),
                              "dataset_roots": [str(r) for r, _ in subsets], "only": only,
                              "town_generation": generation, "workers": a.workers, "threads_per_task": a.threads,
                              "cpus": os.cpu_count(), "load_average_start": os.getloadavg(), "runs": []}
    runs = [(root, n_views, n) for root, n_views in subsets for n in n_list]
    for root, n_views, n in runs:
        ply = a.scene.resolve() if a.scene else data / f"surfels_{town.name}_{n}.ply"
        scene: dict[str, Any] = {"ply": str(ply)}
        if not ply.is_file():
            cmd = [sys.executable, "-m", "fpgs_flow.cli", "synth", "surfels", "--dataset", str(town),
                   "--gaussians", str(n), "--out", str(ply)]
            scene.update(command=" ".join(cmd[2:]), **timed(cmd, env, data / f"surfels_{n}.log"))
        # one workspace for every count: what does not depend on the scene
        # (ingest, features, autoencoder, dictionary) is built once, then cached
        folder = data / (f"project_{root.name}_{ply.stem}" if a.scene else f"project_{root.name}")
        pipe, path = project(folder, root, ply, a.workers, a.threads)
        run: dict[str, Any] = {"gaussians": n, "views": n_views, "scene": scene, "stages": {}}
        if a.whole:  # the file as users run it: one process, its workers, every stage
            path.write_text(yaml.safe_dump(pipe, sort_keys=False))
            cmd = [sys.executable, "-m", "fpgs_flow.cli", "run", str(path), "--no-progress"]
            run["whole_run"] = {"command": f"fpgs-flow run {path} --no-progress", **timed(cmd, env, folder / "runs.log")}
            run["stages"] = {stage: stage_facts(folder / "ws", stage) for stage in pipe_names}
            if run["whole_run"]["rc"] == 0:
                run["quality"] = quality(folder / "ws", root, folder / "report_city_large")
            print(f"N={n:>9} views={n_views} whole run: wall {run['whole_run']['wall_s']:.1f} s, main rss "
                  f"{run['whole_run']['main_peak_rss_mb']:.0f} MB, worker rss {run['whole_run']['child_peak_rss_mb']:.0f} MB",
                  flush=True)
            if run["whole_run"]["rc"] != 0:
                run["failed_at"] = next((st for st, f in run["stages"].items() if "failed" in f), "?")
        for stage in [] if a.whole else timed_names:
            write_prefix(pipe, path, pipe_names.index(stage))
            cmd = [sys.executable, "-m", "fpgs_flow.cli", "run", str(path), "--no-progress"]
            if only:
                cmd += ["--force", stage]
            proc = timed(cmd, env, folder / "runs.log")
            facts = {**proc, **stage_facts(folder / "ws", stage)}
            run["stages"][stage] = facts
            print(f"N={n:>9} {stage:<16} wall {facts['wall_s']:8.1f} s  tasks {facts['task_seconds']:8.1f} s  "
                  f"rss {facts['ru_maxrss_mb']:7.0f} MB" + (f"  read/drawn {facts['read_over_drawn']}" if "read_over_drawn" in facts else ""),
                  flush=True)
            if proc["rc"] != 0:
                run["failed_at"] = stage
                break
        imp = artifact_metas(folder / "ws", "import_scene",
                             {t: v for t, v in latest_run(folder / "ws")["tasks"].items() if t.startswith("import_scene[")})
        if imp:  # the imported scene's exact count
            run["gaussians_exact"] = (imp[0].get("record") or {}).get("n_gaussians")
        result["runs"].append(run)
        a.out.write_text(json.dumps(result, indent=1))  # what is measured so far, should a later count not finish
    done = [r for r in result["runs"] if "failed_at" not in r]
    if len(series) == 1:  # growth in N at fixed views
        xs = [r.get("gaussians_exact", r["gaussians"]) for r in done]
        result["growth"] = {s: fit_exponent(xs, [r["stages"][s]["task_seconds"] for r in done]) for s in timed_names}
    else:  # a series in views: growth in the view count, one N
        xs = [r["views"] for r in done]
        result["growth_in_views"] = {s: fit_exponent(xs, [r["stages"][s]["task_seconds"] for r in done])
                                     for s in timed_names}
    if not a.whole:  # per-stage processes: their wall time too
        result["growth_wall"] = {s: fit_exponent(xs, [r["stages"][s]["wall_s"] for r in done]) for s in timed_names}
    result["load_average_end"] = os.getloadavg()
    result["plot"] = plot(result, a.plot) if done else "no completed run: no plot"
    a.out.write_text(json.dumps(result, indent=1))
    print(json.dumps(result, indent=1))
    return result


if __name__ == "__main__":
    main()
