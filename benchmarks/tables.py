"""Regenerate the tables of docs/benchmarks.md (and docs/dynamic.md) from benchmarks/results/*.json.

Each results file is a list of records, one per measurement, oldest first:
``{"date", "commit", "command", "machine", "numbers", ...}`` (``date`` and
``commit`` are null where the measurement did not note them). The page holds
each generated table between markers::

    <!-- table:city_scale_runs -->
    | ... |

    <!-- /table -->

and this script rewrites what is between them, so a number lives in one
place (the JSON) and the page cannot drift from it.

    python benchmarks/tables.py           # rewrite the pages
    python benchmarks/tables.py --check   # exit 1 if a page is out of date
"""
from __future__ import annotations

import argparse
import json
import re
import sys
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

REPO = Path(__file__).resolve().parent.parent
RESULTS = REPO / "benchmarks" / "results"
PAGE = REPO / "docs" / "benchmarks.md"
#: the pages with generated tables (benchmarks.md stays short: a topic's own page may hold its table)
PAGES = (PAGE, REPO / "docs" / "dynamic.md")
REQUIRED = ("date", "commit", "command", "machine", "numbers")

Record = dict[str, Any]
Table = tuple[list[str], list[list[str]]]


class ResultsError(Exception):
    """A results file or the page is malformed (one line, naming the file)."""


def load_results(folder: Path = RESULTS) -> dict[str, list[Record]]:
    """Every ``NAME.json`` of ``folder`` as ``{NAME: records}``, each record checked."""
    out: dict[str, list[Record]] = {}
    for path in sorted(folder.glob("*.json")):
        try:
            records = json.loads(path.read_text())
        except json.JSONDecodeError as e:
            raise ResultsError(f"{path}:{e.lineno}: not valid JSON: {e.msg}") from None
        if not isinstance(records, list):
            raise ResultsError(f"{path}: expected a list of records, got {type(records).__name__}")
        for i, r in enumerate(records):
            missing = [k for k in REQUIRED if not isinstance(r, dict) or k not in r]
            if missing:
                raise ResultsError(f"{path}: record {i}: missing {', '.join(missing)}")
        out[path.stem] = records
    return out


# ------------------------------------------------------------------ formatting

def dur(s: float | None) -> str:
    """Seconds as the page writes them: ``48.7 s``, ``6 min 7 s``, ``1 h 58 min 3 s``."""
    if s is None:
        return "—"
    if s < 60:
        return f"{s:g} s"
    s = round(s)
    h, rest = divmod(s, 3600)
    mi, se = divmod(rest, 60)
    return (f"{h} h " if h else "") + f"{mi} min {se} s"


def num(v: Any, unit: str = "") -> str:
    """A number, a [low, high] range or a pre-formatted string, with its unit."""
    if v is None:
        return "—"
    if isinstance(v, list):
        return "–".join(num(x) for x in v) + unit
    if isinstance(v, int) and not isinstance(v, bool) and abs(v) >= 10000:
        return f"{v:,}{unit}"
    return f"{v}{unit}" if isinstance(v, str) else f"{v:g}{unit}"


def _si(v: float) -> str:
    """``2.84M``, ``117M``, ``19k``."""
    return next((f"{v / d:.3g}{u}" for d, u in ((1e9, "G"), (1e6, "M"), (1e3, "k")) if abs(v) >= d), f"{v:.3g}")


def _ms(s: float) -> str:
    return f"{s:.3g} s" if s >= 1 else f"{s * 1e3:.3g} ms"


def commit(r: Record) -> str:
    return f"`{r['commit']}`" if r.get("commit") else "—"


def date(r: Record) -> str:
    return r.get("date") or "—"


def cpu(r: Record) -> str:
    machine = r.get("machine") or {}
    text = machine.get("cpu", "")
    if machine.get("load"):
        text = f"{text}, {machine['load']}" if text else machine["load"]
    return text or "—"


