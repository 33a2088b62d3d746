"""Seams after stylisation (issue 34 item 4 "Must show"), prints one JSON object.

Runs benchmarks/seams_style.yaml: the tiny long drive cut into segments,
each reconstructed alone, merged into one drive store, lifted and stylised
once per style as pipeline_drive_segments.yaml does. Then it renders every
posed frame of both cameras from the original and from each stylised store,
stylises the original frames in 2D (the same networks, dictionary and
options; the frames' rendered latents as semantics), and reports per style
the 3D / 2D warp-error ratio of consecutive frame pairs that straddle a
segment boundary and of those inside one, their quotient (the seam ratio,
<= 1.2 asked) and the errors inside the moving boxes
(fpgs_flow.dynamic.seams). A control in the same run: each segment
stylised on its own (the content statistics of the Gaussians it would have
reconstructed, exact features instead of the scene cache), each frame drawn
from its own segment's colours.

  FPGS_FLOW_WEIGHTS=../shared/weights python benchmarks/bench_seams.py [--no-run] [--styles sunset]
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import time
from pathlib import Path

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))  # benchmarks/built.py, when imported from elsewhere

from built import newest  # noqa: E402


def _stylize_options(pipeline_file: Path):
    import yaml

    from fpgs_flow.style.options import StylizeOptions

    stages = {s["name"]: s for s in yaml.safe_load(pipeline_file.read_text())["stages"]}
    params = stages["stylize"].get("params", {})
    return StylizeOptions(**{k: v for k, v in params.items() if k in StylizeOptions.model_fields})


def _with_dc(g, rows, dc):
    import torch

    from fpgs_flow.gaussians.tensors import GaussianTensors

    sh = g.sh.clone()
    sh[torch.as_tensor(rows), 0] = dc
    return GaussianTensors(g.means, g.quats, g.log_scales, g.opacity_logits, sh, instance_ids=g.instance_ids)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--pipeline", type=Path, default=HERE / "seams_style.yaml")
    ap.add_argument("--no-run", action="store_true", help="only read the artifacts of an earlier run")
    ap.add_argument("--styles", default=None, help="comma-separated (default: every stylised style)")
    ap.add_argument("--threads", type=int, default=1)
    args = ap.parse_args()
    if not args.no_run:
        subprocess.run([sys.executable, "-m", "fpgs_flow.cli", "run", str(args.pipeline)], check=True)

    import numpy as np
    import torch

    from fpgs_flow.data.manifest import load_manifest
    from fpgs_flow.dynamic.boxes import BoxTracks
    from fpgs_flow.dynamic.seams import (consecutive_pairs, pair_warp_errors, render_drive_frames, render_frames_rgb,
                                         seam_summary, segment_members, stylise_frames_2d)
    from fpgs_flow.dynamic.segments import SegmentLayout
    from fpgs_flow.engine.config import load_pipeline
    from fpgs_flow.gaussians.tensors import GaussianTensors
    from fpgs_flow.semantics.autoencoder import load_autoencoder
    from fpgs_flow.style.dense import stylize_dense
    from fpgs_flow.style.dictionary import StyleDictionary
    from fpgs_flow.style.networks import load_style_nets

    torch.set_num_threads(args.threads)
    t0 = time.perf_counter()
    pipeline = load_pipeline(args.pipeline)
    art = pipeline.workspace / "artifacts"
    layout = SegmentLayout.load(newest(art, "segments/*/*/segments.json"))
    tracks = BoxTracks.load(newest(art, "merged/*/*/boxes.json"))
    rows = [r for r in load_manifest(newest(art, "ingest/*/*/manifest"), dataset_root=(pipeline.dataset or {}).get("root"),
                                     project=pipeline.path.resolve().parent).frame_rows() if r["sequence"] == layout.sequence]
    lifted = GaussianTensors.from_store(newest(art, "lift/*/*/store"))
    ae = load_autoencoder(newest(art, "autoencoder/*/*/autoencoder.pt"))
    nets, _ = load_style_nets()
    opts = _stylize_options(args.pipeline)
    styles = args.styles.split(",") if args.styles else sorted(
        p.parent.parent.name.split("style=")[1] for p in art.glob("stylize/*/*/store"))
    frames = render_drive_frames(lifted, tracks, rows, latents=opts.semantic)
    pairs = consecutive_pairs(frames, layout)
    members = segment_members(layout, lifted.means.numpy(), lifted.instance_ids.numpy(), tracks)
    owner = dict(zip(layout.frames.tolist(), layout.frame_owner.tolist()))
    out = {"drive": {"sequence": layout.sequence, "posed_frames": len(layout.frames),
                     "cameras": sorted({d.camera_name for d in frames}),
                     "resolution": list(frames[0].render.rgb.shape[1::-1]) if frames else None,
                     "trajectory_m": float(layout.coord[-1]) if layout.unit == "m" else None,
                     "segments": layout.count, "length": layout.length, "overlap": layout.overlap, "unit": layout.unit,
                     "owned_frames": np.bincount(layout.frame_owner, minlength=layout.count).tolist(),
                     "gaussians": lifted.n, "instances": len(tracks.instance_ids),
                     "pairs": len(pairs), "straddling_pairs": int(sum(s for *_, s in pairs))},
           "options": opts.model_dump(mode="json"), "styles": {}}
    for style in styles:
        ts = time.perf_counter()
        dictionary = StyleDictionary.load(newest(art, f"dictionary/style={style}/*/dictionary"))
        styled = GaussianTensors.from_store(newest(art, f"stylize/*style={style}/*/store"))
        per_segment = []
        for m in members:  # the control: each segment stylised on its own
            idx = np.flatnonzero(m)
            lat = lifted.latents[idx] if lifted.latents is not None else None
            dc = stylize_dense(lifted.sh[idx, 0], lifted.opacity_logits[idx], lat, dictionary, nets,
                               ae.decode if opts.semantic else None, opts)
            per_segment.append(_with_dc(styled, idx, dc))
        images = {"original": [d.render.rgb for d in frames],
                  "3d": render_frames_rgb(frames, tracks, lambda d: styled),
                  "per_segment": render_frames_rgb(frames, tracks, lambda d: per_segment[owner[d.frame]]),
                  "2d": stylise_frames_2d(frames, dictionary, nets, opts, decode=ae.decode)}
        errors = pair_warp_errors(frames, pairs, images)
        out["styles"][style] = {"one_stylisation": seam_summary(errors, "3d", "2d", reference="original"),
                                "per_segment_control": seam_summary(errors, "per_segment", "2d"),
                                "pairs": [{"camera": p.camera_name, "source": p.source, "target": p.target,
                                           "straddles": p.straddles, "valid_fraction": round(p.valid_fraction, 4),
                                           "box_pixels": p.box_pixels,
                                           "error": {k: round(v, 5) for k, v in p.error.items()},
                                           "box_error": {k: None if not np.isfinite(v) else round(v, 5)
                                                         for k, v in p.box_error.items()}} for p in errors],
                                "seconds": round(time.perf_counter() - ts, 1)}
    out["seconds"] = round(time.perf_counter() - t0, 1)
    print(json.dumps(out, indent=1))


if __name__ == "__main__":
    main()
