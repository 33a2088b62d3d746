"""Stages ``evaluate_semantics`` (the lifted field's semantic accuracy, once
for every style; partitioned by ``chunk``, one part of a render's views) and
``collect_semantics`` (the parts' class confusions added up: exactly the
numbers of the whole view set)."""

from __future__ import annotations

import json

from typing import Literal

from fpgs_flow.engine import StageContext, StageError, StageParams, stage
from fpgs_flow.evaluation.evaluate import EvalOptions, LabelId
from fpgs_flow.params import shared

from ._kinds import context_dataset_root
from .evaluate import EvaluateParams, _finite, _semantic_confusion, _write_rows


class SemanticsParams(StageParams):
    """The knobs the semantic accuracy depends on (evaluate's others would
    only move this stage's cache key)."""

    alpha_min: float = shared(EvalOptions, "alpha_min")
    ignore_label_ids: list[LabelId] = shared(EvalOptions, "ignore_label_ids")
    semantic_encoder: Literal["labels", "other"] = shared(EvaluateParams, "semantic_encoder")


@stage(
    "evaluate_semantics",
    version="3",
    params=SemanticsParams,
    inputs={"original": "views", "autoencoder": "autoencoder"},
    outputs={"metrics.json": "evaluation", "metrics.parquet": "file", "confusion.npy": "file"},
    partitioning=("none", "chunk"),
)
def evaluate_semantics(ctx: StageContext[SemanticsParams]) -> None:
    """The semantic accuracy of the lifted field alone: it depends on the
    original render, not on a style, so a pipeline of many styles computes it
    once here (the report's ``semantics`` input) instead of in every style's
    evaluate (leave evaluate's ``autoencoder`` unconnected). Partitioned by
    ``chunk`` (on a render's chunks), the parts run in parallel and
    ``collect_semantics`` adds up their class confusions."""
    p = ctx.params
    original = ctx.load_one("original")
    if p.semantic_encoder != "labels":
        raise StageError("evaluate_semantics needs the labels encoder's class keys (semantic_encoder: labels)")
    root = original.dataset_root(context_dataset_root(ctx))
    confusion, rows, views = _semantic_confusion(ctx, original, p, root, ctx.progress)
    _write_semantics(ctx, p.model_dump(mode="json"), confusion, rows, views)


def _write_semantics(ctx: StageContext, options: dict, confusion, rows: list[dict], views: int) -> None:
    import numpy as np

    from fpgs_flow.evaluation.evaluate import semantic_scores

    sem = semantic_scores(confusion, views)
    result = {"schema_version": 1, "styles": {}, "semantic_accuracy": sem, "options": options}
    ctx.save("metrics.json", _finite(result))
    _write_rows(rows, ctx.output("metrics.parquet"))
    np.save(ctx.output("confusion.npy"), confusion)
    ctx.record(views=views, **{k: round(v, 4) for k, v in sem.items()
                               if k in ("pixel_accuracy", "miou") and isinstance(v, float)})


@stage(
    "collect_semantics",
    version="1",
    inputs={"parts": "evaluation"},
    outputs={"metrics.json": "evaluation", "metrics.parquet": "file", "confusion.npy": "file"},
    partitioning=("none",),
)
def collect_semantics(ctx: StageContext) -> None:
    """The semantic accuracy of every part of a chunked ``evaluate_semantics``
    at once: their class confusions added up (exactly the unchunked numbers),
    their rows joined in chunk order (the parts' options must agree)."""
    import numpy as np
    import pyarrow as pa
    import pyarrow.parquet as pq

    parts = ctx.inputs_by("parts", "chunk")
    if not parts:
        raise StageError("input 'parts': no evaluate_semantics parts")
    confusion, tables, views, options = None, [], 0, None
    for key in sorted(parts):  # chunk values (c000of008 ...) sort in chunk order
        folder = parts[key] if parts[key].is_dir() else parts[key].parent
        try:
            part = np.load(folder / "confusion.npy")
            tables.append(pq.read_table(folder / "metrics.parquet"))
            metrics = json.loads((folder / "metrics.json").read_text())
            sem, part_options = metrics["semantic_accuracy"], metrics["options"]
        except (OSError, ValueError, KeyError) as e:
            raise StageError(f"input 'parts': {folder}: not an evaluate_semantics result ({e})") from None
        if options is not None and part_options != options:
            raise StageError(f"input 'parts': {folder} was evaluated with other options than the parts before it")
        options = part_options
        if confusion is not None and part.shape != confusion.shape:
            raise StageError(f"input 'parts': {folder}/confusion.npy is {part.shape}, the others {confusion.shape}")
        confusion = part if confusion is None else confusion + part
        views += int(sem.get("views", 0))
    rows = pa.concat_tables(tables).to_pylist()
    _write_semantics(ctx, options, confusion, rows, views)
