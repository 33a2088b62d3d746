"""Segments benchmark (issue 34 item 3 "Must show"), prints one JSON object.

Runs benchmarks/segments_psnr.yaml (the small sample drive reconstructed
whole and in 3 segments, merged) and compares the held-out PSNR of the
merged segments with that of the whole drive, over all test frames and over
those within half the overlap of a segment boundary versus the others.

  python benchmarks/bench_segments.py [--pipeline benchmarks/segments_psnr.yaml] [--no-run]
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
from pathlib import Path

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))  # benchmarks/built.py, when imported from elsewhere

from built import newest  # noqa: E402


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--pipeline", type=Path, default=HERE / "segments_psnr.yaml")
    ap.add_argument("--no-run", action="store_true", help="only read the artifacts of an earlier run")
    args = ap.parse_args()
    if not args.no_run:
        subprocess.run([sys.executable, "-m", "fpgs_flow.cli", "run", str(args.pipeline)], check=True)

    from fpgs_flow.data.manifest import load_manifest
    from fpgs_flow.dynamic.segments import SegmentLayout, boundary_summary
    from fpgs_flow.engine.config import load_pipeline

    pipeline = load_pipeline(args.pipeline)
    art = pipeline.workspace / "artifacts"
    whole_dir = newest(art, "whole/*/*/metrics.json").parent
    merged = json.loads(newest(art, "merged/*/*/metrics.json").read_text())
    layout = SegmentLayout.load(newest(art, "segments/*/*/segments.json"))
    whole = json.loads((whole_dir / "metrics.json").read_text())
    seq = whole["sequence"]
    # reconstruct_4d evaluates the test views in the manifest's row order
    rows = load_manifest(newest(art, "ingest/*/*/manifest"), dataset_root=(pipeline.dataset or {}).get("root"),
                         project=pipeline.path.resolve().parent).frame_rows("test")
    frames = [int(r["frame_index"]) for r in rows if r["sequence"] == seq]
    near = 0.5 * layout.overlap
    w = boundary_summary(layout, frames, whole["psnr_test_per_view"], near)
    m_near, m_away = merged["psnr_near_boundary"], merged["psnr_away_from_boundary"]
    print(json.dumps({
        "segments": layout.count, "unit": layout.unit, "length": layout.length, "overlap": layout.overlap,
        "n_test_views": len(frames), "n_near_boundary": w["n_near_boundary"],
        "psnr_whole": whole["psnr_test"], "psnr_segments_merged": merged["psnr_test"],
        "psnr_drop_db": whole["psnr_test"] - merged["psnr_test"],
        "whole_near_boundary": w["psnr_near_boundary"], "whole_away": w["psnr_away_from_boundary"],
        "merged_near_boundary": m_near, "merged_away": m_away,
        "merged_near_minus_away_db": None if m_near is None or m_away is None else m_near - m_away,
        "psnr_dynamic_whole": whole["psnr_dynamic_boxes"], "psnr_dynamic_merged": merged["psnr_dynamic_boxes"],
    }, indent=1))


if __name__ == "__main__":
    main()
