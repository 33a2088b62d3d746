"""Subsampling a Gaussian scene to what a browser can draw, streaming.

A scene is read chunk by chunk (:meth:`GaussianStore.iter_chunks`, or the
rows of a memory-mapped .ply) and only the ``budget`` most important
Gaussians are kept: importance is opacity times projected size, the area
of the Gaussian's two largest axes over the squared distance to the
nearest dataset camera (where the viewer starts; without cameras, the
area alone). Moving instances (``instance_id >= 0``) are always kept: they
are few, and their scales are in box space. Memory holds the kept rows
plus at most one budget of candidates and one chunk, whatever the scene's
size.
"""

from __future__ import annotations

from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from fpgs_flow.errors import UserInputError

#: Gaussians sent to the browser by default: 1M splats are a 32 MB buffer
#: that WebGL sorts and draws interactively on a laptop GPU, and in seconds
#: under software rendering (SwiftShader).
DEFAULT_BUDGET = 1_000_000
MIN_BUDGET = 1_000
MAX_BUDGET = 10_000_000
#: what the viewer reads of each Gaussian
FIELDS = ("means", "quats", "log_scales", "opacity_logits", "sh_dc", "instance_id")
_PLY_COLUMNS = {"means": ["x", "y", "z"], "quats": ["rot_0", "rot_1", "rot_2", "rot_3"],
                "log_scales": ["scale_0", "scale_1", "scale_2"], "opacity_logits": ["opacity"],
                "sh_dc": ["f_dc_0", "f_dc_1", "f_dc_2"]}


@dataclass
class SplatRows:
    """The kept Gaussians of one scene: their row numbers in the source and
    the fields the viewer draws from (numpy, float32 / int32)."""

    index: np.ndarray  # (K,) int64, ascending
    means: np.ndarray
    quats: np.ndarray
    log_scales: np.ndarray
    opacity_logits: np.ndarray
    sh_dc: np.ndarray
    instance_id: np.ndarray
    total: int  # rows in the source
    score: np.ndarray | None = None  # importance of each row (see :func:`importance`)

    @property
    def n(self) -> int:
        return int(len(self.index))

    def where(self, mask: np.ndarray) -> SplatRows:
        return SplatRows(self.index[mask], *(getattr(self, f)[mask] for f in FIELDS), total=self.total,
                         score=None if self.score is None else self.score[mask])

    def sorted_by_row(self) -> SplatRows:
        return self.where(np.argsort(self.index, kind="stable"))


def concat_rows(parts: Sequence[SplatRows]) -> SplatRows:
    """The rows of several disjoint selections of one source, ascending."""
    scores = [p.score for p in parts]
    rows = SplatRows(np.concatenate([p.index for p in parts]),
                     *(np.concatenate([getattr(p, f) for p in parts]) for f in FIELDS), total=parts[0].total,
                     score=None if any(s is None for s in scores) else np.concatenate(scores))
    return rows.sorted_by_row()


class PlySource:
    """A 3DGS .ply read in row chunks through a memory map (as a store)."""

    def __init__(self, path: str | Path) -> None:
        from plyfile import PlyData

        self.path = Path(path)
        try:
            self._vertex = PlyData.read(str(self.path), mmap="r")["vertex"].data
        except Exception as exc:  # plyfile raises several types for a bad file
            raise UserInputError(f"{self.path}: not a readable 3DGS .ply ({exc})") from exc
        missing = [c for cols in _PLY_COLUMNS.values() for c in cols if c not in (self._vertex.dtype.names or ())]
        if missing:
            raise UserInputError(f"{self.path}: not a 3DGS .ply, missing vertex properties: {', '.join(missing)}")

    @property
    def n(self) -> int:
        return int(len(self._vertex))

    def read(self, fields: Sequence[str], start: int = 0, stop: int | None = None) -> dict[str, np.ndarray]:
        block = self._vertex[start:self.n if stop is None else stop]
        out = {}
        for f in fields:
            if f == "instance_id":
                out[f] = np.full(len(block), -1, np.int32)
            else:
                cols = [np.asarray(block[c], np.float32) for c in _PLY_COLUMNS[f]]
                out[f] = cols[0] if f == "opacity_logits" else np.stack(cols, axis=1)
        return out

    def iter_chunks(self, fields: Sequence[str], rows: int = 65_536) -> Iterator[tuple[int, int, dict[str, np.ndarray]]]:
        for start in range(0, self.n, rows):
            stop = min(start + rows, self.n)
            yield start, stop, self.read(fields, start, stop)


