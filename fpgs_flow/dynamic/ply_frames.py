"""A 4D scene as a numbered sequence of standard .ply files, one per frame
(``frame_000000.ply``, ``frame_000001.ply``...): the layout SuperSplat and
other splat editors import as an animation.

Every file holds the same rows in the same order (static Gaussians, then
each instance's, as in the store), so row i is the same Gaussian in every
frame. An instance outside its annotated span keeps its rows, at the box of
the nearest end of its span and fully transparent, instead of being dropped
(as :func:`~fpgs_flow.dynamic.scene.world_gaussians_at` does for one .ply):
the vertex count is then the same in every file. Only one frame is held in
memory at a time.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import replace
from pathlib import Path

from ..gaussians.ply import write_tensors_ply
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


def ply_frame_name(i: int) -> str:
    """File name of the i-th file of a sequence (0-based, zero-padded)."""
    return f"frame_{i:06d}.ply"


def write_ply_sequence(gaussians, tracks: BoxTracks, frames: Sequence[float], out_dir: str | Path,
                       progress: Callable[[float, str], None] | None = None) -> list[Path]:
    """One .ply per frame of ``frames``, numbered 0, 1, 2... in that order
    (not by frame index: editors want consecutive numbers), into ``out_dir``.
    Returns the paths."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    paths = []
    for i, f in enumerate(frames):
        path = out / ply_frame_name(i)
        write_tensors_ply(gaussians_at_frame(gaussians, tracks, float(f)), path)
        paths.append(path)
        if progress is not None:
            progress((i + 1) / len(frames), f"wrote {path.name} (frame {f})")
    return paths
