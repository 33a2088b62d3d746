"""Semantic matching versus one global style code (`semantic: off`) on the
palette ground truth of the synthetic city, from a finished run of the
default pipeline.

Re-stylises the lifted scene of that run with each style's dictionary but
with semantics off, renders the test views of the original, the semantic and
the semantic-off stores in the same way, and prints PSNR to the
palette-swapped ground truth per style.

    python benchmarks/bench_semantic_ablation.py --workspace workspace/run --dataset workspace/datasets/sample_city
"""

from __future__ import annotations

import argparse
import glob
import json
import tempfile
from pathlib import Path

import cv2
import numpy as np
import pyarrow.parquet as pq
import torch


def one(pattern: str) -> str:
    found = sorted(glob.glob(pattern))
    if not found:
        raise SystemExit(f"nothing matches {pattern}: run the default pipeline first")
    return found[-1]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--workspace", type=Path, default=Path("workspace/run"))
    ap.add_argument("--dataset", type=Path, default=Path("workspace/datasets/sample_city"))
    ap.add_argument("--styles", default="sunset,winter,night")
    args = ap.parse_args()

    from fpgs_flow.gaussians.camera import Camera
    from fpgs_flow.gaussians.render import render
    from fpgs_flow.gaussians.store import GaussianStore, GaussianTensors
    from fpgs_flow.style.dictionary import StyleDictionary
    from fpgs_flow.style.networks import load_style_nets
    from fpgs_flow.style.stylize import StylizeOptions, stylize_store

    torch.set_num_threads(1)  # the numba render kernels use the cores
    art = args.workspace / "artifacts"
    frames = pq.read_table(one(str(art / "ingest/_/*/manifest/frames.parquet"))).to_pylist()
    test = [r for r in frames if r["split"] == "test"]
    lifted = GaussianStore.open(one(str(art / "lift/_/*/store")))
    nets, _ = load_style_nets(allow_download=False)

    def psnrs(store: GaussianStore, style: str) -> list[float]:
        g = GaussianTensors.from_store(store)
        out = []
        for r in test:
            gt_path = args.dataset / "styles" / style / "test_views" / f"view_{int(r['frame_index']):04d}.png"
            gt = cv2.imread(str(gt_path))[..., ::-1] / 255.0
            with torch.no_grad():
                img = render(g, Camera.from_row(r)).rgb.clamp(0, 1).numpy()
            out.append(float(10 * np.log10(1.0 / np.mean((img - gt) ** 2))))
        return out

    result: dict = {}
    with tempfile.TemporaryDirectory() as tmp:
        for style in args.styles.split(","):
            d = StyleDictionary.load(one(str(art / f"dictionary/style={style}/*/dictionary")))
            semantic = GaussianStore.open(one(str(art / f"stylize/style={style}/*/store")))
            with torch.no_grad():
                off, _ = stylize_store(lifted, Path(tmp) / style, d, nets, options=StylizeOptions(semantic=False))
            o, s, g = psnrs(lifted, style), psnrs(semantic, style), psnrs(off, style)
            result[style] = {
                "psnr_original": round(float(np.mean(o)), 3), "psnr_semantic": round(float(np.mean(s)), 3),
                "psnr_semantic_off": round(float(np.mean(g)), 3),
                "views_semantic_beats_off": int(sum(a > b for a, b in zip(s, g))), "views": len(s),
            }
    print(json.dumps(result, indent=1))


if __name__ == "__main__":
    main()
