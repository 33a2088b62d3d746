"""Stage ``report``: the static HTML report of a run (report/index.html).

Its "View in 3D" section gives the exact ``fpgs-flow view`` command (with the
pipeline file's name, which the engine hands it: ``reads_pipeline_file``) and,
when the optional ``scene`` input (the original Gaussian store) is connected,
a CPU render of the viewer's opening view
(:mod:`fpgs_flow.evaluation.overview`, at most ``still_max_gaussians``).
"""

from __future__ import annotations

from pathlib import Path

from fpgs_flow.engine import Input, StageContext, StageError, StageParams, stage
from fpgs_flow.evaluation.overview import STILL_MAX_GAUSSIANS
from fpgs_flow.params import int_field
from fpgs_flow.recorded_paths import resolve_recorded

from ._kinds import context_dataset_root, context_project, write_json
from .evaluate import rebase_metrics, style_dataset_files


class ReportParams(StageParams):
    title: str = "fpgs-flow: photorealistic style transfer of a Gaussian scene"
    #: test views shown per style (evenly spread)
    max_views: int = int_field(4, ge=1, le=10_000)
    #: Gaussians the viewer still renders at most (the most opaque and largest, streamed)
    still_max_gaussians: int = int_field(STILL_MAX_GAUSSIANS, ge=1, le=10_000_000)


# Timings and provenance come from the recorded facts of every task upstream
# of the report (ctx.upstream_meta), which the engine puts into its key: a
# cached report never shows stale ones, and it reads nothing undeclared.
@stage(
    "report",
    version="3",
    params=ReportParams,
    inputs={"evaluation": "evaluation", "original": "views", "stylized": "views", "baseline": Input("views", required=False),
            "heatmaps": Input("figures", required=False), "scene": Input("gaussians", required=False),
            "semantics": Input("evaluation", required=False),
            "manifest": Input("manifest", required=False)},  # the capture's cameras frame the still as the viewer's first view
    outputs={"report": "folder"},
    partitioning=("none",),
    # the palette ground truth shown beside each view
    external_inputs=lambda params, dataset, partition: style_dataset_files(dataset, partition),
    reads_upstream_meta=True,
    reads_pipeline_file=True,
)
def report(ctx: StageContext[ReportParams]) -> None:
    """Before/after grids, metrics tables, stage timings and provenance as one static page."""
    import tempfile

    from fpgs_flow.evaluation.report import build_report

    p = ctx.params
    out = ctx.output("report")
    metrics = _metrics(ctx, out)
    try:
        original = next(iter(ctx.load_by("original", "style").values()))
        stylized = ctx.load_by("stylized", "style")
        baseline = ctx.load_by("baseline", "style")
    except (FileNotFoundError, ValueError, StopIteration) as e:
        raise StageError(f"report inputs: {e}") from None
    # style -> evaluate's figures folder (an evaluation input naming metrics.json alone has none)
    figures = ctx.load_by("evaluation", "style", kind="figures") if ctx.provides("evaluation", "figures") or \
        "evaluation" not in ctx.sources else {}
    sections = _sections(ctx, metrics, original, stylized, baseline, figures, out)
    with tempfile.TemporaryDirectory() as tmp:
        viewer = _viewer_section(ctx, original, Path(tmp) / "still.png")
        build_report(out, sections, title=p.title, tasks=ctx.upstream_meta, semantic=metrics.get("semantic_accuracy"),
                     viewer=viewer)
    write_json(out / "metrics.json", metrics)
    ctx.record(styles=sorted(stylized), upstream_tasks=len(ctx.upstream_meta))


