"""Stage ``lift_views``: one part of the training views' share of an
``average`` lift (their render-weighted latent sums per Gaussian), each view
encoded and rendered once from what it can see of a spatially indexed store.
Partitioned by ``chunk`` (``view_chunks: N``), the parts run in parallel and
``lift`` (partitioned by block) reduces each block's rows from all of them,
so a view seen by several blocks is not rendered once per block."""

from __future__ import annotations

from fpgs_flow.engine import StageContext, StageParams, stage

from ._kinds import context_dataset_root


class LiftViewsParams(StageParams):
    #: Frames whose maps are lifted (frames.parquet split).
    splits: list[str] = ["train"]
    backend: str = "auto"


@stage("lift_views", version="2", params=LiftViewsParams,
       inputs={"gaussians": "gaussians", "manifest": "manifest", "features": "features", "autoencoder": "autoencoder"},
       outputs={"sums": "lift_sums", "report.json": "json"}, partitioning=("none", "chunk"))
def lift_views(ctx: StageContext[LiftViewsParams]) -> None:
    """Encode this part's training views and sum their render weights x latents per Gaussian."""
    from fpgs_flow.evaluation.views import views_of_chunk
    from fpgs_flow.semantics.scene_lift import LiftInputs, LiftOptions, lift_view_sums

    ae = ctx.load_one("autoencoder")
    inputs = LiftInputs(store=ctx.load_one("gaussians"), features=ctx.load_one("features"), model=ae.model(),
                        manifest=ctx.path("manifest"), ae_encoder=(ae.extra().get("encoder") or {}).get("encoder"),
                        dataset_root=context_dataset_root(ctx))
    chunk = ctx.partition.get("chunk")
    report, seconds = lift_view_sums(inputs, ctx.output("sums"), ctx.out_dir,
                                     LiftOptions(splits=ctx.params.splits, backend=ctx.params.backend),
                                     pick=None if chunk is None else lambda rows: views_of_chunk(rows, chunk),
                                     partition=ctx.partition, progress=ctx.progress)
    ctx.save("report.json", report, indent=2)
    ctx.record(views=report["views"], touched=report["touched"], lift_seconds=round(seconds, 3))
