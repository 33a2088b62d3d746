"""Merging per-block reconstructions: each block keeps only its Gaussians
inside its core region, so the cores tile the scene and no Gaussian is kept
twice; the block id is written per Gaussian."""

from __future__ import annotations

import shutil
from collections.abc import Callable, Mapping
from pathlib import Path

import numpy as np

from fpgs_flow.errors import UserInputError
from fpgs_flow.gaussians.store import GaussianStore, concat_stores

from .partition import BlockLayout


def merge_block_stores(
    layout: BlockLayout,
    stores: Mapping[str, Path],
    out: Path,
    progress: Callable[[float, str], None] | None = None,
) -> dict[str, dict[str, int]]:
    """Crop each block's store (block id -> store path) to its core and
    concatenate into ``out``. Streams chunks: never loads a whole store."""
    by_id = {b.block_id: b for b in layout.blocks}
    missing = sorted(set(by_id) - set(stores))
    if missing:
        raise UserInputError(f"no reconstruction for block(s) {', '.join(missing)}")
    scratch = out.parent / (out.name + ".cropped")
    scratch.mkdir(parents=True, exist_ok=True)
    cropped, ids, stats = [], [], {}
    try:
        for i, bid in enumerate(sorted(stores)):
            block = by_id[bid]
            src = GaussianStore.open(stores[bid])

            def keep(chunk: dict[str, np.ndarray], k: int = block.index) -> np.ndarray:
                return layout.assign_core(chunk["means"]) == k

            part = src.filter_to(scratch / bid, keep)
            cropped.append(part)
            ids.append(block.index)
            stats[bid] = {"input": src.n, "kept": part.n}
            if progress:
                progress((i + 1) / (len(stores) + 1), f"cropped {bid}")
        merged = concat_stores(cropped, out, block_ids=ids)
        merged.update_attrs(blocks=sorted(stores))
    finally:
        shutil.rmtree(scratch, ignore_errors=True)
    return stats
