"""Stage ``index_scene``: a whole scene rewritten in spatial order, so that
every later stage reads per view or per block only what it needs.

Each Gaussian is given the block whose core holds it (with a ``blocks``
input), the rows are sorted by block and Morton code out of core, and the
store records the bounds of every block of rows and each block's row range
(see :mod:`fpgs_flow.gaussians.spatial`). A lift partitioned by block then
lifts each block's rows from the views that see them. A merged drive
(``merge_segments``, partitioned per sequence) is sorted by its stored
block ids: its segments, after its moving instances.
"""

from __future__ import annotations

from fpgs_flow.engine import Input, StageContext, StageError, StageParams, stage
from fpgs_flow.params import int_field


class IndexSceneParams(StageParams):
    #: rows per chunk of the indexed store, so per bounds box: a view reads
    #: whole boxes. Of the large town's 3.2M surfels, six views read 1.5-2.9x
    #: what they draw at 4,096 rows, 1.7-3.9x at 8,192 and 3.3-10x at the
    #: store default of 65,536 (a run of Morton codes can straddle a coarse
    #: cell and make a long box)
    chunk_rows: int = int_field(4096, ge=256, le=1 << 22)


@stage("index_scene", version="2", params=IndexSceneParams,
       inputs={"store": "gaussians", "blocks": Input("blocks", required=False)}, outputs={"store": "gaussians"},
       partitioning=("none", "sequence"))
def index_scene(ctx: StageContext[IndexSceneParams]) -> None:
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
    p = ctx.params
    out = sort_spatially(src, ctx.output("store"), by_block=True, block_of=block_of, spill_dir=ctx.out_dir,
                         chunk_rows=p.chunk_rows)
    rows = out.attrs.get(BLOCK_ROWS_ATTR) or {}
    if labels:
        rows = {labels[int(k)]: v for k, v in rows.items()}
        out.update_attrs(**{BLOCK_ROWS_ATTR: rows, "blocks": sorted(labels.values())})
    ctx.progress(1.0, "indexed")
    ctx.record(gaussians=out.n, blocks={k: v[1] - v[0] for k, v in rows.items()},
               row_blocks=len(out.row_bounds["lo"]))
