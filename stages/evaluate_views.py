"""Stages ``evaluate_views`` (one part of a style's evaluation, partitioned
by ``chunk_style``: every N-th consistency pair and test view of the joined
renders) and ``collect_evaluation`` (the parts of a style summed up into
``evaluate``'s metrics: the numbers of the unchunked evaluation, its
semantic accuracy left to ``evaluate_semantics``).

A part reads the joined view sets (``collect_views``' outputs) view by view,
the views of its pairs and test views only; what a style's statistics need
of every view (sums, moments, a fixed budget of sampled pixels) adds up
over the parts, so no task holds all views.
"""

from __future__ import annotations

import shutil
from pathlib import Path

from fpgs_flow.engine import Input, StageContext, StageError, stage
from fpgs_flow.evaluation.evaluate import EvalOptions
from fpgs_flow.params import config_from

from ._kinds import context_dataset_root
from .evaluate import reference_label_maps, style_dataset_files, style_references, write_evaluation

#: the files of an evaluate_views part, beside its metrics.parquet
PART_JSON, PART_POOLS = "part.json", "pools.npz"


class EvaluateViewsParams(EvalOptions):
    model_config = EvalOptions.model_config


@stage(
    "evaluate_views",
    version="1",
    params=EvaluateViewsParams,
    inputs={"original": "views", "stylized": "views", "baseline": Input("views", required=False)},
    outputs={PART_JSON: "evaluation_part", PART_POOLS: "file", "metrics.parquet": "file", "figures": "figures"},
    partitioning=("chunk_style",),
    external_inputs=lambda params, dataset, partition: style_dataset_files(dataset, partition),  # the palette ground truth
)
def evaluate_views(ctx: StageContext) -> None:
    """The warp errors of this chunk's share of the consistency pairs, the
    ground-truth and content metrics of its share of the test views, and
    their pooled colours (``collect_evaluation`` joins the chunks)."""
    from fpgs_flow.evaluation.evaluate import evaluate_style_part
    from fpgs_flow.evaluation.views import chunk_part

    from .evaluate import _write_rows

    opt = config_from(ctx.params, EvalOptions)
    style = ctx.partition["style"]
    part = chunk_part(ctx.partition["chunk"])
    original = ctx.load_one("original")
    stylized = ctx.load_one("stylized")
    baseline = ctx.load_one("baseline")
    figures = ctx.output("figures")
    figures.mkdir(parents=True)
    try:
        result = evaluate_style_part(style, original, stylized, baseline, part=part,
                                     dataset_root=original.dataset_root(context_dataset_root(ctx)), options=opt,
                                     figures=figures, progress=ctx.progress)
    except (FileNotFoundError, ValueError) as e:
        raise StageError(f"style {style!r}, chunk {ctx.partition['chunk']}: {e}") from None
    result.save(ctx.output(PART_JSON), ctx.output(PART_POOLS), options=opt.model_dump(mode="json"))
    _write_rows(result.rows, ctx.output("metrics.parquet"))
    ctx.record(pairs=sum(c["pairs"] for c in result.consistency.values()), test_views=result.test_views["views"])


@stage(
    "collect_evaluation",
    version="1",
    inputs={"parts": "evaluation_part", "original": "views", "stylized": "views"},
    outputs={"metrics.json": "evaluation", "metrics.parquet": "file", "figures": "figures"},
    partitioning=("style",),
    companions=reference_label_maps,  # the style fidelity reads the references' label maps
)
def collect_evaluation(ctx: StageContext) -> None:
    """One style's metrics from its ``evaluate_views`` chunks (their options
    must agree), written as ``evaluate`` writes them; the warp-error heat
    maps are the first chunk's (the whole set's first long pair)."""
    from fpgs_flow.evaluation.evaluate import summarize_style

    style = ctx.partition["style"]
    paths = ctx.inputs_by("parts", "chunk")
    if not paths:
        raise StageError("input 'parts': no evaluate_views parts")
    original = ctx.load_one("original")
    stylized = ctx.load_one("stylized")
    parts, options, heat = _load_parts(ctx, paths, style)
    root = original.dataset_root(context_dataset_root(ctx))
    try:
        summary, rows = summarize_style(parts, style_references(ctx, style, root))
    except (FileNotFoundError, ValueError) as e:
        raise StageError(f"style {style!r}: {e}") from None
    figures = ctx.output("figures") / style  # where evaluate puts a style's figures
    figures.mkdir(parents=True)
    for f in sorted(heat.glob("*.png")) if heat is not None else []:
        shutil.copy2(f, figures / f.name)
    semantic = {"skipped": "evaluated in view parts: the semantic accuracy is evaluate_semantics'"}
    write_evaluation(ctx, EvalOptions.model_validate(options), original, {style: stylized}, {style: summary}, rows,
                     semantic)


def _load_parts(ctx: StageContext, paths: dict[str, Path], style: str) -> tuple[list, dict | None, Path | None]:
    """The chunks' parts in chunk order, their (agreeing) options and the
    first chunk's heat-map folder that has any."""
    import pyarrow.parquet as pq

    from fpgs_flow.evaluation.evaluate import StylePart

    parts, options, heat = [], None, None
    for key in sorted(paths):  # chunk values (c000of008 ...) sort in chunk order
        folder = paths[key] if paths[key].is_dir() else paths[key].parent
        try:
            part, part_options = StylePart.load(folder / PART_JSON, folder / PART_POOLS,
                                                pq.read_table(folder / "metrics.parquet").to_pylist())
        except (OSError, ValueError, KeyError) as e:
            raise StageError(f"input 'parts': {folder}: not an evaluate_views result ({e})") from None
        if part.style != style:
            raise StageError(f"input 'parts': {folder} evaluates style {part.style!r}, not {style!r}")
        if options is not None and part_options != options:
            raise StageError(f"input 'parts': {folder} was evaluated with other options than the parts before it")
        options = part_options
        parts.append(part)
        if heat is None and any((folder / "figures").glob("*.png")):
            heat = folder / "figures"
        ctx.progress(len(parts) / (len(paths) + 1), f"{style}: collected {len(parts)} parts")
    return parts, options, heat
