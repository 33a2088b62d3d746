"""All evaluation metrics of one style: multi-view consistency of the 3D
stylisation and the 2D per-frame baseline, fidelity to palette-swapped
ground truth, content preservation, style fidelity, semantic accuracy.

Inputs are rendered view sets (:class:`fpgs_flow.evaluation.views.ViewSet`)
with the same view ids: the original scene (its depth, alpha and images
define every correspondence), the stylised scene and optionally the 2D
baseline. Results: a nested summary dict and long-format rows
(style, method, metric, view, value) for a parquet table.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from fpgs_flow.errors import UserInputError
from fpgs_flow.params import bool_field, float_field, int_item

from . import metrics as M
from fpgs_flow.semantics.labels import read_label_map

from .views import ViewSet, read_rgb_float
from .warp import Correspondence, baseline_pairs, depth_correspondence, flow_correspondence, warp_image, warp_error

ORIGINAL, FPGS, BASELINE = "original", "fpgs", "baseline2d"


#: frame offsets of the consistency pairs (i, i + k)
_Offset = int_item(ge=1, le=10_000)
_LabelId = int_item(ge=0)


class EvalOptions(BaseModel):
    model_config = ConfigDict(extra="forbid")
    alpha_min: float = float_field(0.5, ge=0, le=1, description="pixels with lower original alpha are not evaluated")
    depth_rel_tol: float = float_field(0.05, gt=0, le=10, description="relative depth tolerance of the occlusion test")
    short_offsets: list[_Offset] = Field(default_factory=lambda: [1])
    long_offsets: list[_Offset] = Field(default_factory=lambda: [3, 5])
    flow: bool = bool_field(True, description="also measure with DIS optical flow correspondences")
    flow_preset: str = "medium"
    ignore_label_ids: list[_LabelId] = Field(default_factory=list)
    heatmaps: bool = bool_field(True)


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


def consistency(
    original: ViewSet, methods: Mapping[str, ViewSet], opt: EvalOptions, figures: Path | None = None
) -> tuple[dict[str, Any], list[dict[str, Any]]]:
    """Warp error of every method on pairs of trajectory views (falling back
    to consecutive test views), per correspondence kind and baseline."""
    views = original.of_kind("trajectory")
    groups = [r["trajectory"] for r in views]
    if not views:
        views = original.of_kind("test")
        groups = [0] * len(views)
    correspondences = ["depth"] + (["flow"] if opt.flow else [])
    offsets = [("short", k) for k in opt.short_offsets] + [("long", k) for k in opt.long_offsets]
    cache: dict[int, dict[str, np.ndarray]] = {}

    def orig(i: int) -> dict[str, np.ndarray]:
        if i not in cache:
            r = views[i]
            cache[i] = {"image": original.image(r), "depth": original.depth(r), "alpha": original.alpha(r)}
        return cache[i]

    images = {m: {} for m in methods}
    by_id = {m: vs.by_id() for m, vs in methods.items()}

    def img(m: str, i: int) -> np.ndarray:
        if i not in images[m]:
            images[m][i] = methods[m].image(by_id[m][views[i]["view_id"]])
        return images[m][i]

    summary: dict[str, Any] = {}
    rows: list[dict[str, Any]] = []
    heat_done = False
    for kind, k in offsets:
        pairs = baseline_pairs(len(views), k, groups)
        for ck in correspondences:
            errs: dict[str, list[float]] = {m: [] for m in methods}
            valid = []
            for t, s in pairs:
                a, b = orig(t), orig(s)
                if ck == "depth":
                    corr = depth_correspondence(original.camera(views[t]), a["depth"], original.camera(views[s]), b["depth"],
                                                alpha_t=a["alpha"], alpha_s=b["alpha"], alpha_min=opt.alpha_min,
                                                rel_tol=opt.depth_rel_tol)
                else:
                    corr = flow_correspondence(a["image"], b["image"], alpha_t=a["alpha"], alpha_s=b["alpha"],
                                               alpha_min=opt.alpha_min, preset=opt.flow_preset)
                valid.append(corr.valid_fraction)
                for m in methods:
                    e = warp_error(img(m, t), img(m, s), corr)
                    errs[m].append(e)
                    rows.append({"method": m, "metric": f"warp_{ck}_{kind}{k}", "view_id": views[t]["view_id"],
                                 "pair": f"{views[t]['view_id']}->{views[s]['view_id']}", "value": e})
                if figures is not None and opt.heatmaps and not heat_done and kind == "long" and ck == "depth":
                    _warp_heatmaps(figures, {m: (img(m, t), img(m, s)) for m in methods}, corr)
                    heat_done = True
            key = f"{ck}_{kind}{k}"
            summary[key] = {"pairs": len(pairs), "valid_fraction": float(np.mean(valid)) if valid else 0.0,
                            **{m: _nanmean(v) for m, v in errs.items()}}
            if FPGS in errs and BASELINE in errs:
                summary[key]["ratio_fpgs_to_baseline"] = _ratio(summary[key][FPGS], summary[key][BASELINE])
    return summary, rows


def _nanmean(v: Sequence[float]) -> float:
    f = [x for x in v if np.isfinite(x)]
    return float(np.mean(f)) if f else float("nan")


def _ratio(a: float, b: float) -> float:
    return float(a / b) if np.isfinite(a) and np.isfinite(b) and b > 0 else float("nan")


def _warp_heatmaps(folder: Path, pairs: Mapping[str, tuple[np.ndarray, np.ndarray]], corr: Correspondence) -> None:
    """Per-pixel |I_t - W(I_s)| of one long-baseline pair, per method (JET, 0..0.25)."""
    import cv2

    from .views import write_rgb_png

    folder.mkdir(parents=True, exist_ok=True)
    for m, (t, s) in pairs.items():
        err = np.abs(t - warp_image(s, corr)).mean(-1)
        heat = cv2.applyColorMap((np.clip(err / 0.25, 0, 1) * 255).astype(np.uint8), cv2.COLORMAP_JET)[..., ::-1]
        heat = np.where(corr.valid[..., None], heat, 40).astype(np.float32) / 255.0
        write_rgb_png(folder / f"warp_error_{m}.png", heat)


def ground_truth_metrics(
    original: ViewSet,
    methods: Mapping[str, ViewSet],
    style: str,
    opt: EvalOptions,
    dataset_root: str | Path | None,
) -> tuple[dict[str, Any], list[dict[str, Any]]]:
    """Palette ground-truth PSNR / SSIM and content preservation (edge SSIM
    against the original render) of every test view and method."""
    rows: list[dict[str, Any]] = []
    per: dict[str, dict[str, list[float]]] = {m: {} for m in methods}
    closer = []
    by_id = {m: vs.by_id() for m, vs in methods.items()}
    tests = original.of_kind("test")
    n_gt = 0
    for r in tests:
        o = original.image(r)
        mask = original.alpha(r) >= opt.alpha_min
        gt_path = palette_ground_truth(dataset_root, style, r.get("image_path"))
        gt = _resize(read_rgb_float(gt_path), o.shape[:2]) if gt_path is not None else None
        n_gt += gt is not None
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
        if gt is not None and FPGS in vals and ORIGINAL in vals:
            closer.append(bool(vals[FPGS]["psnr_gt"] > vals[ORIGINAL]["psnr_gt"]))
    summary = {m: {k: _nanmean(v) for k, v in d.items()} for m, d in per.items()}
    summary["views"] = len(tests)
    summary["views_with_ground_truth"] = n_gt
    if closer:
        summary["fpgs_closer_to_gt_than_original"] = {"views": len(closer), "closer": int(sum(closer)),
                                                      "all": bool(all(closer))}
    return summary, rows


def style_fidelity_metrics(
    original: ViewSet,
    methods: Mapping[str, ViewSet],
    references: Sequence[Path],
    opt: EvalOptions,
    dataset_root: str | Path | None,
) -> tuple[dict[str, Any], list[dict[str, Any]]]:
    """Colour-statistics distances in Lab between each method's test renders
    (covered pixels) and the reference images, per semantic region when the
    test frames and the references have label maps."""
    if not references:
        return {"skipped": "no reference images"}, []
    refs = [read_rgb_float(p) for p in references]
    ref_label_paths = [reference_label_map(Path(p)) for p in references]
    ref_labels = None
    if all(lp is not None for lp in ref_label_paths):
        ref_labels = [_resize(read_label_map(lp), im.shape[:2], nearest=True) for lp, im in zip(ref_label_paths, refs)]
    tests = original.of_kind("test")
    masks = [original.alpha(r) >= opt.alpha_min for r in tests]
    labels = None
    if dataset_root is not None and tests and all(r.get("semantic_path") for r in tests):
        try:
            labels = [_resize(read_label_map(Path(dataset_root) / r["semantic_path"]), m.shape, nearest=True)
                      for r, m in zip(tests, masks)]
        except FileNotFoundError:
            labels = None
    by_id = {m: vs.by_id() for m, vs in methods.items()}
    summary: dict[str, Any] = {"references": [str(p) for p in references], "per_region": labels is not None and ref_labels is not None}
    rows = []
    for m, vs in methods.items():
        ims = [vs.image(by_id[m][r["view_id"]]) for r in tests]
        if not ims:
            continue
        res = M.style_fidelity(ims, refs, stylized_masks=masks, stylized_labels=labels, reference_labels=ref_labels)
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
            raise ValueError(f"{label_path}: {e}") from None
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
    """Every metric of one style (see module doc)."""
    opt = options or EvalOptions()
    report = progress or (lambda f, m: None)
    _check_same_views(original, stylized, "stylised")
    methods: dict[str, ViewSet] = {ORIGINAL: original, FPGS: stylized}
    if baseline is not None:
        _check_same_views(original, baseline, "2D baseline")
        methods[BASELINE] = baseline
    report(0.05, f"{style}: warp error")
    cons, rows_c = consistency(original, methods, opt, figures)
    report(0.6, f"{style}: test views")
    tv, rows_t = ground_truth_metrics(original, methods, style, opt, dataset_root)
    report(0.8, f"{style}: style fidelity")
    sf, rows_s = style_fidelity_metrics(original, methods, references, opt, dataset_root)
    summary = {"style": style, "consistency": cons, "test_views": tv, "style_fidelity": sf}
    rows = [{"style": style, **r} for r in rows_c + rows_t + rows_s]
    return summary, rows
