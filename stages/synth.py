"""Stage ``synth``: render a synthetic dataset (city as COLMAP, drive as
KITTI-360) into the ``dataset`` output folder. Deterministic in its params."""

from __future__ import annotations

from typing import Literal

from fpgs_flow.engine import StageContext, StageParams, stage
from fpgs_flow.params import seed_field


class SynthParams(StageParams):
    kind: Literal["city", "drive"] = "city"
    size: Literal["tiny", "small", "medium", "large", "long", "long_tiny"] = "small"  # large: the city only; long*: the drive only
    seed: int = seed_field()


@stage("synth", version="1", params=SynthParams, outputs={"dataset": "dataset"}, partitioning="none")
def synth(ctx: StageContext[SynthParams]) -> None:
    """Generate the synthetic city or drive (see docs/datasets.md)."""
    p = ctx.params
    out = ctx.output("dataset")
    if p.kind == "city":
        from fpgs_flow.samples.city import generate_city

        r = generate_city(out, p.size, p.seed, progress=ctx.progress)
        ctx.record(kind="city", views=len(r.cameras), test_views=len(r.test_names), points3D=int(len(r.points_xyz)))
    else:
        from fpgs_flow.samples.drive import generate_drive

        r = generate_drive(out, p.size, p.seed, progress=ctx.progress)
        ctx.record(kind="drive", sequence=r.sequence, frames=len(r.frames), cameras=sorted(r.cameras))
