"""Stage ``reconstruct_4d``: time-variant 3DGS per sequence (VEGS-style).

Inputs: ``manifest`` (ingest output with objects.parquet boxes). Outputs: the
Gaussian ``store`` (``instance_id`` per Gaussian; instances in box-local
unit cubes), ``metrics.json`` (held-out PSNR, PSNR inside moving boxes,
counts) and ``boxes.json`` (the per-frame instance transforms, corrected when
``learn_box_corrections``), which the renderer needs.

Partitioned by ``sequence_segment`` (with the ``segments`` of
``segment_drive``), a task reconstructs one segment: the views of its
window's frames, the instances they see and the static points nearest to
them or in their view; ``merge_segments`` joins them.
"""

from __future__ import annotations

from typing import Any

from fpgs_flow.engine import Input, StageContext, StageError, stage
from fpgs_flow.params import bool_field, float_field, int_field

from ._kinds import context_dataset_root
from .reconstruct import TrainingParams, one_torch_thread, start_training


class Reconstruct4DParams(TrainingParams):
    #: random points per box when no LiDAR point lies inside it (VEGS: 8196)
    random_points_per_box: int = int_field(8196, ge=1, le=10_000_000)
    learn_box_corrections: bool = bool_field(False)
    #: views with large moving boxes enter an epoch up to 4 times (0: once)
    dynamic_view_weight: float = float_field(1.0, ge=0, le=100)
    #: instance means stay in the unit cube plus this margin (None: free)
    cube_margin: float | None = float_field(0.0, ge=0)
    #: instance Gaussians densify and move in world units (box sizes), not cube units
    world_units: bool = bool_field(True)
    #: instance Gaussians keep SH bands above DC (False: DC only, view-independent)
    view_dependent_instances: bool = bool_field(False)


@stage("reconstruct_4d", version="4", params=Reconstruct4DParams,
       inputs={"manifest": "manifest", "segments": Input("segments", required=False)},
       outputs={"store": "gaussians", "metrics.json": "json", "boxes.json": "boxes"},
       partitioning=("sequence", "none", "sequence_segment"))
def reconstruct_4d(ctx: StageContext[Reconstruct4DParams]) -> None:
    """Train static + per-instance Gaussians moved by the sequence's 3D boxes."""
    from fpgs_flow.dynamic.metrics import evaluate_4d
    from fpgs_flow.recon.views import scene_extent

    p = ctx.params
    manifest = start_training(ctx, "reconstruct_4d")
    sequence, tracks, train_views, test_views = _sequence(ctx, manifest)
    window = _segment(ctx)
    if window is not None:
        tracks, train_views, test_views = _in_window(window, sequence, tracks, train_views, test_views)
    center, extent = scene_extent([v.camera for v in train_views])
    init, sources = _init(ctx, manifest, sequence, tracks, center, extent, window)
    result, tracks_out, hook = _train(ctx, train_views, init, tracks, extent)
    tracks_out.save(ctx.output("boxes.json"))
    ctx.progress(0.95, "evaluating held-out frames")
    ev = evaluate_4d(result.gaussians, tracks_out, test_views, background=p.background) if test_views else {}
    ctx.save("metrics.json", {
        "sequence": sequence, "psnr_test": ev.get("psnr"), "psnr_test_per_view": ev.get("psnr_per_view", []),
        "psnr_dynamic_boxes": ev.get("psnr_dynamic"), "dynamic_pixel_fraction": ev.get("dynamic_fraction"),
        "n_train_views": len(train_views), "n_test_views": len(test_views), "iterations": result.iterations,
        "resumed_from": result.resumed_from,
        "n_gaussians": result.n_gaussians,
        "n_dynamic_gaussians": int((result.gaussians.instance_ids >= 0).sum()) if result.gaussians.instance_ids is not None else 0,
        "instances": {str(k): v for k, v in sources.items()}, "box_corrections": hook.correction_magnitudes(),
        "extent": extent, **({"segment": ctx.partition["segment"],
                              "frames": [v.camera.frame_index for v in train_views + test_views]} if window else {}),
    })
    ctx.record(psnr_test=ev.get("psnr"), psnr_dynamic_boxes=ev.get("psnr_dynamic"), n_gaussians=result.n_gaussians,
               instances=len(tracks.tracks), train_seconds=round(result.seconds, 2))
    ctx.progress(1.0, f"done: {result.n_gaussians} Gaussians, {len(tracks.tracks)} instances, PSNR {ev.get('psnr')}")