def _metrics(ctx: StageContext[ReportParams], out: Path) -> dict:
    """Every style's evaluation metrics, their recorded paths made the report's."""
    metrics: dict = {"styles": {}}
    try:
        evaluations = ctx.load_by("evaluation", "style")  # style -> metrics.json, parsed
    except FileNotFoundError as e:
        raise StageError(f"input 'evaluation': {e.filename} not found") from None
    # each evaluation's recorded paths are relative to its own folder: make them the report's
    eval_dirs = {s: (q if q.is_dir() else q.parent) for s, q in ctx.inputs_by("evaluation", "style").items()}
    for s, m in sorted(evaluations.items(), key=lambda kv: kv[0]):
        m = rebase_metrics(m, eval_dirs[s], out)
        metrics["styles"].update(m.get("styles", {}))
        for k in ("semantic_accuracy", "renders", "options"):
            metrics.setdefault(k, m.get(k))
    if ctx.inputs.get("semantics") is not None:  # computed once for every style (evaluate_semantics)
        try:
            metrics["semantic_accuracy"] = ctx.load_one("semantics").get("semantic_accuracy")
        except FileNotFoundError as e:
            raise StageError(f"input 'semantics': {e.filename} not found") from None
    return metrics


def _sections(ctx: StageContext[ReportParams], metrics: dict, original, stylized: dict, baseline: dict,
              figures: dict, out: Path) -> list:
    """One section per style: its picked test views side by side, references, heat maps, metrics."""
    import numpy as np

    from fpgs_flow.evaluation.evaluate import palette_ground_truth
    from fpgs_flow.evaluation.report import StyleSection, ViewImages

    heat_in = ctx.load_by("heatmaps", "style")
    root = original.dataset_root(context_dataset_root(ctx))
    tests = original.of_kind("test")
    n = min(ctx.params.max_views, len(tests))
    pick = [tests[i] for i in sorted(set(np.linspace(0, len(tests) - 1, n).round().astype(int)))] if tests else []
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
        refs = [f for x in (sm.get("style_fidelity") or {}).get("references", []) if (f := resolve_recorded(x, out, context_project(ctx))).is_file()]
        heat = []
        fig = figures.get(style) or figures.get("")
        if fig is not None:
            for f in sorted((fig / style).glob("warp_error_*.png")):
                heat.append((f"warp error |I_t - W(I_s)|, {f.stem.removeprefix('warp_error_')}", f))
        h = heat_in.get(style) or heat_in.get("")
        if h is not None:
            heat += [(f.stem.replace("_", " "), f) for f in sorted(Path(h).rglob("*.png"))]
        sections.append(StyleSection(style, refs, views, heat, sm))
    return sections


def _viewer_section(ctx: StageContext[ReportParams], original, still: Path):
    """The report's "View in 3D" section: the command with the pipeline
    file's name (``PIPELINE.yaml`` in a context built by hand) and, with a
    ``scene`` input, the still of the opening view, rendered into ``still``:
    framed by the capture's cameras, the ``manifest`` input's (those the
    viewer opens with), else the rendered views'."""
    import shlex

    import numpy as np

    from fpgs_flow.evaluation.overview import render_overview_still
    from fpgs_flow.evaluation.report import ViewerSection

    command = f"fpgs-flow view {shlex.quote(ctx.pipeline_file or 'PIPELINE.yaml')}"
    scene = ctx.load_one("scene")
    if scene is None:
        return ViewerSection(command)
    manifest = ctx.load_one("manifest")
    rows = manifest.frame_rows() if manifest is not None else original.rows
    cams = [np.asarray(list(r["cam_to_world"]), np.float64).reshape(4, 4) for r in rows if r.get("cam_to_world") is not None]
    try:
        info = render_overview_still(scene, still, max_gaussians=ctx.params.still_max_gaussians,
                                     cam_to_worlds=cams or None)
    except ValueError as e:
        raise StageError(f"input 'scene': {e}") from None
    ctx.record(viewer_still=info)
    part = "all" if info["gaussians"] == info["static_gaussians"] else f"{info['gaussians']:,} (those in view that look largest)"
    return ViewerSection(command, still, f"The viewer's opening view (framed on the scene's content near the capture's "
                                         f"cameras, from above their paths), rendered on CPU by fpgs-flow at SH degree 0 "
                                         f"from {part} of the scene's {info['static_gaussians']:,} static Gaussians.")
