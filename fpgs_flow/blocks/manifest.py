"""The blocks manifest: ``blocks.parquet`` (one row per block) plus
``blocks.json`` (the ground frame and the interior edges that make the cores
tile the plane).

Two readers: :func:`read_blocks`, the whole layout (for the merge), and
:func:`read_block_cameras`, what a trainer needs of each block (its cameras
and its world box), from ``blocks.parquet`` alone, so that blocks made by
another tool can be trained too."""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from fpgs_flow.errors import UnknownNameError, UserInputError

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
        raise UserInputError(f"{folder / 'blocks.json'}: schema_version {meta.get('schema_version')} is not {SCHEMA_VERSION}")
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


@dataclass(frozen=True)
class BlockCameras:
    """One block as a trainer sees it."""

    frame_ids: list[str]  # the block's cameras
    #: world-axis box of the expanded region (xmin ymin zmin xmax ymax zmax); None: unbounded
    bounds: list[float] | None


@dataclass(frozen=True)
class BlockCameraTable:
    """``blocks.parquet`` as a trainer reads it (see :func:`read_block_cameras`)."""

    file: Path
    blocks: dict[str, BlockCameras]

    def block(self, block_id: str) -> BlockCameras:
        """One block's cameras and box; an unknown id is an error naming the file."""
        if block_id not in self.blocks:
            raise UnknownNameError(f"{self.file}: no block {block_id!r}")
        return self.blocks[block_id]

    def all_bounds(self) -> list[list[float]]:
        """The boxes of the blocks that have one (beyond them all: the far background)."""
        return [b.bounds for b in self.blocks.values() if b.bounds is not None]


def blocks_file(path: Path) -> Path:
    """``blocks.parquet`` in the folder ``path``, or ``path`` itself."""
    path = Path(path)
    return path / "blocks.parquet" if path.is_dir() else path


def read_block_cameras(path: Path) -> BlockCameraTable:
    """Every block's cameras and box from ``blocks.parquet`` (``path`` is the
    file or the folder holding it). Needs the columns ``block_id`` str and
    ``frame_ids`` list<str>; ``bounds`` (list<float64> of 6) is optional.
    Raises FileNotFoundError or UserInputError naming the file."""
    f = blocks_file(path)
    if not f.is_file():
        raise FileNotFoundError(f"{f}: blocks.parquet not found")
    t = pq.read_table(f)
    for col in ("block_id", "frame_ids"):
        if col not in t.column_names:
            raise UserInputError(f"{f}: missing column {col!r} (have {', '.join(t.column_names)})")
    rows: dict[str, BlockCameras] = {}
    for row in t.to_pylist():
        bid, bounds = str(row["block_id"]), row.get("bounds")
        if bounds is not None and len(bounds) != 6:
            raise UserInputError(f"{f}: block {bid}: bounds must have 6 values, got {len(bounds)}")
        rows[bid] = BlockCameras([str(x) for x in row["frame_ids"]],
                                 None if bounds is None else [float(b) for b in bounds])
    return BlockCameraTable(f, rows)
