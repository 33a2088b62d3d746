"""The blocks manifest: ``blocks.parquet`` (one row per block) plus
``blocks.json`` (the ground frame and the interior edges that make the cores
tile the plane)."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from .partition import Block, BlockLayout, GroundFrame

SCHEMA_VERSION = 1


def expanded_world_bounds(layout: BlockLayout, block: Block) -> list[float]:
    """World-axis-aligned box holding the block's expanded 3D region."""
    f = layout.frame
    corners = np.array([[u, v, h] for u in (block.expanded_min[0], block.expanded_max[0])
                        for v in (block.expanded_min[1], block.expanded_max[1]) for h in block.height_range])
    world = corners @ f.matrix + f.origin  # the ground basis is orthonormal
    return [*world.min(axis=0).tolist(), *world.max(axis=0).tolist()]


def write_blocks(layout: BlockLayout, folder: Path, params: dict | None = None) -> None:
    folder.mkdir(parents=True, exist_ok=True)
    bs = layout.blocks
    table = pa.table({
        "block_id": [b.block_id for b in bs],
        "index": pa.array([b.index for b in bs], pa.int32()),
        "core_min": [b.core_min.tolist() for b in bs],
        "core_max": [b.core_max.tolist() for b in bs],
        "expanded_min": [b.expanded_min.tolist() for b in bs],
        "expanded_max": [b.expanded_max.tolist() for b in bs],
        "height_min": [b.height_range[0] for b in bs],
        "height_max": [b.height_range[1] for b in bs],
        "frame_ids": [list(b.frame_ids) for b in bs],
        "n_cameras": pa.array([len(b.frame_ids) for b in bs], pa.int32()),
        "n_by_location": pa.array([b.by_location for b in bs], pa.int32()),
        "n_by_visibility": pa.array([b.by_visibility for b in bs], pa.int32()),
        "n_points": pa.array([b.n_points for b in bs], pa.int64()),
        # world-axis box around the expanded region (xmin ymin zmin xmax ymax zmax),
        # for consumers that crop points without the ground frame
        "bounds": [expanded_world_bounds(layout, b) for b in bs],
    })
    pq.write_table(table, folder / "blocks.parquet")
    meta = {
        "schema_version": SCHEMA_VERSION,
        "ground_frame": layout.frame.as_dict(),
        "u_edges": layout.u_edges.tolist(),
        "v_edges": [e.tolist() for e in layout.v_edges],
        "params": params or {},
    }
    (folder / "blocks.json").write_text(json.dumps(meta, indent=1))


def read_blocks(folder: Path) -> BlockLayout:
    folder = Path(folder)
    if (folder / "blocks").is_dir():  # given the artifact folder
        folder = folder / "blocks"
    try:
        meta = json.loads((folder / "blocks.json").read_text())
        table = pq.read_table(folder / "blocks.parquet").to_pylist()
    except FileNotFoundError as exc:
        raise FileNotFoundError(f"{folder}: not a blocks manifest ({exc.filename} missing)") from None
    if meta.get("schema_version") != SCHEMA_VERSION:
        raise ValueError(f"{folder / 'blocks.json'}: schema_version {meta.get('schema_version')} is not {SCHEMA_VERSION}")
    blocks = [
        Block(
            block_id=r["block_id"], index=r["index"],
            core_min=np.asarray(r["core_min"]), core_max=np.asarray(r["core_max"]),
            expanded_min=np.asarray(r["expanded_min"]), expanded_max=np.asarray(r["expanded_max"]),
            height_range=(r["height_min"], r["height_max"]), frame_ids=list(r["frame_ids"]),
            by_location=r["n_by_location"], by_visibility=r["n_by_visibility"], n_points=r["n_points"],
        )
        for r in table
    ]
    return BlockLayout(
        frame=GroundFrame.from_dict(meta["ground_frame"]),
        u_edges=np.asarray(meta["u_edges"], np.float64),
        v_edges=[np.asarray(e, np.float64) for e in meta["v_edges"]],
        blocks=blocks,
    )