def latest(records: Sequence[Record], pred: Callable[[Record], bool] = lambda r: True) -> Record:
    """The last record (records are oldest first) that ``pred`` accepts."""
    hits = [r for r in records if pred(r)]
    if not hits:
        raise ResultsError("no record matches the table's selection")
    return hits[-1]


# ------------------------------------------------------------------ the tables
# Each t_NAME gives the (headers, rows) of the page's table NAME. A table may
# show fewer records than its file holds; the comment at the filter says which.

#: The sample pipeline's runs shown: the latest days' (all since the AMD CPU of 2026-12-17 in the JSON).
SAMPLE_SINCE = "2026-12-24"


def t_sample_pipeline(res: dict[str, list[Record]]) -> Table:
    rows = []
    for r in res["sample_pipeline"]:
        if (r["date"] or "") < SAMPLE_SINCE:
            continue
        n = r["numbers"]
        wall = dur(n["wall_s"]) + (f" ({n['engine_s']:g} s in the engine)" if "engine_s" in n else "")
        second = f"{num(n.get('second_run_s'), ' s')}, {n['second_run_executed']} of {n['tasks']} run" if "second_run_s" in n else "—"
        acc = num(n.get("semantic_accuracy"))
        kernel = "—"  # issue 35: the kernel's share of the CPU time, from /usr/bin/time -v
        if "system_s" in n:
            share = n["system_s"] / (n["user_s"] + n["system_s"])
            kernel = f"{n['user_s']:,.0f} / {n['system_s']:,.0f} s (**{share:.0%}**), {_si(n['minor_faults'])}"
        rows.append([date(r), commit(r), cpu(r), wall, kernel, num(n.get("peak_rss_gb"), " GB"), second,
                     num(n.get("merged_gaussians")), acc])
    return (["date", "commit", "machine", "wall, fresh clone → report", "CPU user / system (system share), minor faults",
             "peak RSS", "unchanged second run", "merged Gaussians", "semantic accuracy"], rows)


def t_sample_styles(res: dict[str, list[Record]]) -> Table:
    n = latest(res["sample_report"])["numbers"]["styles"]
    rows = [[s, " / ".join(num(x) for x in v["warp_depth"]), " / ".join(num(x) for x in v["warp_dis"]),
             f"{v['views_closer_of_8']} of 8",
             f"{v['psnr_original_db']:g} → **{v['psnr_fpgs_db']:g} dB** ({v['psnr_2d_db']:g})"] for s, v in n.items()]
    return (["style", "warp error 3D / 2D, depth: i+1 / i+3 / i+5", "DIS flow: i+1 / i+3 / i+5",
             "test views closer to the palette ground truth than the original", "PSNR to ground truth: original → FPGS (2D baseline)"], rows)


def t_semantic_ablation(res: dict[str, list[Record]]) -> Table:
    r = latest(res["semantic_ablation"], lambda r: all("original" in v for v in r["numbers"]["styles"].values()))
    rows = [[s, f"{v['original']:g} dB", f"{v['official_global']:g} dB", f"**{v['matched']:g} dB**", f"{v['off']:g} dB",
             v["matched_beats_off_views"]] for s, v in r["numbers"]["styles"].items()]
    return (["style", "original", "semantic, official global content stats", "semantic, `content_stats: matched` (pipeline)",
             "`semantic: off`", "views matched beats off"], rows)


