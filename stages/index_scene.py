"""Stage ``index_scene``: a whole scene rewritten in spatial order, so that
every later stage reads per view or per block only what it needs.

Each Gaussian is given the block whose core holds it (with a ``blocks``
input), the rows are sorted by block and Morton code out of core, and the
store records the bounds of every block of rows and each block's row range
(see :mod:`fpgs_flow.gaussians.spatial`). A lift partitioned by block then
lifts each block's rows from the views that see them.
"""

from __future__ import annotations

from fpgs_flow.engine import Input, StageContext, StageError, stage


@stage("index_scene", version="1", inputs={"store": "gaussians", "blocks": Input("blocks", required=False)},
       outputs={"store": "gaussians"})
def index_scene(ctx: StageContext) -> None:
    """Sort the scene by (block, Morton code) and record its spatial index."""
    from fpgs_flow.gaussians.spatial import BLOCK_ROWS_ATTR, sort_spatially

    src = ctx.load_one("store")
    block_of, labels = None, {}
    if ctx.path("blocks") is not None:
        layout = ctx.load_one("blocks").layout()
        block_of = layout.assign_core
        labels = {b.index: b.block_id for b in layout.blocks}
    if src.n == 0:
        raise StageError(f"index_scene: {src.path} holds no Gaussians")
    ctx.progress(0.0, f"sorting {src.n} Gaussians")
    out = sort_spatially(src, ctx.output("store"), by_block=True, block_of=block_of, spill_dir=ctx.out_dir)
    rows = out.attrs.get(BLOCK_ROWS_ATTR) or {}
    if labels:
        rows = {labels[int(k)]: v for k, v in rows.items()}
        out.update_attrs(**{BLOCK_ROWS_ATTR: rows, "blocks": sorted(labels.values())})
    ctx.progress(1.0, "indexed")
    ctx.record(gaussians=out.n, blocks={k: v[1] - v[0] for k, v in rows.items()},
               row_blocks=len(out.row_bounds["lo"]))
