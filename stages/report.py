"""Stage ``report``: the static HTML report of a run (report/index.html)."""

from __future__ import annotations

from pathlib import Path

from fpgs_flow.engine import Input, StageContext, StageError, StageParams, stage
from fpgs_flow.params import int_field


class ReportParams(StageParams):
    title: str = "fpgs-flow: photorealistic style transfer of a Gaussian scene"
    #: test views shown per style (evenly spread)
    max_views: int = int_field(4, ge=1, le=10_000)


# Timings and provenance come from the recorded facts of every task upstream
# of the report (ctx.upstream_meta), which the engine puts into its key: a
# cached report never shows stale ones, and it reads nothing undeclared.
@stage(
    "report",
    version="2",
    params=ReportParams,
    inputs={"evaluation": "evaluation", "original": "views", "stylized": "views", "baseline": Input("views", required=False),
            "heatmaps": Input("figures", required=False)},
    outputs={"report": "folder"},
    partitioning=("none",),
    reads_upstream_meta=True,
)
def report(ctx: StageContext) -> None:
    """Before/after grids, metrics tables, stage timings and provenance as one static page."""
    import json

    import numpy as np

    from fpgs_flow.evaluation.evaluate import palette_ground_truth
    from fpgs_flow.evaluation.report import StyleSection, ViewImages, build_report

    p: ReportParams = ctx.params  # type: ignore[assignment]
    metrics: dict = {"styles": {}}
    try:
        evaluations = ctx.load_by("evaluation", "style")  # style -> metrics.json, parsed
    except FileNotFoundError as e:
        raise StageError(f"input 'evaluation': {e.filename} not found") from None
    for _, m in sorted(evaluations.items(), key=lambda kv: kv[0]):
        metrics["styles"].update(m.get("styles", {}))
        for k in ("semantic_accuracy", "renders", "options"):
            metrics.setdefault(k, m.get(k))
    try:
        original = next(iter(ctx.load_by("original", "style").values()))
        stylized = ctx.load_by("stylized", "style")
        baseline = ctx.load_by("baseline", "style")
    except (FileNotFoundError, ValueError, StopIteration) as e:
        raise StageError(f"report inputs: {e}") from None
    # style -> evaluate's figures folder (an evaluation input naming metrics.json alone has none)
    figures = ctx.load_by("evaluation", "style", kind="figures") if ctx.provides("evaluation", "figures") or \
        "evaluation" not in ctx.sources else {}
    heat_in = ctx.load_by("heatmaps", "style")
    root = original.info.get("dataset_root")
    tests = original.of_kind("test")
    pick = [tests[i] for i in sorted(set(np.linspace(0, len(tests) - 1, min(p.max_views, len(tests))).round().astype(int)))] if tests else []
    sections = []
    for style in sorted(stylized):
        sv, bv = stylized[style], baseline.get(style)
        sv_ids, bv_ids = sv.by_id(), (bv.by_id() if bv else {})
        views = []
        for r in pick:
            cols = {"original": original.folder / r["image"],
                    "FPGS (3D)": sv.folder / sv_ids[r["view_id"]]["image"] if r["view_id"] in sv_ids else None}
            if bv is not None:
                cols["2D per-frame baseline"] = bv.folder / bv_ids[r["view_id"]]["image"] if r["view_id"] in bv_ids else None
            gt = palette_ground_truth(root, style, r.get("image_path"))
            if gt is not None:
                cols["palette ground truth"] = gt
            views.append(ViewImages(r["view_id"], cols))
        sm = metrics["styles"].get(style, {})
        refs = [Path(x) for x in (sm.get("style_fidelity") or {}).get("references", []) if Path(x).is_file()]
        heat = []
        fig = figures.get(style) or figures.get("")
        if fig is not None:
            for f in sorted((fig / style).glob("warp_error_*.png")):
                heat.append((f"warp error |I_t - W(I_s)|, {f.stem.removeprefix('warp_error_')}", f))
        h = heat_in.get(style) or heat_in.get("")
        if h is not None:
            heat += [(f.stem.replace("_", " "), f) for f in sorted(Path(h).rglob("*.png"))]
        sections.append(StyleSection(style, refs, views, heat, sm))
    out = ctx.output("report")
    try:
        build_report(out, sections, title=p.title, tasks=ctx.upstream_meta, semantic=metrics.get("semantic_accuracy"))
    except FileNotFoundError as e:
        raise StageError(str(e)) from None
    (out / "metrics.json").write_text(json.dumps(metrics, indent=1))
    ctx.record(styles=sorted(stylized), upstream_tasks=len(ctx.upstream_meta))
