"""A 4D scene as a numbered sequence of standard .ply files, one per frame
(``frame_000000.ply``, ``frame_000001.ply``...): the layout SuperSplat and
other splat editors import as an animation.

Every file holds the same rows in the same order (static Gaussians, then
each instance's, as in the store), so row i is the same Gaussian in every
frame. An instance outside its annotated span keeps its rows, at the box of
the nearest end of its span and fully transparent, instead of being dropped
(as :func:`~fpgs_flow.dynamic.scene.world_gaussians_at` does for one .ply):
the vertex count is then the same in every file.

The scene is placed and written part by part (:func:`write_placed_ply`),
from tensors or straight from a store: only one part of one frame is held
placed, and a store is never read whole.
"""

from __future__ import annotations

from collections.abc import Callable, Collection, Iterator, Sequence
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np

from ..gaussians.layout import DEFAULT_CHUNK_ROWS
from ..gaussians.ply import write_tensor_parts_ply
from ..gaussians.store import GaussianStore
from ..gaussians.tensors import GaussianTensors
from .boxes import BoxTracks
from .scene import world_gaussians_at

#: opacity logit of an instance that is not in the scene at a frame:
#: sigmoid(-30) ~ 1e-13, far below the 1/255 every rasteriser skips
HIDDEN_OPACITY_LOGIT = -30.0


def gaussians_at_frame(gaussians, tracks: BoxTracks, frame: float):
    """Static + dynamic Gaussians placed in the world at ``frame`` with every
    row of a tracked instance kept (see the module doc); rows of instance ids
    without a track are dropped, the same ones at every frame."""
    import torch

    present = tracks.transforms_at(frame)
    transforms, absent = dict(present), []
    for inst, tr in tracks.tracks.items():
        if inst not in present:
            lo, hi = tr.span
            transforms[inst] = tr.box_at(lo if frame < lo else hi)
            absent.append(inst)
    placed = world_gaussians_at(gaussians, transforms)
    if absent and placed.instance_ids is not None:
        hide = torch.isin(placed.instance_ids, torch.tensor(absent, dtype=placed.instance_ids.dtype))
        hidden = torch.where(hide, torch.full_like(placed.opacity_logits, HIDDEN_OPACITY_LOGIT), placed.opacity_logits)
        placed = replace(placed, opacity_logits=hidden)  # a copy: the caller's tensors stay as they were
    return placed


#: what a .ply holds of a store (no latents: they are not written)
PLY_FIELDS = ("means", "quats", "log_scales", "opacity_logits", "sh_dc", "sh_rest", "instance_id")


def _parts(source: GaussianTensors | GaussianStore, rows: int) -> Iterator[GaussianTensors]:
    if isinstance(source, GaussianStore):
        names = [f for f in PLY_FIELDS if f in source.fields]
        for _, _, chunk in source.iter_chunks(names, rows):
            yield GaussianTensors.from_arrays(chunk)
    else:
        for a in range(0, source.n, rows):
            yield GaussianTensors(*(None if t is None else t[a:a + rows] for t in (
                source.means, source.quats, source.log_scales, source.opacity_logits, source.sh, source.latents,
                source.instance_ids, source.block_ids)))


def _instance_ids(source: GaussianTensors | GaussianStore, rows: int) -> Iterator[np.ndarray | None]:
    if isinstance(source, GaussianStore):
        if "instance_id" not in source.fields:
            yield None
            return
        for _, _, chunk in source.iter_chunks(["instance_id"], rows):
            yield chunk["instance_id"]
    else:
        yield None if source.instance_ids is None else source.instance_ids.cpu().numpy()


def write_placed_ply(source: GaussianTensors | GaussianStore, path: str | Path,
                     place: Callable[[GaussianTensors], Any], kept: Collection[int],
                     rows: int = DEFAULT_CHUNK_ROWS) -> int:
    """A .ply of ``place`` applied to ``rows`` rows of ``source`` at a time
    (a store is read part by part); ``place`` keeps the static rows and
    those of the instances in ``kept``, which gives the header's count
    before anything is placed (from the ``instance_id`` column alone).
    Returns the number of rows written."""
    ids = np.asarray(sorted(int(i) for i in kept), np.int64)
    n = 0
    for c in _instance_ids(source, rows):  # None: no instance ids, every row static
        n += source.n if c is None else int(((c < 0) | np.isin(c, ids)).sum())
    return write_tensor_parts_ply((place(g) for g in _parts(source, rows)), path, n, source.sh_degree)


def write_scene_ply(source: GaussianTensors | GaussianStore, tracks: BoxTracks, frame: float, path: str | Path,
                    rows: int = DEFAULT_CHUNK_ROWS) -> int:
    """``scene.ply``: the static Gaussians and the instances with a box at
    ``frame``, placed there (:func:`world_gaussians_at`), streamed."""
    tf = tracks.transforms_at(float(frame))
    return write_placed_ply(source, path, lambda g: world_gaussians_at(g, tf), tf, rows)


def ply_frame_name(i: int) -> str:
    """File name of the i-th file of a sequence (0-based, zero-padded)."""
    return f"frame_{i:06d}.ply"


def write_ply_sequence(gaussians: GaussianTensors | GaussianStore, tracks: BoxTracks, frames: Sequence[float],
                       out_dir: str | Path, progress: Callable[[float, str], None] | None = None) -> list[Path]:
    """One .ply per frame of ``frames``, numbered 0, 1, 2... in that order
    (not by frame index: editors want consecutive numbers), into ``out_dir``;
    ``gaussians``: tensors, or a store read part by part for each file.
    Returns the paths."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    paths = []
    for i, f in enumerate(frames):
        path = out / ply_frame_name(i)
        write_placed_ply(gaussians, path, lambda g, f=float(f): gaussians_at_frame(g, tracks, f), tracks.tracks)
        paths.append(path)
        if progress is not None:
            progress((i + 1) / len(frames), f"wrote {path.name} (frame {f})")
    return paths
