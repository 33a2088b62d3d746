"""Stage ``export_spz``: a Gaussian store as Niantic's ``.spz`` (what web
viewers and SuperSplat load; about 10x smaller than the .ply at SH degree
3), for a ``publish:`` destination, e.g.

    - name: stylized_spz
      uses: export_spz
      partition: style
      inputs: {store: stylize.store}
    publish:
      outputs/stylized_{style}.spz: stylized_spz.scene.spz

A stage of its own rather than an output of ``stylize`` or ``merge``: the
pipelines that want no .spz run nothing more, and adding one re-runs no
stylisation.
"""

from __future__ import annotations

from fpgs_flow.engine import StageContext, StageParams, stage
from fpgs_flow.params import int_field


class ExportSpzParams(StageParams):
    #: the .spz version: 3 (smallest-three rotations) or 2 (older readers)
    version: int = int_field(3, ge=2, le=3)


@stage("export_spz", version="1", params=ExportSpzParams, inputs={"store": "gaussians"},
       outputs={"scene.spz": "file"}, partitioning=("none", "style", "sequence", "sequence_style"))
def export_spz(ctx: StageContext[ExportSpzParams]) -> None:
    """Write the input store as ``scene.spz`` (its SH degree as stored)."""
    from fpgs_flow.gaussians.spz import export_spz as write

    p = ctx.params
    store = ctx.load_one("store")
    result = write(store, ctx.output("scene.spz"), version=p.version)
    for name, rows in result.clamped.items():
        ctx.progress(1.0, f"warning: {name} of {rows} Gaussians clamped to the range a .spz holds")
    ctx.record(gaussians=result.n, sh_degree=result.sh_degree, spz_version=result.version,
               fractional_bits=result.fractional_bits, clamped=result.clamped,
               bytes=ctx.output("scene.spz").stat().st_size)