def roofline_rows(records: Sequence[Record]) -> list[list[str]]:
    """Issue 35: a row per config of the render records with a roofline, from the latest record of that config."""
    configs: dict[str, dict] = {}
    for r in records:  # in date order: a later record of a config replaces its numbers
        configs.update(r["numbers"].get("roofline_configs", {}))
    rows = []
    for cfg, c in configs.items():
        n, w, h = cfg.split("x")
        ph = [c["phases"][k] for k in ("project", "bin_sort", "blend")]
        names, fracs = "project / bin+sort / blend / whole render", [f"{v['fraction']:.0%}" for v in ph] + [f"{c['total']['fraction']:.0%}"]
        if "train" in c:
            names, fracs = names + " / training iteration", fracs + [f"{c['train']['fraction']:.0%}"]
        rows.append([f"roofline, {_si(int(n))} at {w}x{h}: fraction of the limit, {names}", "**" + " / ".join(fracs) + "**",
                     "limits " + " / ".join(_si(v["limit"]) for v in ph) + " per s; work " +
                     " / ".join(_si(v["work"]) for v in ph) + f"; render {_ms(c['total']['s'])}"])
    return rows


def t_gaussians(res: dict[str, list[Record]]) -> Table:
    c = latest(res["render"], lambda r: "configs" in r["numbers"])["numbers"]["configs"]
    rows = []
    for k, v in c.items():
        n, w, h = k.split("x")
        rows.append([f"training it/s, {int(n) // 1000}k Gaussians at {w}x{h}", f"{v['train_it_s']:g}", f"{v['train_it_s_reference']:g}"])
    rows.append(["render frames/s, " + " / ".join(f"{int(k.split('x')[0]) // 1000}k" for k in c),
                 " / ".join(f"{v['render_fps']:g}" for v in c.values()), " / ".join(f"{v['render_fps_reference']:g}" for v in c.values())])
    rows += roofline_rows(res["render"])
    s = latest(res["store"])["numbers"]
    rows.append([f"{s['n'] // 1_000_000}M-Gaussian store: write, read (peak RSS)",
                 f"{s['write_s']:g} s, {s['read_s']:g} s ({s['peak_rss_mb_write']} / {s['peak_rss_mb_read']} MB)",
                 f"raw .npy memmap: write {s['raw_npy_write_s']:g} s"])
    for r in res["recon"]:
        n = r["numbers"]
        rows.append([f"held-out PSNR, city small, {n['iterations']:,} iterations", f"{n['heldout_psnr_db']:g} dB ({n['stage_wall_s']} s stage wall)",
                     f"initial points alone: {n['initial_points_psnr_db']:g} dB"])
    return (["measure", "value", "reference in the same run"], rows)


def t_blocks(res: dict[str, list[Record]]) -> Table:
    rows = []
    for r in res["blocks"]:
        n = r["numbers"]
        if "speedup" not in n and "seam_penalty_db" not in n:
            continue  # variants, splits and controls: in blocks.json
        merged = " vs ".join(f"{n[k]:g}" for k in ("psnr_merged_db", "psnr_single_db") if k in n)
        if "merged_minus_single_db" in n:
            merged += f" ({n['merged_minus_single_db']:+g})"
        ai = " / ".join(f"{n[k]:g}" for k in ("psnr_across_db", "psnr_inside_db") if k in n)
        speed = f"{n['workers2_s']:g} vs {n['workers1_s']:g} s: {n['speedup']:g}x" if "speedup" in n else "—"
        rows.append([r["what"], merged or "—", ai or "—", num(n.get("seam_penalty_db"), " dB"), speed])
    return (["run (2x2 blocks, small city)", "held-out PSNR, merged vs single (dB)", "across / inside block views (dB)",
             "seam penalty", "4 blocks + merge, `--workers 2` vs `1`"], rows)


def t_lifting(res: dict[str, list[Record]]) -> Table:
    n = latest(res["lifting"], lambda r: "surfels" in r["numbers"])["numbers"]
    s, g = n["surfels"], n["recon"]
    return (["", f"surfels ({s['gaussians']:,})", f"reconstruction ({g['gaussians']:,})"], [
        ["one-hot ceiling", f"{s['one_hot_ceiling']:g}", f"{g['one_hot_ceiling']:g}"],
        ["`average`: accuracy / seconds", f"**{s['average_accuracy']:g}** / {num(s['average_s'])}", f"**{g['average_accuracy']:g}** / {num(g['average_s'])}"],
        ["`distill`, official settings (randn, lr 0.0025)", s["distill_official"], g["distill_official"]],
        ["`distill`, tuned (zeros, lr 0.05 → 0.005, the stage default)", s["distill_tuned"], g["distill_tuned"]]])


