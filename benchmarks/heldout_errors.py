"""Where a scene's held-out error lives: the test renders of a ``render``
artifact against a synthetic town's images, their squared error pooled by
coverage (the render's alpha) and by true class (the town's label maps).

For each group: its share of the pixels, its share of the squared error and
its PSNR, so a gap to a PSNR target can be put on what causes it (holes the
training views leave, a class, the sky). Prints one JSON object.

    python benchmarks/heldout_errors.py --render workspace/city_large/artifacts/render_original/_/<key> \\
        --dataset workspace/datasets/city_large
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np

#: alpha bins: a hole, partly covered, covered
ALPHA_BINS = ((0.0, 0.5), (0.5, 0.95), (0.95, 1.01))


def _psnr(se: float, n: int) -> float | None:
    return round(float(10 * np.log10(n / se)), 2) if n and se > 0 else None


def breakdown(render: Path, dataset: Path) -> dict:
    from fpgs_flow.data.labels import SKY
    from fpgs_flow.evaluation.views import ViewSet, read_rgb_float
    from fpgs_flow.semantics.labels import read_label_map

    vs = ViewSet.open(render)
    tests = vs.of_kind("test")
    if not tests:
        raise SystemExit(f"{render}: no test views")
    groups: dict[str, list[float]] = {}

    def add(name: str, se: np.ndarray, mask: np.ndarray) -> None:
        g = groups.setdefault(name, [0.0, 0])
        g[0] += float(se[mask].sum())
        g[1] += int(mask.sum())

    for r in tests:
        se = ((vs.image(r) - read_rgb_float(dataset / r["image_path"])) ** 2).mean(-1)
        alpha = vs.alpha(r)
        labels = read_label_map(dataset / r["semantic_path"])
        if labels.shape != alpha.shape:
            raise SystemExit(f"{dataset / r['semantic_path']}: {labels.shape} labels for a {alpha.shape} render "
                             "(render the test views at scale 1)")
        add("all", se, np.ones_like(alpha, bool))
        for lo, hi in ALPHA_BINS:
            for part, where in (("sky", labels == SKY), ("surface", labels != SKY)):
                add(f"{part}, alpha {lo:g}-{min(hi, 1):g}", se, where & (alpha >= lo) & (alpha < hi))
        for c in np.unique(labels):
            add(f"class {int(c)}", se, labels == c)
            add(f"class {int(c)}, alpha < 0.95", se, (labels == c) & (alpha < 0.95))
    total_se, total_n = groups["all"]
    return {"render": str(render), "test_views": len(tests), "pooled_psnr": _psnr(total_se, total_n),
            "groups": {k: {"pixel_share": round(n / total_n, 4), "error_share": round(se / total_se, 4),
                           "psnr": _psnr(se, n)} for k, (se, n) in groups.items() if n}}


def main(argv: list[str] | None = None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--render", type=Path, required=True, help="a render artifact (views/ and views.parquet)")
    ap.add_argument("--dataset", type=Path, required=True, help="the synthetic town it renders")
    a = ap.parse_args(argv)
    out = breakdown(a.render, a.dataset)
    print(json.dumps(out, indent=1))
    return out


if __name__ == "__main__":
    main()