def open_scene(path: str | Path):
    """A Gaussian store (folder, or an artifact holding one) or a .ply file."""
    from fpgs_flow.gaussians.store import GaussianStore, store_folder

    p = Path(path)
    if p.is_file() and p.suffix.lower() == ".ply":
        return PlySource(p)
    if not p.exists():
        raise FileNotFoundError(f"{p}: no Gaussian store or .ply there")
    return GaussianStore.open(store_folder(p), "r")


def importance(chunk: dict[str, np.ndarray], cameras=None) -> np.ndarray:
    """Opacity x projected area of each Gaussian (inf for moving instances).
    ``cameras``: a scipy cKDTree of the camera centres, or None."""
    from fpgs_flow.gaussians.lod import importance as opacity_times_area

    score = opacity_times_area(chunk["log_scales"], chunk["opacity_logits"])
    if cameras is not None:
        dist, _ = cameras.query(chunk["means"].astype(np.float64))
        score = score / np.maximum(dist, 1e-3) ** 2
    score = np.nan_to_num(score, nan=0.0, posinf=0.0)
    score[chunk["instance_id"] >= 0] = np.inf
    return score


def select(source, budget: int, camera_centres: np.ndarray | None = None, rows: int | None = None,
           every: int = 1) -> SplatRows:
    """The ``budget`` most important Gaussians of ``source`` (see the module
    doc), streamed through its chunks; all of them when it has no more.
    ``every``: read only every so many chunks (a quick first pick of a large
    scene; a spatially sorted store is sampled evenly in space)."""
    if not MIN_BUDGET <= budget <= MAX_BUDGET:
        raise UserInputError(f"budget {budget} is outside {MIN_BUDGET}..{MAX_BUDGET}")
    tree = None
    if camera_centres is not None and len(camera_centres):
        from scipy.spatial import cKDTree

        tree = cKDTree(np.asarray(camera_centres, np.float64))
    parts: list[tuple[np.ndarray, np.ndarray, dict[str, np.ndarray]]] = []
    held, floor = 0, -np.inf
    step = int(rows or 65_536)
    for start in range(0, source.n, step * every):
        stop = min(start + step, source.n)
        chunk = source.read(list(FIELDS), start, stop)
        idx = np.arange(start, stop, dtype=np.int64)
        score = importance(chunk, tree)  # also when all are kept: it orders the viewer's refinement
        sel = score >= floor  # rows below the current k-th best never make it
        parts.append((idx[sel], score[sel], {f: chunk[f][sel] for f in FIELDS}))
        held += int(sel.sum())
        if held > 2 * budget:
            parts = [_top(parts, budget)]
            floor, held = float(parts[0][1].min()), budget
    if not parts:
        parts = [(np.zeros(0, np.int64), np.zeros(0), {f: np.zeros((0,), np.float32) for f in FIELDS})]
    idx, score, data = _concat(parts)
    if len(idx) > budget:
        idx, score, data = _concat([_top([(idx, score, data)], budget)])
    order = np.argsort(idx, kind="stable")
    return SplatRows(idx[order], *(np.ascontiguousarray(data[f][order]) for f in FIELDS), total=source.n,
                     score=score[order])


def colours_at(source, index: np.ndarray, rows: int | None = None) -> np.ndarray:
    """The ``sh_dc`` rows of ``source`` at the ascending row numbers ``index``,
    streamed (a stylised store shares its scene's geometry: only colours
    are read)."""
    out = np.empty((len(index), 3), np.float32)
    for start, stop, chunk in source.iter_chunks(["sh_dc"], rows or 65_536):
        lo, hi = np.searchsorted(index, [start, stop])
        out[lo:hi] = chunk["sh_dc"][index[lo:hi] - start]
    return out


def _concat(parts):
    idx = np.concatenate([p[0] for p in parts])
    score = np.concatenate([p[1] for p in parts])
    data = {f: np.concatenate([p[2][f] for p in parts]) for f in FIELDS}
    return idx, score, data


def _top(parts, k: int):
    idx, score, data = _concat(parts)
    if len(idx) <= k:
        return idx, score, data
    best = np.argpartition(-score, k - 1)[:k]
    return idx[best], score[best], {f: v[best] for f, v in data.items()}