def t_stylize(res: dict[str, list[Record]]) -> Table:
    rows = []
    for r in res["stylize"]:
        if r["date"] is None:
            continue  # the undated earlier sessions' runs: in stylize.json
        n = r["numbers"]
        matmul = (" / ".join(map(num, n["matmul_gflops_before_after"])) if "matmul_gflops_before_after" in n
                  else num(n["matmul_gflops_range"]))
        if "matmul_gflops_same_shapes_before_after" in n:  # issue 35: the kernel's own shapes too
            matmul += (f"; the kernel's shapes {' / '.join(map(num, n['matmul_gflops_same_shapes_before_after']))}, "
                       f"reached {num(n['gflops_reached'])} (**{n['fraction_of_same_shape_matmul']:.0%}**)")
        if "onednn_gflops_same_shapes_before_after" in n:  # the same shapes with oneDNN, the kernel's matmuls since
            matmul += (f"; with oneDNN {' / '.join(map(num, n['onednn_gflops_same_shapes_before_after']))} "
                       f"(**{n['fraction_of_same_shape_onednn']:.0%}**)")
        if "gflop_per_cpu_s" in n:  # what the style cost in CPU time, whatever else ran on the machine
            matmul += f"; {num(n['gflop_per_cpu_s'])} GFLOP per CPU-second ({num(n['extra_style_cpu_s'], ' s')})"
        if r["machine"].get("load"):
            matmul += f"; {r['machine']['load']}"
        rows.append([r["what"].split(":")[0], date(r), commit(r), matmul, f"**{num(n['extra_style_s'], ' s')}**",
                     " + ".join(map(num, n["passes_s"])) + " s",
                     num(n.get("bfloat16_style_s"), " s"), num(n["peak_rss_gb"], " GB"), num(n.get("scene_cache_s"), " s")])
    return (["run", "date", "commit", "matmul GFLOP/s (before / after)", "one extra style, float32, with its 2.48 GB `.ply`", "the two passes",
             "the same style in bfloat16", "peak RSS", "scene cache, built once"], rows)


def t_dynamic(res: dict[str, list[Record]]) -> Table:
    rows = [[n["model"], f"{n['iterations']:,}", f"{n['heldout_psnr_db']:g} dB", f"{n['box_psnr_db']:g} dB", num(n.get("gaussians")),
             num(n.get("time_s"), " s") + (f" ({r['machine']['load']})" if r["machine"].get("load") and "time_s" in n else ""), date(r)]
            for r in res["dynamic_recon"] for n in [r["numbers"]] if n["iterations"] == 1000]
    return (["model", "iterations", "held-out PSNR", "PSNR inside moving boxes", "Gaussians", "time", "date"], rows)


def t_seams(res: dict[str, list[Record]]) -> Table:
    r = latest(res["seams"])
    rows = []
    for style, n in r["numbers"]["styles"].items():
        b = n["boxes"]
        g = lambda v: f"{v:.2g}"  # noqa: E731 - errors in [0, 1], two figures
        rows.append([style, f"{n['pairs_inside']} / {n['pairs_straddling']}", f"{n['ratio_inside']:.2f}",
                     f"{n['ratio_straddling']:.2f}", f"**{n['seam_ratio']:.2f}**", f"{n['control_seam_ratio']:.2f}",
                     f"{g(b['warp_3d'])} / {g(b['warp_2d'])} / {g(b['warp_original'])} ({b['pairs']} pairs)"])
    return (["style", "pairs inside / straddling", "3D / 2D inside segments", "3D / 2D straddling",
             "seam ratio (<= 1.2)", "per-segment control", "in the moving boxes: 3D / 2D / original"], rows)


