"""Multi-view consistency: the warp error of every method on pairs of
views, correspondences from the original scene's renders (depth and poses,
or optical flow), for part ``(index, count)`` of each baseline's pairs."""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from .parts import BASELINE, FPGS, WHOLE, Part, finite_sum, mean_of_sums, of_part
from .views import ViewSet
from .warp import Correspondence, baseline_pairs, depth_correspondence, flow_correspondence, warp_error, warp_image

if TYPE_CHECKING:
    from .evaluate import EvalOptions


def consistency(
    original: ViewSet, methods: Mapping[str, ViewSet], opt: EvalOptions, figures: Path | None = None,
    part: Part = WHOLE,
) -> tuple[dict[str, Any], list[dict[str, Any]]]:
    """Warp error of every method on pairs of trajectory views (falling back
    to consecutive test views), per correspondence kind and baseline: for
    part ``(index, count)`` of each baseline's pairs, as sums that add up
    over the parts (:func:`consistency_summary`), and one row per pair."""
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

    sums: dict[str, Any] = {}
    rows: list[dict[str, Any]] = []
    heat_done = False
    for kind, k in offsets:
        pairs = of_part(baseline_pairs(len(views), k, groups), part)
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
                # the first long depth pair of the whole set is part 0's first
                if figures is not None and opt.heatmaps and not heat_done and kind == "long" and ck == "depth":
                    _warp_heatmaps(figures, {m: (img(m, t), img(m, s)) for m in methods}, corr)
                    heat_done = True
            sums[f"{ck}_{kind}{k}"] = {"pairs": len(pairs), "valid": float(np.sum(valid)),
                                       "methods": {m: finite_sum(v) for m, v in errs.items()}}
    return sums, rows


def consistency_summary(parts: Sequence[Mapping[str, Any]]) -> dict[str, Any]:
    """The warp-error summary of the parts' :func:`consistency` sums: per
    key, the pairs, their mean valid fraction, each method's mean error."""
    summary: dict[str, Any] = {}
    for key in (parts[0] if parts else {}):
        pairs = sum(p[key]["pairs"] for p in parts)
        methods = parts[0][key]["methods"]
        summary[key] = {"pairs": pairs, "valid_fraction": float(sum(p[key]["valid"] for p in parts) / pairs) if pairs else 0.0,
                        **{m: mean_of_sums([p[key]["methods"][m] for p in parts]) for m in methods}}
        if FPGS in methods and BASELINE in methods:
            summary[key]["ratio_fpgs_to_baseline"] = _ratio(summary[key][FPGS], summary[key][BASELINE])
    return summary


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
