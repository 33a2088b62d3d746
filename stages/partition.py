"""Stage ``partition``: split the scene into blocks on the ground plane."""

from __future__ import annotations

import json
from typing import Literal

from pydantic import field_validator, model_validator

from fpgs_flow.engine import StageContext, StageError, StageParams, stage
from fpgs_flow.params import float_field, float_item, int_field, int_item

GridSide = int_item(ge=1, le=1000)
#: a direction component (the vector is normalised)
Component = float_item(ge=-1.0, le=1.0)


class PartitionParams(StageParams):
    #: (columns, rows) of blocks; ignored when cameras_per_block or points_per_block is set
    grid: tuple[GridSide, GridSide] = (2, 2)
    #: choose the grid so that blocks hold about this many cameras
    cameras_per_block: int | None = int_field(None, ge=1)
    #: choose the grid so that blocks hold about this many points (of
    #: points.parquet; pair with edges: point_quantiles)
    points_per_block: int | None = int_field(None, ge=1)
    edges: Literal["camera_quantiles", "point_quantiles", "uniform"] = "camera_quantiles"
    expand: float = float_field(0.2, ge=0.0, le=2.0)
    visibility_threshold: float = float_field(0.25, gt=0.0, le=1.0)
    #: world up direction; None estimates it from the cameras
    up: tuple[Component, Component, Component] | None = None
    #: points outside these per-axis quantiles [q, 1 - q] do not size the
    #: blocks (the cameras' extent always does); far background points then
    #: cannot stretch the edge blocks over the whole capture
    extent_quantile: float = float_field(0.05, ge=0.0, lt=0.5)

    @field_validator("up")
    @classmethod
    def _direction(cls, v: tuple[float, float, float] | None) -> tuple[float, float, float] | None:
        if v is not None and not any(v):
            raise ValueError("a direction, not (0, 0, 0)")
        return v

    @model_validator(mode="after")
    def _one_target(self) -> PartitionParams:
        if self.cameras_per_block and self.points_per_block:
            raise ValueError("set cameras_per_block or points_per_block, not both")
        return self


def grid_for(count: int, per_block: int) -> tuple[int, int]:
    """(columns, rows), as square as possible, of about count / per_block blocks."""
    import math

    k = max(1, round(count / per_block))
    cols = max(1, int(math.floor(math.sqrt(k))))
    return cols, max(1, int(math.ceil(k / cols)))


@stage("partition", version="2", params=PartitionParams, inputs={"manifest": "manifest"},
       outputs={"blocks": "blocks", "blocks.png": "image"},
       publishes=["block"])
def partition(ctx: StageContext[PartitionParams]) -> None:
    """Blocks with core and expanded regions, cameras by location and visibility."""
    from fpgs_flow.blocks.manifest import write_blocks
    from fpgs_flow.blocks.partition import partition_scene
    from fpgs_flow.blocks.plot import draw_blocks
    from fpgs_flow.data.manifest import manifest_table_file

    p = ctx.params
    mdir = ctx.path("manifest")
    frames, c2w, intr, points = _cameras(mdir)
    grid = tuple(p.grid)
    if p.cameras_per_block:
        grid = grid_for(len(c2w), p.cameras_per_block)
    elif p.points_per_block:
        if points is None or len(points) == 0:
            raise StageError(f"{manifest_table_file(mdir, 'points')}: points_per_block needs the manifest's points, found none")
        grid = grid_for(len(points), p.points_per_block)
    layout = partition_scene(
        c2w, frames["frame_id"], intr, points, grid=grid, edges=p.edges, expand=p.expand,
        visibility_threshold=p.visibility_threshold, up=p.up, extent_quantile=p.extent_quantile,
    )
    write_blocks(layout, ctx.output("blocks"), params=p.model_dump(mode="json") | {"grid": list(grid)})
    draw_blocks(layout, c2w[:, :3, 3], points, ctx.output("blocks.png"))
    ctx.publish_partitions("block", [b.block_id for b in layout.blocks])
    ctx.record(blocks={b.block_id: {"cameras": len(b.frame_ids), "by_visibility": b.by_visibility, "points": b.n_points}
                       for b in layout.blocks})
    ctx.log.info("partition: %s", json.dumps({b.block_id: len(b.frame_ids) for b in layout.blocks}))


def _cameras(mdir):
    """The manifest's frames table, its cameras (cam_to_world, intrinsics) and its points (None: none)."""
    import numpy as np

    from fpgs_flow.data.manifest import manifest_table_file, read_manifest_table

    frames_path = manifest_table_file(mdir, "frames")
    table = read_manifest_table(mdir, "frames")
    if table is None:
        raise StageError(f"{frames_path}: missing (is the input an ingest manifest?)")
    frames = table.to_pydict()
    c2w = np.asarray(frames["cam_to_world"], np.float64).reshape(-1, 4, 4)
    if not np.all(np.isfinite(c2w)):
        raise StageError(f"{frames_path}: cam_to_world holds non-finite values")
    intr = np.stack([frames[k] for k in ("fx", "fy", "cx", "cy", "width", "height")], axis=1).astype(np.float64)
    points = None
    pt_table = read_manifest_table(mdir, "points", columns=["x", "y", "z"])
    if pt_table is not None:
        pt = pt_table.to_pydict()
        points = np.stack([pt["x"], pt["y"], pt["z"]], axis=1)
    return frames, c2w, intr, points