def t_surfel_scenes(res: dict[str, list[Record]]) -> Table:
    rows = []
    for r in res["surfel_scenes"]:
        n = r["numbers"]
        if r["what"].startswith("that scene"):
            continue  # a few epochs more of the scene above it: in surfel_scenes.json
        wall = dur(n.get("wall_s"))
        if "fit_s" in n:
            wall += f" (fit {n['fit_s']:,} s, {n['s_per_step']:g} s a step)"
        if "psnr_s" in n:
            wall += f", {'of which' if n['wall_includes_psnr'] else 'then'} {n['psnr_s']} s `--psnr`"
        psnr = f"{n['heldout_psnr_db']:g} dB"
        if "orbit_db" in n:
            psnr += f" ({n['orbit_db']:g} / {n['street_db']:g})"
        rows.append([date(r), commit(r), r["what"], num(n.get("surfels")), wall, psnr, num(n.get("lowest_view_db"), " dB"),
                     num(n.get("peak_rss_gb"), " GB") if "peak_rss_gb" in n else num(n.get("peak_rss_mb"), " MB")])
    return (["date", "commit", "scene (3M target)", "surfels", "wall", "held-out PSNR (orbit / street views)",
             "lowest view", "peak RSS"], rows)


def t_city_runs(res: dict[str, list[Record]]) -> Table:
    rows = []
    for r in res["city_scale_runs"]:
        n = r["numbers"]
        psnr = f"{n['heldout_psnr_db']:g}" + (f" ({n['orbit_db']:g} / {n['street_db']:g})" if "orbit_db" in n else "")
        rows.append([str(r["run"]), date(r), commit(r), r["what"].split(": ", 1)[1], dur(n["wall_s"]),
                     f"{n['peak_rss_gb']:g} ({n['worker_rss_gb']:g})", f"{n['tasks']}, {n['tasks_failed']} failed",
                     f"{num(n['bytes_read_per_drawn'])}x", psnr, f"{n['semantic_accuracy']:g} ({n['semantic_miou']:g})",
                     f"{n['report_images_loaded']}, {n['report_images_failed']} failed"])
    return (["run", "date", "commit", "scene, change", "wall", "peak RSS GB (a worker)", "tasks", "bytes read / drawn",
             "held-out PSNR dB (orbit / street)", "semantic accuracy (mIoU)", "report images in Chromium"], rows)


def t_city_stages(res: dict[str, list[Record]]) -> Table:
    runs = res["city_scale_runs"]
    stages = list(runs[-1]["numbers"]["stage_task_s"])
    # the stages under 200 s in every run (ingest, index, lift, merge, collects...) stay in the JSON only
    rows = [[s] + [num(r["numbers"]["stage_task_s"].get(s)) for r in runs] for s in stages
            if max(r["numbers"]["stage_task_s"].get(s, 0) for r in runs) >= 200]
    rows.append(["**sum**"] + [f"**{r['numbers']['stage_task_s_sum']}**" for r in runs])
    return (["stage"] + [f"run {r['run']}" for r in runs], rows)


def t_workers(res: dict[str, list[Record]]) -> Table:
    rows = []
    for r in res["workers"]:
        n = r["numbers"]
        for stage in ("lift", "render"):
            if f"{stage}_1_worker_s" in n:
                rows.append([date(r), commit(r), r["what"], stage, " / ".join(f"{x:g}" for x in n[f"{stage}_1_worker_s"]) + " s",
                             " / ".join(f"{x:g}" for x in n[f"{stage}_2_workers_s"]) + " s", f"**{n[f'{stage}_speedup']:g}x**"])
    return (["date", "commit", "town, chunks", "stage", "1 worker", "2 workers", "speed-up"], rows)


