"""All evaluation metrics of one style: multi-view consistency of the 3D
stylisation and the 2D per-frame baseline, fidelity to palette-swapped
ground truth, content preservation, style fidelity, semantic accuracy.

Inputs are rendered view sets (:class:`fpgs_flow.evaluation.views.ViewSet`)
with the same view ids: the original scene (its depth, alpha and images
define every correspondence), the stylised scene and optionally the 2D
baseline. Results: a nested summary dict and long-format rows
(style, method, metric, view, value) for a parquet table.

A style's views can be evaluated in parts (every count-th consistency pair
and test view, :class:`StylePart`): the parts hold sums and pooled pixels
that add up, so :func:`summarize_style` of the parts gives the numbers of
the whole set, and no part holds more than its own views.
"""

from __future__ import annotations

import json
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from fpgs_flow.errors import UserInputError
from fpgs_flow.params import bool_field, float_field, int_item

from . import colour as C
from . import metrics as M
from fpgs_flow.semantics.labels import read_label_map

from .views import ViewSet, read_rgb_float
from .consistency import consistency, consistency_summary
from .parts import BASELINE, FPGS, ORIGINAL, WHOLE, Part, finite_sum, mean_of_sums, of_part

#: frame offsets of the consistency pairs (i, i + k)
_Offset = int_item(ge=1, le=10_000)
#: a label id (of the label maps); public for stage models that expose ``ignore_label_ids``
LabelId = int_item(ge=0)


class EvalOptions(BaseModel):
    model_config = ConfigDict(extra="forbid")
    alpha_min: float = float_field(0.5, ge=0, le=1, description="pixels with lower original alpha are not evaluated")
    depth_rel_tol: float = float_field(0.05, gt=0, le=10, description="relative depth tolerance of the occlusion test")
    short_offsets: list[_Offset] = Field(default_factory=lambda: [1])
    long_offsets: list[_Offset] = Field(default_factory=lambda: [3, 5])
    flow: bool = bool_field(True, description="also measure with DIS optical flow correspondences")
    flow_preset: str = "medium"
    ignore_label_ids: list[LabelId] = Field(default_factory=list)
    heatmaps: bool = bool_field(True)
    style_sample_pixels: int = Field(1_000_000, ge=1, le=100_000_000, strict=True,
                                     description="pixels of each method's test renders kept, spread evenly over the "
                                                 "views, for the sliced Wasserstein distances of style fidelity "
                                                 "(the mean/std distances use every pixel)")


def palette_ground_truth(dataset_root: str | Path | None, style: str, image_path: str | None) -> Path | None:
    """Palette-swapped ground truth of a test view, as the synthetic city
    writes it: ``<root>/styles/<style>/test_views/<image file name>``."""
    if dataset_root is None or image_path is None:
        return None
    p = Path(dataset_root) / "styles" / style / "test_views" / Path(image_path).name
    return p if p.is_file() else None


def reference_label_map(image: Path) -> Path | None:
    """A reference's label map: ``<stem>.labels.png`` beside it, or the
    synthetic city's ``../semantics/<name>``."""
    for cand in (image.with_name(image.stem + ".labels.png"), image.parent.parent / "semantics" / image.name):
        if cand.is_file():
            return cand
    return None


def _resize(img: np.ndarray, hw: tuple[int, int], nearest: bool = False) -> np.ndarray:
    import cv2

    if img.shape[:2] == hw:
        return img
    interp = cv2.INTER_NEAREST if nearest else (cv2.INTER_AREA if img.shape[0] > hw[0] else cv2.INTER_LINEAR)
    return cv2.resize(img, (hw[1], hw[0]), interpolation=interp)


def _check_same_views(original: ViewSet, other: ViewSet, name: str) -> None:
    missing = sorted(set(original.ids) - set(other.ids))
    if missing:
        raise UserInputError(f"{name} renders {other.folder} lack views {', '.join(missing[:5])} of the original renders "
                         "(render both with the same render parameters)")


