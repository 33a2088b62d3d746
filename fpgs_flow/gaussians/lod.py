"""Streamed levels of detail of a Gaussian store, as the PlayCanvas engine
(SuperSplat's viewer) streams them: a ``lod-meta.json`` and compressed
.ply files beside it.

- Space is split into a binary tree (the median of the Gaussian centres
  along the longest axis) until a leaf holds at most ``chunk_count``
  Gaussians and spans at most ``chunk_extent`` metres.
- Level 0 of each leaf is all its Gaussians; level ``l`` keeps the
  ``keep ** l`` most important of them (importance: opacity times the
  area of the two largest axes, :func:`importance`), so each level is a
  subset of the one before and every region keeps its share. No
  k-means and no merging: one sort per leaf.
- Each level is written as compressed .ply files ``{level}_{i}.compressed.ply``
  (see :mod:`.compressed_ply`) of about ``chunk_count`` Gaussians, the
  leaves one after the other (Morton order inside a leaf, so each block
  of 256 is compact in space).
- ``lod-meta.json`` (version 1, as splat-transform writes it) names the
  files and holds the tree: an inner node is ``{"bound", "children"}``, a
  leaf ``{"bound", "lods": {"<level>": {"file", "offset", "count"}}}``,
  ``file`` an index into ``filenames``; bounds are the boxes of the
  Gaussians' one-sigma ellipsoids, in the store's (.ply) frame.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from fpgs_flow.errors import UserInputError

from .compressed_ply import LOG_SCALE_RANGE, write_compressed_ply
from .layout import num_sh_rest
from .spatial import morton_codes
from .store import GaussianStore

META_NAME = "lod-meta.json"
#: Gaussians per leaf and per file, and the largest leaf (m): splat-transform's defaults
DEFAULT_CHUNK_COUNT = 512 * 1024
DEFAULT_CHUNK_EXTENT = 16.0
DEFAULT_LEVELS = 4
DEFAULT_KEEP = 0.5
MAX_LEVELS = 12
_FIELDS = ("means", "quats", "log_scales", "opacity_logits", "sh_dc", "sh_rest")


@dataclass
class LodExport:
    """What :func:`export_lod` wrote."""

    counts: list[int]  # Gaussians per level, level 0 first
    files: list[str]  # relative to the folder, as in the meta file
    leaves: int
    sh_degree: int
    bytes: int  # all files, the meta file included
    #: with ``keep_rows``: the store rows of each file, in file order
    rows: list[np.ndarray] = field(default_factory=list)


def importance(log_scales: np.ndarray, opacity_logits: np.ndarray) -> np.ndarray:
    """Opacity times the area of the two largest axes: what a Gaussian
    covers of a view, up to the view's distance (non-finite: 0)."""
    s = np.exp(np.sort(log_scales.astype(np.float64), axis=1))
    opacity = 1.0 / (1.0 + np.exp(-opacity_logits.astype(np.float64)))
    return np.nan_to_num(opacity * (s[:, -1] * s[:, -2]), nan=0.0, posinf=0.0)


def _leaves(means: np.ndarray, idx: np.ndarray, count: int, extent: float, out: list) -> dict:
    """The tree over rows ``idx``: inner nodes hold ``children``, leaves a
    place in ``out`` (their rows); median splits along the longest axis."""
    pts = means[idx]
    lo, hi = pts.min(axis=0), pts.max(axis=0)
    axis = int(np.argmax(hi - lo))
    if len(idx) <= 1 or (len(idx) <= count and hi[axis] - lo[axis] <= extent) or hi[axis] == lo[axis]:
        out.append(idx)
        return {"leaf": len(out) - 1}
    half = len(idx) // 2
    part = np.argpartition(pts[:, axis], half)
    return {"children": [_leaves(means, idx[part[:half]], count, extent, out),
                         _leaves(means, idx[part[half:]], count, extent, out)]}


def _bound(f: dict[str, np.ndarray], rows: np.ndarray) -> dict[str, list[float]]:
    """The box of the one-sigma ellipsoids of ``rows`` (as splat-transform's
    leaf bounds): centre +- |R| s."""
    q = f["quats"][rows].astype(np.float64)
    norm = np.linalg.norm(q, axis=1, keepdims=True)
    w, x, y, z = np.where(norm > 1e-12, q / np.maximum(norm, 1e-300), [1.0, 0, 0, 0]).T
    rot = np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y),
                    2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x),
                    2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)], axis=1).reshape(-1, 3, 3)
    s = np.exp(np.clip(f["log_scales"][rows].astype(np.float64), *LOG_SCALE_RANGE))
    half = np.einsum("nij,nj->ni", np.abs(rot), s)
    c = f["means"][rows].astype(np.float64)
    return {"min": [float(np.float32(v)) for v in (c - half).min(axis=0)],
            "max": [float(np.float32(v)) for v in (c + half).max(axis=0)]}