def _growth(records: Sequence[Record], key: str, label: Callable[[Record], str], stages: Sequence[str]) -> Table:
    """Whole runs side by side, then ``stages``' task seconds with their exponent k."""
    runs = [r for r in records if "stage_task_s" in r["numbers"]]
    fit = latest(records, lambda r: "exponent_k" in r["numbers"])["numbers"]["exponent_k"]
    ns = [r["numbers"] for r in runs]
    rows = [["wall of `fpgs-flow run`", *(dur(n["wall_s"]) for n in ns), num(fit["wall"]) if "wall" in fit else ""],
            ["peak RSS, whole run / largest worker", *(f"{n['peak_rss_gb']:g} / {n['worker_rss_gb']:g} GB" for n in ns), ""],
            ["held-out PSNR; semantic accuracy", *(f"{n['heldout_psnr_db']:g} dB; {n['semantic_accuracy']:g}" for n in ns), ""]]
    for s in stages:
        if s in fit:
            rows.append([f"`{s}`, task seconds", *(num(n["stage_task_s"].get(s)) for n in ns), f"**{fit[s]:g}**"])
    if all("stage_task_s_sum" in n for n in ns):
        rows.append(["sum of task seconds", *(str(n["stage_task_s_sum"]) for n in ns), num(fit.get("sum"))])
    return (["", *(label(r) for r in runs), f"k in {key}"], rows)


def t_growth_n(res: dict[str, list[Record]]) -> Table:
    return _growth(res["city_growth_n"], "N", lambda r: f"{r['gaussians_label']} ({r['numbers']['gaussians']:,})",
                   ["lift_views", "lift", "stylize", "render_original_chunks", "render_stylized_chunks"])


def t_growth_views(res: dict[str, list[Record]]) -> Table:
    return _growth(res["city_growth_views"], "views", lambda r: f"{r['views']} views",
                   ["lift_views", "render_original_chunks", "baseline2d_chunks"])


def t_viewer(res: dict[str, list[Record]]) -> Table:
    """The viewer sending levels (issue 38), and the all-at-once runs marked ``compare``."""
    def levels(n: dict[str, Any]) -> str:
        return " + ".join(f"{lv['rows']:,}" for lv in n["levels"]) if "levels" in n else "all at once"

    def full(n: dict[str, Any]) -> str:
        return f"{n['full_s']:g} s" if n.get("full_s") is not None else f"{n['first_frame_s']:g} s"

    kept = [r for r in res["viewer"] if "levels" in r["numbers"] or r.get("compare")]
    rows = [[n["scene"], f"{n['gaussians']:,}", levels(n), f"{n['ready_s']:g} s", f"{n['connected_s']:g} s",
             f"**{n['first_frame_s']:g} s**", full(n), cpu(r)] for r in kept for n in [r["numbers"]]]
    return (["scene", "Gaussians", "sent (levels)", "ready", "connected", "first frame", "full budget", "machine"], rows)


def t_far_plane(res: dict[str, list[Record]]) -> Table:
    """docs/dynamic.md, "A far plane": every record (one per drive length), each far in run order."""
    rows = []
    for r in res["far_plane"]:
        n = r["numbers"]
        seen_none = False
        for x in n["results"]:
            far = "none" if x["far"] is None else f"{x['far']:g} m"
            if x["far"] is None:
                far += " (again)" if seen_none else ""
                seen_none = True
            psnr = "" if x["psnr_all_db"] is None else f"{x['psnr_all_db']:g} dB ({x['psnr_all_db_worst_image']:g})"
            near = "" if x["psnr_nearer_than_far_db"] is None else f"{x['psnr_nearer_than_far_db']:g} dB"
            rows.append([f"{n['frames']} ({n['rows']:,})", far, f"{x['rows_read_mean']:,} / {x['rows_read_max']:,}",
                         f"{x['s_per_image_after_first']:g}", f"{x['peak_rss_mib']:,.0f} MiB", psnr, near,
                         f"{100 * x['pixels_nearer_than_far']:.1f}%", f"{x['load_average_1min']:g}"])
    return (["frames (rows)", "far", "rows read per image, mean / max", "s per image", "peak RSS",
             "PSNR, all pixels (worst image)", "PSNR, pixels nearer than far", "pixels nearer than far", "load"], rows)


