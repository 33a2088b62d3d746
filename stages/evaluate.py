"""Stage ``evaluate``: every metric, per style, or all styles at once when
run unpartitioned; and the helpers the stages reading its renders share
(``style_items``, ``rebased_info``, ``scene_autoencoder``)."""

from __future__ import annotations

import json
from pathlib import Path
from collections.abc import Callable
from typing import TYPE_CHECKING, Literal

from fpgs_flow.engine import Input, StageContext, StageError, StageParams, stage
from fpgs_flow.params import config_from
from fpgs_flow.recorded_paths import rebased
from fpgs_flow.evaluation.evaluate import EvalOptions

from ._kinds import context_dataset_root

if TYPE_CHECKING:
    from fpgs_flow.evaluation.views import ViewSet
    from fpgs_flow.semantics.autoencoder import SemanticAutoencoder



def scene_autoencoder(ctx: StageContext) -> SemanticAutoencoder | None:
    """The scene's autoencoder from the ``autoencoder`` input, in eval mode (None: not connected)."""
    from fpgs_flow.errors import UserInputError

    try:
        ae = ctx.load_one("autoencoder")
        return None if ae is None else ae.model()
    except (UserInputError, FileNotFoundError) as e:
        raise StageError(f"input 'autoencoder': {e}") from None


class EvaluateParams(EvalOptions):
    model_config = EvalOptions.model_config
    #: semantic accuracy needs class keys: only the ``labels`` encoder has them
    semantic_encoder: Literal["labels", "other"] = "labels"


def style_items(ctx: StageContext, name: str) -> dict[str, ViewSet]:
    """style name -> upstream views, from a style partition or a dict over styles."""
    items = ctx.load_by(name, "style")
    if "" in items:
        raise StageError(f"input {name!r}: one artifact but no style partition; run evaluate per style or give "
                         "stylised renders of every style")
    return items


def style_references(ctx: StageContext, style: str, root: str | None) -> list[Path]:
    """The reference images of ``style``: its partition's files, else the synthetic dataset's ``styles/<style>/images``."""
    files = list(ctx.partition_files.get("style", [])) if ctx.partition.get("style") == style else []
    if not files and root is not None:
        folder = Path(root) / "styles" / style / "images"
        if folder.is_dir():
            files = sorted(p for p in folder.iterdir() if p.suffix.lower() in (".png", ".jpg", ".jpeg"))
    return [Path(f) for f in files if not str(f).endswith(".labels.png")]


def style_dataset_files(dataset, partition, *, references: bool = False) -> dict[str, Path | None]:
    """The files of the dataset's ``styles/`` folder an evaluation reads, by
    their place in the dataset (``dataset:styles/sunset/test_views/x.png``):
    the palette ground truth of the partition's style (of every style without
    one) and, with ``references`` and no style partition, the references
    :func:`style_references` falls back to and their label maps. Part of the
    key: a replaced ground truth evaluates again."""
    root = (dataset or {}).get("root")
    folder = Path(root) / "styles" if root else None
    if folder is None or not folder.is_dir():
        return {}
    styles = [partition["style"]] if "style" in partition else sorted(d.name for d in folder.iterdir() if d.is_dir())
    subdirs = ["test_views"] + (["images", "semantics"] if references and "style" not in partition else [])
    files = sorted(f for s in styles for d in subdirs if (folder / s / d).is_dir() for f in (folder / s / d).iterdir()
                   if f.is_file())
    return {f"dataset:{f.relative_to(root).as_posix()}": f for f in files}


def reference_label_maps(image: Path) -> list[Path]:
    """Where an evaluation looks for a reference's label map
    (fpgs_flow.evaluation.evaluate.reference_label_map), present or not."""
    return [image.with_name(image.stem + ".labels.png"), image.parent.parent / "semantics" / image.name]


def _evaluate_files(params: StageParams, dataset, partition) -> dict[str, Path | None]:
    return style_dataset_files(dataset, partition, references=True)


@stage(
    "evaluate",
    version="3",  # 3: style references recorded against the project folder
    params=EvaluateParams,
    inputs={"original": "views", "stylized": "views", "baseline": Input("views", required=False),
            "autoencoder": Input("autoencoder", required=False)},
    outputs={"metrics.json": "evaluation", "metrics.parquet": "file", "figures": "figures"},
    partitioning=("style", "none"),
    external_inputs=_evaluate_files,
    companions=reference_label_maps,
)
def evaluate(ctx: StageContext[EvaluateParams]) -> None:
    """Warp error (3D vs 2D baseline), palette ground truth, content, style fidelity, semantics."""
    from fpgs_flow.evaluation.evaluate import evaluate_style

    p = ctx.params
    opt = config_from(p, EvalOptions)
    original = ctx.load_one("original")
    stylized = style_items(ctx, "stylized")
    baseline = style_items(ctx, "baseline")
    if not stylized:
        raise StageError("input 'stylized': no stylised renders")
    root = original.dataset_root(context_dataset_root(ctx))
    figures = ctx.output("figures")
    figures.mkdir(parents=True)
    summaries, rows = {}, []
    for i, (style, sv) in enumerate(sorted(stylized.items())):
        try:
            summaries[style], style_rows = evaluate_style(
                style, original, sv, baseline.get(style), references=style_references(ctx, style, root),
                dataset_root=root, options=opt, figures=figures / style,
                progress=lambda f, m, i=i: ctx.progress((i + f) / (len(stylized) + 1), m))
        except (FileNotFoundError, ValueError) as e:
            raise StageError(f"style {style!r}: {e}") from None
        rows += style_rows
    semantic, sem_rows = _semantic_accuracy(
        ctx, original, p, root, lambda f, m: ctx.progress((len(stylized) + f) / (len(stylized) + 1), m))
    write_evaluation(ctx, opt, original, stylized, summaries, rows + sem_rows, semantic)


