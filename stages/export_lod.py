"""Stage ``export_lod``: a Gaussian store as streamed levels of detail (a
``lod/`` folder of ``lod-meta.json`` and compressed .ply files, what the
PlayCanvas engine and the SuperSplat viewer stream), for a ``publish:``
destination, e.g.

    - name: stylized_lod
      uses: export_lod
      partition: style
      inputs: {store: stylize.store}
    publish:
      outputs/stylized_{style}_lod: stylized_lod.lod

A stage of its own, as ``export_spz``: pipelines that want no LOD run
nothing more.
"""

from __future__ import annotations

from fpgs_flow.engine import StageContext, StageParams, stage
from fpgs_flow.params import float_field, int_field


class ExportLodParams(StageParams):
    #: levels written, level 0 being the whole store
    levels: int = int_field(4, ge=1, le=12)
    #: share of a level's Gaussians (the most important) kept in the next
    keep: float = float_field(0.5, gt=0.0, lt=1.0)
    #: the most Gaussians in a leaf of the tree and in a file
    chunk_count: int = int_field(512 * 1024, ge=256)
    #: the largest extent of a leaf, in metres
    chunk_extent: float = float_field(16.0, gt=0.0)


@stage("export_lod", version="1", params=ExportLodParams, inputs={"store": "gaussians"},
       outputs={"lod": "folder"}, partitioning=("none", "style", "sequence", "sequence_style"))
def export_lod(ctx: StageContext[ExportLodParams]) -> None:
    """Write the input store's levels of detail into the ``lod`` folder."""
    from fpgs_flow.gaussians.lod import export_lod as write

    p = ctx.params
    result = write(ctx.load_one("store"), ctx.output("lod"), levels=p.levels, keep=p.keep,
                   chunk_count=p.chunk_count, chunk_extent=p.chunk_extent)
    ctx.record(counts=result.counts, files=len(result.files), leaves=result.leaves, sh_degree=result.sh_degree,
               bytes=result.bytes)