def _train(ctx: StageContext[Reconstruct4DParams], train_views, init, tracks, extent):
    """train_4d with torch on one thread: the raster kernels carry the
    parallel work (see one_torch_thread)."""
    from fpgs_flow.dynamic.train import train_4d

    p = ctx.params
    with one_torch_thread():
        return train_4d(
            train_views, init, tracks, p.train_config(), extent, learn_corrections=p.learn_box_corrections,
            checkpoint_path=ctx.output("store"), progress=lambda f, msg: ctx.progress(0.02 + 0.9 * f, msg),
            world_units=p.world_units, cube_margin=p.cube_margin, dynamic_view_weight=p.dynamic_view_weight,
            view_dependent_instances=p.view_dependent_instances)


def _sequence(ctx: StageContext[Reconstruct4DParams], manifest) -> tuple[str, Any, list, list]:
    """(sequence, its box tracks, train views, held-out views) of this task."""
    from fpgs_flow.dynamic.boxes import BoxTracks
    from fpgs_flow.errors import UserInputError
    from fpgs_flow.recon.views import load_views

    p = ctx.params
    try:
        m = ctx.load("manifest")
    except (FileNotFoundError, UserInputError) as exc:
        raise StageError(f"reconstruct_4d: {exc}") from exc
    sequence = ctx.partition.get("sequence")
    if sequence is None:
        seqs = m.sequences or sorted({r["sequence"] for r in m.frame_rows()})
        if len(seqs) != 1:
            raise StageError(f"reconstruct_4d: {manifest} holds sequences {seqs}; use partition: sequence")
        sequence = seqs[0]
    try:
        tracks = BoxTracks.from_objects(m.objects, sequence, m.frames)
        ctx.progress(0.0, "loading views")
        root = context_dataset_root(ctx)  # the fallback of the manifest's recorded root
        train_views = load_views(manifest, "train", sequence, None, p.resolution_scale, dataset_root=root)
        test_views = load_views(manifest, "test", sequence, None, p.resolution_scale, dataset_root=root)
    except (FileNotFoundError, UserInputError) as exc:
        raise StageError(f"reconstruct_4d: {exc}") from exc
    if not train_views:
        raise StageError(f"reconstruct_4d: no train views of sequence {sequence} in {manifest}")
    return sequence, tracks, train_views, test_views


def _segment(ctx: StageContext[Reconstruct4DParams]):
    """(the sequence's SegmentLayout, this task's segment index), or None when
    the task is not partitioned by segment."""
    seg = ctx.partition.get("segment")
    if seg is None:
        return None
    if ctx.path("segments") is None:
        raise StageError("reconstruct_4d: partitioned by segment, it needs the `segments` input (segment_drive)")
    from fpgs_flow.errors import UserInputError

    layout = ctx.load_one("segments")
    try:
        return layout, layout.index_of(seg)
    except UserInputError as exc:
        raise StageError(f"reconstruct_4d: {ctx.path('segments')}: {exc}") from exc


def _in_window(window, sequence: str, tracks, train_views: list, test_views: list) -> tuple[Any, list, list]:
    """The tracks and views a segment reconstructs."""
    layout, k = window
    in_window = {int(f) for f in layout.window_frames(k)}
    train_views = [v for v in train_views if v.camera.frame_index in in_window]
    test_views = [v for v in test_views if v.camera.frame_index in in_window]
    if not train_views:
        raise StageError(f"reconstruct_4d: no train views in segment {layout.ids[k]} of sequence {sequence}")
    return layout.tracks_of(tracks, k), train_views, test_views


def _init(ctx: StageContext[Reconstruct4DParams], manifest, sequence: str, tracks, center, extent, window=None):
    """(initial static + instance Gaussians, each instance's point source);
    within a segment, the static points near its window's frames or seen from them."""
    from fpgs_flow.dynamic.scene import build_dynamic_init, load_dynamic_points
    from fpgs_flow.recon.init import random_points
    from fpgs_flow.recon.views import load_point_instances, load_points

    p = ctx.params
    pts = load_points(manifest, sequence)
    labels = None
    if pts is None:
        ctx.log.warning("reconstruct_4d: no points.parquet; random static points in the camera bounds")
        static = random_points(p.max_init_points, center - extent, center + extent, seed=p.seed)
    else:
        static, labels = pts, load_point_instances(manifest, sequence)
        if window is not None:
            keep = window[0].points_for_window(pts[0], window[1])
            static = (pts[0][keep], pts[1][keep])
            labels = None if labels is None else labels[keep]
    return build_dynamic_init(static[0], static[1], tracks, point_instances=labels, sh_degree=p.sh_degree,
                              n_random=p.random_points_per_box, max_static_points=p.max_init_points,
                              seed=p.seed, dynamic_points=load_dynamic_points(manifest, sequence))