TABLES: dict[str, Callable[[dict[str, list[Record]]], Table]] = {
    "sample_pipeline": t_sample_pipeline, "sample_styles": t_sample_styles, "semantic_ablation": t_semantic_ablation,
    "gaussians": t_gaussians, "blocks": t_blocks, "lifting": t_lifting, "stylize": t_stylize,
    "dynamic": t_dynamic, "seams": t_seams, "far_plane": t_far_plane, "surfel_scenes": t_surfel_scenes,
    "city_scale_runs": t_city_runs,
    "city_stages": t_city_stages, "workers": t_workers, "growth_n": t_growth_n,
    "growth_views": t_growth_views, "viewer": t_viewer,
}


def markdown(table: Table) -> str:
    heads, rows = table
    cell = lambda v: str(v).replace("|", "\\|")  # noqa: E731 - a pipe in a command would split the cell
    lines = ["| " + " | ".join(map(cell, heads)) + " |", "|" + "---|" * len(heads)]
    lines += ["| " + " | ".join(map(cell, row)) + " |" for row in rows]
    return "\n".join(lines)


MARKER = re.compile(r"(<!-- table:([a-z0-9_]+) -->\n)(.*?)(<!-- /table -->)", re.S)


def render_page(text: str, results: dict[str, list[Record]], page: Path = PAGE) -> str:
    """``text`` with every marked table regenerated from ``results``."""
    def one(mt: re.Match[str]) -> str:
        name = mt.group(2)
        if name not in TABLES:
            line = text.count("\n", 0, mt.start()) + 1
            raise ResultsError(f"{page}:{line}: unknown table {name!r} (known: {', '.join(TABLES)})")
        try:
            body = markdown(TABLES[name](results))
        except (KeyError, IndexError, TypeError, ValueError) as e:
            raise ResultsError(f"table {name}: the results lack a field it shows: {type(e).__name__}: {e}") from None
        # the blank line ends the table before the marker for every markdown reader
        return f"{mt.group(1)}{body}\n\n{mt.group(4)}"
    return MARKER.sub(one, text)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--check", action="store_true", help="exit 1 if the page's tables differ from what the results give")
    ap.add_argument("--page", type=Path, default=None, help="one page (default: every page with tables)")
    ap.add_argument("--results", type=Path, default=RESULTS)
    args = ap.parse_args(argv)
    try:
        results = load_results(args.results)
    except (ResultsError, OSError) as e:
        print(f"tables.py: {e}", file=sys.stderr)
        return 2
    worst = 0
    for page in [args.page] if args.page is not None else PAGES:
        worst = max(worst, _one_page(page, results, args.check))
    return worst


def _one_page(page: Path, results: dict[str, list[Record]], check: bool) -> int:
    try:
        text = page.read_text()
        new = render_page(text, results, page)
    except (ResultsError, OSError) as e:
        print(f"tables.py: {e}", file=sys.stderr)
        return 2
    if not MARKER.search(text):
        print(f"tables.py: {page}: no <!-- table:NAME --> markers", file=sys.stderr)
        return 2
    if check:
        if new != text:
            stale = [m.group(2) for m, n in zip(MARKER.finditer(text), MARKER.finditer(new)) if m.group(3) != n.group(3)]
            print(f"tables.py: {page} is out of date (tables: {', '.join(stale) or 'layout'}); "
                  "run python benchmarks/tables.py", file=sys.stderr)
            return 1
        return 0
    if new != text:
        page.write_text(new)
    return 0


if __name__ == "__main__":
    sys.exit(main())