def _finite(store: GaussianStore, f: dict[str, np.ndarray]) -> None:
    for name in _FIELDS:
        bad = ~np.isfinite(f[name].reshape(len(f[name]), -1)).all(axis=1)
        if bad.any():
            raise UserInputError(f"{store.path}: {name} of Gaussian {int(np.argmax(bad))} is not finite")


def export_lod(store: GaussianStore | str | Path, out: str | Path, levels: int = DEFAULT_LEVELS,
               keep: float = DEFAULT_KEEP, chunk_count: int = DEFAULT_CHUNK_COUNT,
               chunk_extent: float = DEFAULT_CHUNK_EXTENT, keep_rows: bool = False) -> LodExport:
    """Write the streamed LOD of a store into folder ``out`` (created; see
    the module doc). The store is read whole (all fields, once); each file
    is packed and written in turn. A non-finite value is an error."""
    if not 1 <= levels <= MAX_LEVELS:
        raise UserInputError(f"levels {levels}: give 1..{MAX_LEVELS}")
    if not 0.0 < keep < 1.0:
        raise UserInputError(f"keep {keep}: the share of a level kept in the next must be between 0 and 1")
    if chunk_count < 1 or not chunk_extent > 0:
        raise UserInputError(f"chunk_count {chunk_count} / chunk_extent {chunk_extent}: both must be positive")
    if not isinstance(store, GaussianStore):
        store = GaussianStore.open(store)
    if store.n == 0:
        raise UserInputError(f"{store.path}: the store holds no Gaussians")
    if num_sh_rest(store.sh_degree) not in (0, 3, 8, 15):
        raise UserInputError(f"{store.path}: SH degree {store.sh_degree}: a compressed .ply holds degrees 0-3")
    f = store.read(list(_FIELDS))
    _finite(store, f)
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    leaf_rows: list[np.ndarray] = []
    tree = _leaves(f["means"], np.arange(store.n), chunk_count, chunk_extent, leaf_rows)
    lo, hi = f["means"].min(axis=0), f["means"].max(axis=0)
    score = importance(f["log_scales"], f["opacity_logits"])
    codes = morton_codes(f["means"], lo, hi)
    # per leaf and level: the rows, most important first, then put in Morton order
    per_level: list[list[np.ndarray]] = [[] for _ in range(levels)]
    for rows in leaf_rows:
        ranked = rows[np.argsort(-score[rows], kind="stable")]
        for level in range(levels):
            top = ranked[:max(1, math.ceil(len(rows) * keep ** level))]
            per_level[level].append(top[np.argsort(codes[top], kind="stable")])
    files: list[str] = []
    written, kept = 0, []
    lods: list[dict[str, dict[str, int]]] = [{} for _ in leaf_rows]
    for level, parts in enumerate(per_level):
        start = 0
        while start < len(parts):  # leaves one after the other, a new file past chunk_count
            stop, size = start, 0
            while stop < len(parts) and (size == 0 or size + len(parts[stop]) <= chunk_count):
                lods[stop][str(level)] = {"file": len(files), "offset": size, "count": len(parts[stop])}
                size += len(parts[stop])
                stop += 1
            rows = np.concatenate(parts[start:stop])
            name = f"{level}_{sum(1 for n in files if n.startswith(f'{level}_'))}.compressed.ply"
            written += write_compressed_ply(f, out / name, rows)
            files.append(name)
            if keep_rows:
                kept.append(rows)
            start = stop
    counts = [int(sum(len(p) for p in parts)) for parts in per_level]

    def node(t: dict) -> dict:
        if "leaf" in t:
            return {"bound": _bound(f, leaf_rows[t["leaf"]]), "lods": lods[t["leaf"]]}
        children = [node(c) for c in t["children"]]
        return {"bound": {"min": [min(c["bound"]["min"][a] for c in children) for a in range(3)],
                          "max": [max(c["bound"]["max"][a] for c in children) for a in range(3)]},
                "children": children}

    meta = {"version": 1, "asset": {"generator": "fpgs-flow"}, "count": sum(counts), "counts": counts,
            "lodLevels": levels, "filenames": files, "tree": node(tree)}
    text = json.dumps(meta, separators=(",", ":"))
    (out / META_NAME).write_text(text)
    return LodExport(counts, files, len(leaf_rows), store.sh_degree, written + len(text), kept)


def is_lod_folder(path: Path) -> bool:
    """A folder :func:`export_lod` wrote (its meta file is there)."""
    return (Path(path) / META_NAME).is_file()
