"""Stage ``merge``: one global Gaussian store from the per-block ones."""

from __future__ import annotations


from fpgs_flow.engine import StageContext, StageError, stage


@stage("merge", version="3", inputs={"blocks": "blocks", "stores": "gaussians"},
       outputs={"store": "gaussians", "scene.ply": "ply", "merge.json": "json"})
def merge(ctx: StageContext) -> None:
    """Crop every block to its core and concatenate (block id kept per Gaussian);
    record the bounds of every block of rows, so views read what they see."""
    from fpgs_flow.blocks.merge import merge_block_stores
    from fpgs_flow.gaussians.ply import export_ply
    from fpgs_flow.gaussians.spatial import build_index
    from fpgs_flow.gaussians.store import GaussianStore

    stores = ctx.path("stores")  # label -> the store of each block
    if not isinstance(stores, dict):
        raise StageError("merge: `stores` must come from a stage partitioned per block")
    by_block = {label.split("=", 1)[1]: path for label, path in stores.items() if label.startswith("block=")}
    if len(by_block) != len(stores):
        raise StageError(f"merge: `stores` partitions are not blocks: {sorted(stores)}")
    layout = ctx.load("blocks").layout()
    stats = merge_block_stores(layout, by_block, ctx.output("store"), progress=ctx.progress)
    build_index(GaussianStore.open(ctx.output("store"), "r+"))
    export_ply(ctx.output("store"), ctx.output("scene.ply"))  # for any 3DGS viewer
    ctx.save("merge.json", stats)
    ctx.record(gaussians={k: v["kept"] for k, v in stats.items()})