def evaluate_test_views(
    original: ViewSet,
    methods: Mapping[str, ViewSet],
    style: str,
    opt: EvalOptions,
    dataset_root: str | Path | None,
    part: Part = WHOLE,
) -> tuple[dict[str, Any], list[dict[str, Any]], dict[str, C.LabPool]]:
    """What the test views of part ``(index, count)`` give, each view's
    images read once: palette ground-truth PSNR / SSIM and content
    preservation (edge SSIM against the original render) of every method, as
    sums over the views (:func:`ground_truth_summary`) and one row per view
    and metric; and each method's Lab pixels for style fidelity (covered
    pixels, with the frames' label maps where every test view has one):
    exact moments, and ``opt.style_sample_pixels`` pixels of the whole set
    spread evenly over its views (each view's sample seeded by its id, so
    any split into parts pools the same pixels)."""
    import zlib

    rows: list[dict[str, Any]] = []
    per: dict[str, dict[str, list[float]]] = {m: {} for m in methods}
    closer = []
    by_id = {m: vs.by_id() for m, vs in methods.items()}
    everyone = original.of_kind("test")
    tests = of_part(everyone, part)
    cap = -(-opt.style_sample_pixels // max(1, len(everyone)))
    labelled = dataset_root is not None and bool(everyone) and all(r.get("semantic_path") for r in everyone)
    pools = {m: C.LabPool() for m in methods}
    n_gt = 0
    for r in tests:
        o = original.image(r)
        mask = original.alpha(r) >= opt.alpha_min
        gt_path = palette_ground_truth(dataset_root, style, r.get("image_path"))
        gt = _resize(read_rgb_float(gt_path), o.shape[:2]) if gt_path is not None else None
        n_gt += gt is not None
        labels = _test_labels(dataset_root, r, mask.shape) if labelled else None
        seed = [0, zlib.crc32(str(r["view_id"]).encode())]
        vals: dict[str, dict[str, float]] = {}
        for m in methods:
            im = methods[m].image(by_id[m][r["view_id"]]) if m != ORIGINAL else o
            v = {}
            if m != ORIGINAL:
                v["content_edge_ssim"] = M.edge_ssim(o, im, mask)
            if gt is not None:
                v["psnr_gt"] = M.psnr(im, gt, mask)
                v["ssim_gt"] = M.ssim(im, gt, mask)
            vals[m] = v
            for name, x in v.items():
                per[m].setdefault(name, []).append(x)
                rows.append({"method": m, "metric": name, "view_id": r["view_id"], "pair": None, "value": x})
            pools[m].add(im, mask, labels, cap=cap, seed=seed)
        if gt is not None and FPGS in vals and ORIGINAL in vals:
            closer.append(bool(vals[FPGS]["psnr_gt"] > vals[ORIGINAL]["psnr_gt"]))
    sums = {"methods": {m: {k: finite_sum(v) for k, v in d.items()} for m, d in per.items()}, "views": len(tests),
            "views_with_ground_truth": n_gt, "closer": [len(closer), int(sum(closer))]}
    return sums, rows, pools


def _test_labels(dataset_root: str | Path, r: Mapping[str, Any], shape: tuple[int, int]) -> np.ndarray | None:
    """A test view's label map at the render's size (None where its file is missing)."""
    try:
        return _resize(read_label_map(Path(dataset_root) / r["semantic_path"]), shape, nearest=True)
    except FileNotFoundError:
        return None


def ground_truth_summary(parts: Sequence[Mapping[str, Any]]) -> dict[str, Any]:
    """The test-view summary of the parts' :func:`evaluate_test_views` sums."""
    summary: dict[str, Any] = {}
    for m in (parts[0]["methods"] if parts else {}):
        names = list(dict.fromkeys(k for p in parts for k in p["methods"][m]))
        summary[m] = {k: mean_of_sums([p["methods"][m][k] for p in parts if k in p["methods"][m]]) for k in names}
    summary["views"] = sum(p["views"] for p in parts)
    summary["views_with_ground_truth"] = sum(p["views_with_ground_truth"] for p in parts)
    views, closer = sum(p["closer"][0] for p in parts), sum(p["closer"][1] for p in parts)
    if views:
        summary["fpgs_closer_to_gt_than_original"] = {"views": views, "closer": closer, "all": closer == views}
    return summary


def style_fidelity_summary(
    pools: Mapping[str, C.LabPool], references: Sequence[Path]
) -> tuple[dict[str, Any], list[dict[str, Any]]]:
    """Colour-statistics distances in Lab between each method's pooled test
    renders (:func:`evaluate_test_views`' pools, merged over the parts) and the
    reference images, per semantic region when the test frames and the
    references have label maps."""
    if not references:
        return {"skipped": "no reference images"}, []
    ref_pool = C.LabPool()
    for p in references:
        im = read_rgb_float(p)
        lp = reference_label_map(Path(p))
        ref_pool.add(im, None, None if lp is None else _resize(read_label_map(lp), im.shape[:2], nearest=True))
    summary: dict[str, Any] = {"references": [str(p) for p in references],
                               "per_region": ref_pool.labelled and any(p.labelled and not p.empty for p in pools.values())}
    rows = []
    for m, pool in pools.items():
        if pool.empty:
            continue
        res = C.style_fidelity_of_pools(pool, ref_pool)
        summary[m] = res
        for name in ("swd_lab", "meanstd_lab", "region_swd_lab"):
            if name in res:
                rows.append({"method": m, "metric": name, "view_id": None, "pair": None, "value": res[name]})
    return summary, rows


def semantic_confusion_views(
    original: ViewSet,
    decode: Callable[[np.ndarray], np.ndarray],
    class_keys: np.ndarray,
    opt: EvalOptions,
    dataset_root: str | Path | None,
    progress: Callable[[float, str], None] | None = None,
) -> tuple[np.ndarray, list[dict[str, Any]], int]:
    """The lifted semantic field's class confusion over the test views:
    rendered latents, decoded (``decode``: (P, d) -> (P, D)), classified by
    the nearest class key (dot product with ``class_keys`` (K, D), the
    ``labels`` encoder's embeddings), counted against the frames' label maps
    (:func:`~fpgs_flow.evaluation.metrics.label_confusion`, K ids). Returns
    (counts, one accuracy row per view, views counted); counts of view parts
    add up to those of the whole set, one view held at a time."""
    from .baseline2d import normalize_rendered_features

    tests = [r for r in original.of_kind("test") if r.get("latents") and r.get("semantic_path")]
    n_ids = len(class_keys)
    total = np.zeros((n_ids, n_ids), np.int64)
    if dataset_root is None:
        return total, [], 0
    rows = []
    for i, r in enumerate(tests):
        alpha = original.alpha(r)
        lat = normalize_rendered_features(original.latents(r), alpha)
        h, w = alpha.shape
        feats = decode(lat.reshape(h * w, -1))
        pred = np.argmax(feats @ class_keys.T, axis=1).reshape(h, w)
        label_path = Path(dataset_root) / r["semantic_path"]
        gt = _resize(read_label_map(label_path), (h, w), nearest=True)
        try:
            conf = M.label_confusion(pred, gt, alpha >= opt.alpha_min, opt.ignore_label_ids, n_ids)
        except ValueError as e:
            raise UserInputError(f"{label_path}: {e}") from None
        total += conf
        rows.append({"method": FPGS, "metric": "semantic_pixel_accuracy", "view_id": r["view_id"], "pair": None,
                     "value": M.scores_from_confusion(conf)["pixel_accuracy"]})
        if progress is not None:
            progress((i + 1) / len(tests), f"semantic accuracy: view {i + 1}/{len(tests)}")
    return total, rows, len(tests)


def semantic_scores(confusion: np.ndarray, views: int) -> dict[str, Any]:
    """The JSON summary of a semantic confusion (pixel accuracy, mIoU, IoU per
    class id) of ``views`` views, e.g. :func:`semantic_confusion_views`' or
    the sum of those of a view set's parts."""
    if views == 0:
        return {"skipped": "no test views with rendered latents and label maps"}
    total = M.scores_from_confusion(confusion)
    total["views"] = views
    total["iou"] = {str(k): v for k, v in total["iou"].items()}
    return total


def _methods(original: ViewSet, stylized: ViewSet, baseline: ViewSet | None) -> dict[str, ViewSet]:
    _check_same_views(original, stylized, "stylised")
    methods: dict[str, ViewSet] = {ORIGINAL: original, FPGS: stylized}
    if baseline is not None:
        _check_same_views(original, baseline, "2D baseline")
        methods[BASELINE] = baseline
    return methods


@dataclass
class StylePart:
    """One part of a style's evaluation (every count-th pair and test view):
    sums and pools that add up over the parts, and the part's rows."""

    style: str
    consistency: dict[str, Any]
    test_views: dict[str, Any]
    pools: dict[str, C.LabPool]
    rows: list[dict[str, Any]]

    def save(self, json_path: Path, pools_path: Path, options: dict[str, Any]) -> None:
        """The sums and the ``options`` they were made with as JSON, the pools
        as one ``.npz`` (``method/array``); the rows are the caller's (a table)."""
        json_path.write_text(json.dumps({"schema_version": 1, "style": self.style, "options": options,
                                         "consistency": self.consistency, "test_views": self.test_views,
                                         "methods": list(self.pools)}, indent=1))
        with open(pools_path, "wb") as f:
            np.savez(f, **{f"{m}/{k}": v for m, p in self.pools.items() for k, v in p.to_arrays().items()})

    @classmethod
    def load(cls, json_path: Path, pools_path: Path, rows: list[dict[str, Any]]) -> tuple[StylePart, dict[str, Any]]:
        """A part :meth:`save` wrote, with its rows, and its options."""
        d = json.loads(Path(json_path).read_text())
        with np.load(pools_path) as z:
            pools = {m: C.LabPool.from_arrays({k.split("/", 1)[1]: z[k] for k in z.files if k.split("/", 1)[0] == m})
                     for m in d["methods"]}
        return cls(d["style"], d["consistency"], d["test_views"], pools, rows), d["options"]


def evaluate_style_part(
    style: str,
    original: ViewSet,
    stylized: ViewSet,
    baseline: ViewSet | None = None,
    *,
    part: Part = WHOLE,
    dataset_root: str | Path | None = None,
    options: EvalOptions | None = None,
    figures: Path | None = None,
    progress: Callable[[float, str], None] | None = None,
) -> StylePart:
    """Part ``(index, count)`` of one style's metrics (see module doc):
    :func:`summarize_style` of all parts is the whole set's evaluation."""
    opt = options or EvalOptions()
    report = progress or (lambda f, m: None)
    methods = _methods(original, stylized, baseline)
    report(0.05, f"{style}: warp error")
    cons, rows_c = consistency(original, methods, opt, figures, part)
    report(0.6, f"{style}: test views")
    tv, rows_t, pools = evaluate_test_views(original, methods, style, opt, dataset_root, part)
    return StylePart(style, cons, tv, pools, [{"style": style, **r} for r in rows_c + rows_t])


def summarize_style(parts: Sequence[StylePart], references: Sequence[Path] = ()) -> tuple[dict[str, Any], list[dict[str, Any]]]:
    """The summary and rows of one style from all its parts."""
    if not parts or len({p.style for p in parts}) != 1:
        raise ValueError("summarize_style needs the parts of one style")
    style = parts[0].style
    pools = {m: C.LabPool.merged([p.pools[m] for p in parts]) for m in parts[0].pools}
    sf, rows_s = style_fidelity_summary(pools, references)
    summary = {"style": style, "consistency": consistency_summary([p.consistency for p in parts]),
               "test_views": ground_truth_summary([p.test_views for p in parts]), "style_fidelity": sf}
    return summary, [r for p in parts for r in p.rows] + [{"style": style, **r} for r in rows_s]


def evaluate_style(
    style: str,
    original: ViewSet,
    stylized: ViewSet,
    baseline: ViewSet | None = None,
    *,
    references: Sequence[Path] = (),
    dataset_root: str | Path | None = None,
    options: EvalOptions | None = None,
    figures: Path | None = None,
    progress: Callable[[float, str], None] | None = None,
) -> tuple[dict[str, Any], list[dict[str, Any]]]:
    """Every metric of one style (see module doc), the views as one part."""
    part = evaluate_style_part(style, original, stylized, baseline, dataset_root=dataset_root, options=options,
                               figures=figures, progress=progress)
    return summarize_style([part], references)
