"""Stage ``merge_segments``: one 4D store of a drive from its per-segment
reconstructions (``fpgs_flow.dynamic.segment_merge``): every static
Gaussian and every instance once, by ownership along the trajectory.

With the ingest ``manifest`` as input, the merged drive is evaluated on the
sequence's held-out frames (``metrics.json``, as ``reconstruct_4d`` writes
it, plus each test frame's distance to the nearest segment boundary)."""

from __future__ import annotations

from fpgs_flow.engine import Input, Output, StageContext, StageError, StageParams, stage
from fpgs_flow.params import RGB, float_field

from ._kinds import context_dataset_root
from .reconstruct import use_task_threads


class MergeSegmentsParams(StageParams):
    #: static Gaussians farther than this (metres) from the trajectory go to
    #: the segment whose core frames see them most, not to the nearest frame's
    #: (None: all by the nearest frame). On the small drive 6 m kept the sky
    #: and distant facades that the start of the drive sees ahead of it
    far_m: float | None = float_field(6.0, gt=0)
    #: test frames this close to a segment boundary (in the segments' unit)
    #: are reported apart as ``near_boundary``; None: within half the overlap
    near_boundary: float | None = float_field(None, ge=0)
    background: RGB = (0.0, 0.0, 0.0)
    #: the held-out views' scale: the segments' ``resolution_scale``
    resolution_scale: float = float_field(1.0, gt=0, le=1)


def _by_segment(value, name: str) -> dict:
    if not isinstance(value, dict):
        raise StageError(f"merge_segments: `{name}` must come from a stage partitioned by sequence_segment")
    out = {}
    for label, path in value.items():
        parts = dict(p.split("=", 1) for p in label.split(","))
        if "segment" not in parts:
            raise StageError(f"merge_segments: `{name}` partition {label} is not a segment")
        out[parts["segment"]] = path
    return out


@stage("merge_segments", version="2", params=MergeSegmentsParams,
       inputs={"segments": "segments", "stores": "gaussians", "boxes": "boxes",
               "manifest": Input("manifest", required=False)},
       outputs={"store": "gaussians", "boxes.json": "boxes", "merge.json": "json",
                "metrics.json": Output("json", optional=True)},
       partitioning="sequence")
def merge_segments(ctx: StageContext[MergeSegmentsParams]) -> None:
    """Keep what each segment owns, concatenate, and record the counts."""
    from fpgs_flow.dynamic.boxes import BoxTracks
    from fpgs_flow.dynamic.segment_merge import merge_segment_stores
    from fpgs_flow.errors import UserInputError
    from fpgs_flow.gaussians.layout import store_folder

    layout = ctx.load_one("segments")
    stores = {k: store_folder(v) for k, v in _by_segment(ctx.path("stores"), "stores").items()}
    try:
        tracks = {k: BoxTracks.load(v) for k, v in _by_segment(ctx.path("boxes"), "boxes").items()}
        merged, stats = merge_segment_stores(layout, stores, tracks, ctx.output("store"), progress=ctx.progress,
                                             far_m=ctx.params.far_m)
    except UserInputError as exc:
        raise StageError(f"merge_segments: {ctx.path('segments')}: {exc}") from exc
    merged.save(ctx.output("boxes.json"))
    ctx.save("merge.json", stats)
    ctx.record(gaussians={k: v["kept"] for k, v in stats.items()}, instances=len(merged.tracks))
    if ctx.path("manifest") is not None:
        _evaluate(ctx, layout, merged)


def _evaluate(ctx: StageContext[MergeSegmentsParams], layout, tracks) -> None:
    """Held-out PSNR of the merged drive, all test frames and those near a boundary."""
    from fpgs_flow.dynamic.metrics import evaluate_4d
    from fpgs_flow.dynamic.segments import boundary_summary
    from fpgs_flow.gaussians.store import GaussianStore
    from fpgs_flow.gaussians.tensors import GaussianTensors
    from fpgs_flow.recon.views import load_views

    use_task_threads(ctx.num_threads)
    seq = ctx.partition["sequence"]
    ctx.progress(0.9, "evaluating the merged drive on its held-out frames")
    views = load_views(ctx.path("manifest"), "test", seq, scale=ctx.params.resolution_scale,
                       dataset_root=context_dataset_root(ctx))
    g = GaussianTensors.from_store(GaussianStore.open(ctx.output("store")))
    ev = evaluate_4d(g, tracks, views, background=ctx.params.background) if views else {}
    frames = [int(v.camera.frame_index) for v in views]
    near = ctx.params.near_boundary if ctx.params.near_boundary is not None else 0.5 * layout.overlap
    summary = boundary_summary(layout, frames, ev.get("psnr_per_view", []), near)
    ctx.save("metrics.json", {"sequence": seq, "psnr_test": ev.get("psnr"), "psnr_dynamic_boxes": ev.get("psnr_dynamic"),
                              "n_test_views": len(views), **summary})
    ctx.record(psnr_test=ev.get("psnr"), psnr_near_boundary=summary["psnr_near_boundary"],
               psnr_away_from_boundary=summary["psnr_away_from_boundary"])
