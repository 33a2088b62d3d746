"""Semantic matching versus one global style code (`semantic: off`) on the
palette ground truth of the synthetic city, from a finished run of the
default pipeline.

Re-stylises the lifted scene of that run with each style's dictionary three
ways: semantic matching with the official global content statistics,
semantic matching with per-row matched content statistics
(``content_stats: matched``), and one global style code (``semantic: off``);
renders the test views of the original and of each result in the same way
and prints PSNR to the palette-swapped ground truth per style, per view and,
from the test views' label maps, per semantic class.

    python benchmarks/bench_semantic_ablation.py --workspace workspace/run --dataset workspace/datasets/sample_city
"""

from __future__ import annotations

import argparse
import json
import tempfile
from collections.abc import Callable
from pathlib import Path

import cv2
import numpy as np
import pyarrow.parquet as pq
import torch


def latest_run_artifacts(workspace: Path) -> Callable[[str, str, str], Path]:
    """artifact(stage, partition_label, sub) of the workspace's latest run
    (its run record names each task's key, so older artifacts are ignored)."""
    runs = sorted((workspace / "runs").glob("2*.json"))
    if not runs:
        raise SystemExit(f"no run record in {workspace / 'runs'}: run the default pipeline first")
    tasks = json.loads(runs[-1].read_text())["tasks"]

    def artifact(stage: str, label: str = "_", sub: str = "") -> Path:
        name = f"{stage}[{label}]"
        if name not in tasks or tasks[name].get("status") not in ("executed", "cached"):
            raise SystemExit(f"{runs[-1]}: no finished task {name}")
        return workspace / "artifacts" / stage / label / tasks[name]["key"] / sub

    return artifact


def label_map(dataset: Path, row: dict) -> np.ndarray | None:
    """The test view's class-id map (``semantics/view_NNNN.png``), or None when the dataset has none."""
    from fpgs_flow.semantics.labels import read_label_map

    path = dataset / "semantics" / f"view_{int(row['frame_index']):04d}.png"
    return read_label_map(path) if path.is_file() else None


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--workspace", type=Path, default=Path("workspace/run"))
    ap.add_argument("--dataset", type=Path, default=Path("workspace/datasets/sample_city"))
    ap.add_argument("--styles", default="sunset,winter,night")
    args = ap.parse_args()

    from fpgs_flow.gaussians.camera import Camera
    from fpgs_flow.gaussians.render import render
    from fpgs_flow.gaussians.store import GaussianStore
    from fpgs_flow.gaussians.tensors import GaussianTensors
    from fpgs_flow.style.dictionary import StyleDictionary
    from fpgs_flow.style.networks import load_style_nets
    from fpgs_flow.style.options import StylizeOptions
    from fpgs_flow.style.transfer import stylize_store

    torch.set_num_threads(1)  # the numba render kernels use the cores
    art = latest_run_artifacts(args.workspace)
    frames = pq.read_table(art("ingest", "_", "manifest/frames.parquet")).to_pylist()
    test = [r for r in frames if r["split"] == "test"]
    lifted = GaussianStore.open(art("lift", "_", "store"))
    nets, _ = load_style_nets(allow_download=False)

    labels = [label_map(args.dataset, r) for r in test]

    def psnrs(store: GaussianStore, style: str, per_class: dict | None = None) -> list[float]:
        """PSNR per test view; ``per_class`` (class id -> [squared error, pixels]) is filled from the label maps."""
        g = GaussianTensors.from_store(store)
        out = []
        for r, lab in zip(test, labels):
            gt_path = args.dataset / "styles" / style / "test_views" / f"view_{int(r['frame_index']):04d}.png"
            gt = cv2.imread(str(gt_path))[..., ::-1] / 255.0
            with torch.no_grad():
                img = render(g, Camera.from_row(r)).rgb.clamp(0, 1).numpy()
            err = ((img - gt) ** 2).mean(-1)
            out.append(float(10 * np.log10(1.0 / err.mean())))
            if per_class is not None and lab is not None:
                for c in np.unique(lab):
                    acc = per_class.setdefault(int(c), [0.0, 0])
                    acc[0] += float(err[lab == c].sum())
                    acc[1] += int((lab == c).sum())
        return out

    from fpgs_flow.style.scene_cache import SceneCache

    cache = SceneCache.open(art("scene_cache", "_", "cache"))
    modes = {"semantic_global": StylizeOptions(content_stats="global"),
             "semantic_matched": StylizeOptions(content_stats="matched"),
             "semantic_off": StylizeOptions(semantic=False)}
    result: dict = {}
    with tempfile.TemporaryDirectory() as tmp:
        for style in args.styles.split(","):
            d = StyleDictionary.load(art("dictionary", f"style={style}", "dictionary"))
            classes: dict[str, dict] = {"original": {}}
            scores = {"original": psnrs(lifted, style, classes["original"])}
            for mode, opts in modes.items():
                with torch.no_grad():
                    out, _ = stylize_store(lifted, Path(tmp) / f"{style}_{mode}", d, nets, cache=cache, options=opts)
                classes[mode] = {}
                scores[mode] = psnrs(out, style, classes[mode])
            off = scores["semantic_off"]
            result[style] = {f"psnr_{k}": round(float(np.mean(v)), 3) for k, v in scores.items()}
            result[style]["views"] = len(off)
            result[style]["per_view"] = {k: [round(x, 2) for x in v] for k, v in scores.items()}
            if classes["original"]:
                total = sum(n for _, n in classes["original"].values())
                result[style]["per_class"] = {
                    str(c): {"pixel_share": round(n / total, 4),
                             **{f"psnr_{k}": round(float(10 * np.log10(n / v[c][0])), 2) for k, v in classes.items()}}
                    for c, (_, n) in sorted(classes["original"].items())}
            for mode in ("semantic_global", "semantic_matched"):
                result[style][f"views_{mode}_beats_off"] = int(sum(a > b for a, b in zip(scores[mode], off)))
                result[style][f"views_{mode}_beats_original"] = int(sum(a > b for a, b in zip(scores[mode], scores["original"])))
    print(json.dumps(result, indent=1))


if __name__ == "__main__":
    main()
