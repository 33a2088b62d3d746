"""Work counters of the numba tile rasterizer, for rooflines (issue 35).

Counting inside the forward kernel would slow every render, so the counts
come from a separate pass over the same intermediate arrays (the renderer's
depth order, the rows packed in it and binned by
:func:`.tiles_kernels.bin_records`, the kernel's per-pixel decisions), run
only when asked for. The counting kernel repeats
the forward kernel's tests (power > 0, alpha < 1/255, early termination at
T < 1e-4, the tile's early exit) without the colour arithmetic.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass
from typing import Any

import numpy as np
import torch
from numba import njit, prange

from .projection import T_MIN
from .tiles_kernels import bin_records
from .tiles_numba import _LAUNCH_LOCK, TILE, _alpha, _depth_order, _tile_bounds, _window


@dataclass(frozen=True)
class TileWork:
    """What one forward render of the tile rasterizer does."""

    projected: int  # Gaussians that survive the frustum cull (visible)
    pairs: int  # tile-Gaussian pairs: the length of the binned, depth-sorted list
    candidates: int  # pixel-Gaussian tests the kernel makes (inside a box, pixel not yet done)
    blends: int  # pixel-Gaussian pairs composited (alpha >= 1/255, before termination)
    list_prefix: int  # sum over pixels of n_contrib (what a pixel-major kernel walks)
    pixels: int

    def to_dict(self) -> dict[str, int]:
        return asdict(self)


@njit(parallel=True, cache=True, error_model="numpy")
def _count(means2d, conics, opac, bbox, tile_start, pairs, width, height, tiles_x, tile, tested, blended, prefix):
    for t in prange(tile_start.shape[0] - 1):
        x_lo, y_lo, x_hi, y_hi, tw, n_px = _tile_bounds(t, tiles_x, tile, width, height)
        trans = np.ones(n_px, np.float64)
        last = np.zeros(n_px, np.int64)
        done = np.zeros(n_px, np.bool_)
        n_done = 0
        n_test = 0
        n_blend = 0
        s, e = tile_start[t], tile_start[t + 1]
        for k in range(s, e):
            g = pairs[k]
            mx, my = means2d[g, 0], means2d[g, 1]
            ca, cb, cc, o = conics[g, 0], conics[g, 1], conics[g, 2], opac[g]
            px0, px1, py0, py1 = _window(bbox, g, x_lo, y_lo, x_hi, y_hi)
            for py in range(py0, py1):
                dy = my - (py + 0.5)
                for px in range(px0, px1):
                    li = (py - y_lo) * tw + (px - x_lo)
                    if done[li]:
                        continue
                    n_test += 1
                    alpha = _alpha(ca, cb, cc, o, mx - (px + 0.5), dy)
                    if alpha == 0.0:
                        continue
                    test_t = trans[li] * (1.0 - alpha)
                    if test_t < T_MIN:
                        done[li] = True
                        n_done += 1
                        continue
                    n_blend += 1
                    trans[li] = test_t
                    last[li] = k - s + 1
            if n_done == n_px:
                break
        tested[t] = n_test
        blended[t] = n_blend
        prefix[t] = last.sum()


def tile_work(means2d: torch.Tensor, conics: torch.Tensor, opacities: torch.Tensor, depths: torch.Tensor,
              bbox: torch.Tensor, width: int, height: int) -> TileWork:
    """The counts of :class:`TileWork` for the visible Gaussians as
    :func:`.tiles_numba.rasterize_tiles` receives them."""
    np_ = lambda x: x.detach().contiguous().numpy()
    tiles_x, tiles_y = -(-width // TILE), -(-height // TILE)
    n_tiles = tiles_x * tiles_y
    n = int(means2d.shape[0])
    if n == 0:
        return TileWork(0, 0, 0, 0, 0, width * height)
    with _LAUNCH_LOCK:  # the radix sort is a parallel kernel
        order = _depth_order(np_(depths))
    # as the renderer: rows packed in depth order, binned by the same kernel (no colours: records of 10 values)
    m2, cn, op = (np.take(np_(x), order, axis=0) for x in (means2d, conics, opacities))
    bb = np.take(np_(bbox), order, axis=0).astype(np.int64, copy=False)
    tested, blended, prefix = (np.zeros(n_tiles, np.int64) for _ in range(3))
    with _LAUNCH_LOCK:
        tile_start, pairs, _ = bin_records(bb, m2, cn, op, np.empty((n, 0), m2.dtype), tiles_x, n_tiles, TILE)
        _count(m2, cn, op, bb, tile_start, pairs, width, height, tiles_x, TILE, tested, blended, prefix)
    return TileWork(n, int(pairs.shape[0]), int(tested.sum()), int(blended.sum()), int(prefix.sum()), width * height)


def render_work(gaussians: Any, camera: Any, *, near: float = 0.01, instance_transforms: Any = None) -> TileWork:
    """The work of one numba render of ``gaussians`` (a GaussianTensors) seen
    from ``camera``: the same culling and projection as ``render()``."""
    from . import apply_instance_transforms
    from .projection import project

    with torch.no_grad():
        means, covars, _ = apply_instance_transforms(gaussians, instance_transforms)
        hidden = torch.isnan(means).any(-1)
        opac = torch.where(hidden, torch.zeros_like(gaussians.opacity_logits), torch.sigmoid(gaussians.opacity_logits))
        proj = project(torch.nan_to_num(means, nan=0.0), covars, opac, camera, near=near)
        idx = torch.nonzero(proj.visible, as_tuple=False)[:, 0]
        return tile_work(proj.means2d[idx], proj.conics[idx], opac[idx], proj.depths[idx], proj.bbox[idx],
                         int(camera.width), int(camera.height))


__all__ = ["TileWork", "render_work", "tile_work"]
