"""Stage ``lift_views``: one part of the training views' share of an
``average`` lift (their render-weighted latent sums per Gaussian), each view
encoded and rendered once from what it can see of a spatially indexed store.
Partitioned by ``chunk`` (``view_chunks: N``), the parts run in parallel and
``lift`` (partitioned by block) reduces each block's rows from all of them,
so a view seen by several blocks is not rendered once per block."""

from __future__ import annotations

from fpgs_flow.engine import StageContext, StageError, StageParams, stage

from ._kinds import context_dataset_root


class LiftViewsParams(StageParams):
    #: Frames whose maps are lifted (frames.parquet split).
    splits: list[str] = ["train"]
    backend: str = "auto"


@stage("lift_views", version="2", params=LiftViewsParams,
       inputs={"gaussians": "gaussians", "manifest": "manifest", "features": "features", "autoencoder": "autoencoder"},
       outputs={"sums": "lift_sums", "report.json": "json"}, partitioning=("none", "chunk"))
def lift_views(ctx: StageContext) -> None:
    """Encode this part's training views and sum their render weights x latents per Gaussian."""
    import json
    import time

    from fpgs_flow.evaluation.views import views_of_chunk
    from fpgs_flow.semantics.features import read_manifest_frames
    from fpgs_flow.semantics.lift_store import lift_sums_store
    from fpgs_flow.semantics.views import EncodedViews, read_instance_transforms

    p: LiftViewsParams = ctx.params  # type: ignore[assignment]
    try:
        src = ctx.load_one("gaussians")
        feats = ctx.load_one("features")
        ae = ctx.load_one("autoencoder")
        model = ae.model()
        manifest = ctx.path("manifest")
        rows = [f.row for f in read_manifest_frames(manifest, splits=p.splits, dataset_root=context_dataset_root(ctx))]
        transforms = read_instance_transforms(manifest)
        have = set(feats.frame_ids)
        rows = [r for r in rows if str(r["frame_id"]) in have]
        if not rows:
            raise StageError(f"lift_views: no frames of splits {p.splits} have features in {feats.path}")
        if "chunk" in ctx.partition:  # a chunk beyond the views lifts none
            rows = views_of_chunk(rows, ctx.partition["chunk"])
    except (FileNotFoundError, ValueError, KeyError) as e:
        raise StageError(str(e)) from None
    if src.row_bounds is None:
        raise StageError(f"lift_views: {src.path} is not spatially indexed (put an index_scene stage before it)")
    ae_encoder = (ae.extra().get("encoder") or {}).get("encoder")
    if ae_encoder is not None and ae_encoder != feats.encoder.get("encoder"):
        raise StageError(f"lift_views: autoencoder was trained on {ae_encoder} features but the feature store holds "
                         f"{feats.encoder.get('encoder')}")
    cache = ctx.out_dir / "_latent_maps.npy"
    ctx.progress(0.0, f"encoding {len(rows)} views")
    views = EncodedViews(feats, rows, model, cache_file=cache, instance_transforms=transforms,
                         progress=lambda f, m: ctx.progress(0.1 * f, m))
    before, t0 = src.bytes_read, time.perf_counter()
    sums = lift_sums_store(src, views, backend=p.backend, latent_dim=model.latent_dim,
                           progress=lambda f, m: ctx.progress(0.1 + 0.85 * f, m))
    seconds = time.perf_counter() - t0
    sums.save(ctx.output("sums"))
    del views
    cache.unlink(missing_ok=True)
    report = {"views": len(rows), "views_used": sums.views_used, "gaussians": src.n, "touched": len(sums.rows),
              "bytes_read": int(src.bytes_read - before),
              "partition": dict(ctx.partition)}
    ctx.output("report.json").write_text(json.dumps(report, indent=2))
    ctx.record(views=len(rows), touched=len(sums.rows), lift_seconds=round(seconds, 3))