def write_evaluation(ctx: StageContext, opt: EvalOptions, original: ViewSet, stylized: dict[str, ViewSet],
                     summaries: dict[str, dict], rows: list[dict], semantic: dict) -> None:
    """metrics.json (every style's summary, the options, the renders' facts,
    the semantic accuracy) and metrics.parquet (the rows) of an evaluation."""
    import math

    # the renders' recorded paths, relative to this artifact folder (metrics.json's)
    result: dict = {"schema_version": 1, "styles": {}, "options": opt.model_dump(mode="json"),
                    "renders": {"original": rebased_info(original, ctx.out_dir),
                                "stylized": {s: rebased_info(v, ctx.out_dir) for s, v in stylized.items()}}}
    for style, summary in summaries.items():
        fidelity = summary.get("style_fidelity") or {}
        if "references" in fidelity:  # style images: against the project (ctx.paths), as the key names them
            fidelity["references"] = [ctx.paths.record(f, ctx.out_dir) for f in fidelity["references"]]
        result["styles"][style] = summary
    result["semantic_accuracy"] = semantic
    ctx.save("metrics.json", _finite(result))
    _write_rows(rows, ctx.output("metrics.parquet"))
    facts = {}
    for style, s in result["styles"].items():
        for key, c in s["consistency"].items():
            if "ratio_fpgs_to_baseline" in c and not math.isnan(c["ratio_fpgs_to_baseline"]):
                facts[f"{style}.{key}.ratio"] = round(c["ratio_fpgs_to_baseline"], 4)
    ctx.record(styles=sorted(result["styles"]), **facts)


def _semantic_confusion(ctx: StageContext, original: ViewSet, p: StageParams, root,
                        progress: Callable[[float, str], None]):
    """The class confusion of the original render's decoded latents over its
    test views, their rows and count (None without the autoencoder input or
    the labels encoder's class keys). ``p``: EvaluateParams or evaluate_semantics' own."""
    if ctx.inputs.get("autoencoder") is None or p.semantic_encoder != "labels":
        return None
    import torch

    from fpgs_flow.evaluation.evaluate import semantic_confusion_views
    from fpgs_flow.semantics.labels import class_embedding_table

    ae = scene_autoencoder(ctx)

    def decode(z):
        with torch.no_grad():
            return ae.decode(torch.from_numpy(z)).numpy()

    confusion, rows, views = semantic_confusion_views(original, decode, class_embedding_table(),
                                                      config_from(p, EvalOptions), root, progress=progress)
    return confusion, [{"style": None, **r} for r in rows], views


def _semantic_accuracy(ctx: StageContext, original: ViewSet, p: EvaluateParams, root,
                       progress: Callable[[float, str], None]) -> tuple[dict, list[dict]]:
    """Semantic accuracy of the original render's decoded latents (skipped
    without the autoencoder input or the labels encoder's class keys)."""
    from fpgs_flow.evaluation.evaluate import semantic_scores

    got = _semantic_confusion(ctx, original, p, root, progress)
    if got is None:
        return {"skipped": "needs the scene autoencoder and the labels encoder"}, []
    confusion, rows, views = got
    return semantic_scores(confusion, views), rows


def _write_rows(rows: list[dict], path: Path) -> None:
    import pyarrow as pa
    import pyarrow.parquet as pq

    table = pa.Table.from_pylist(
        [{k: r.get(k) for k in ("style", "method", "metric", "view_id", "pair")} | {"value": float(r["value"])} for r in rows],
        schema=pa.schema([("style", pa.string()), ("method", pa.string()), ("metric", pa.string()),
                          ("view_id", pa.string()), ("pair", pa.string()), ("value", pa.float64())]))
    pq.write_table(table, path)


#: the paths a views folder's ``_info.json`` records, relative to that folder
RECORDED_PATHS = ("dataset_root", "store")


def _rebase_recorded(info: dict, old: Path, new: Path) -> dict:
    """``info`` with its :data:`RECORDED_PATHS`, relative to ``old``, made relative to ``new`` (in place)."""
    for key in RECORDED_PATHS:
        if info.get(key):
            info[key] = rebased(info[key], old, new)
    return info


def rebased_info(views: ViewSet, folder: Path) -> dict:
    """A views folder's ``_info.json`` facts with its recorded paths (dataset
    root, store) re-expressed relative to ``folder``, where they are copied."""
    return _rebase_recorded(dict(views.info), views.folder, folder)


def rebase_metrics(metrics: dict, old: Path, new: Path) -> dict:
    """An evaluation's metrics with its recorded paths (the renders' dataset
    root and store, the style references), relative to ``old`` (the folder
    of its metrics.json), re-expressed relative to ``new`` (the report's)."""
    out = json.loads(json.dumps(metrics))  # a deep copy of plain JSON
    renders = out.get("renders") or {}
    for info in [renders.get("original") or {}, *(renders.get("stylized") or {}).values()]:
        _rebase_recorded(info, old, new)
    for summary in (out.get("styles") or {}).values():
        fidelity = summary.get("style_fidelity") or {}
        if "references" in fidelity:
            fidelity["references"] = [rebased(r, old, new) for r in fidelity["references"]]
    return out


def _finite(x):
    """JSON without NaN/inf (they become null), so browsers and jq read it."""
    import math

    if isinstance(x, dict):
        return {str(k): _finite(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_finite(v) for v in x]
    if isinstance(x, float) and (math.isnan(x) or math.isinf(x)):
        return None
    return x
