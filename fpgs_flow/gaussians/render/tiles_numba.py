"""Fast CPU rasterizer: per-tile Gaussian lists and fused numba kernels.

Gaussians are put in depth order (a radix sort of the float32 depths),
packed in that order, and binned into 16x16 pixel tiles with a stable
counting sort (no comparison sort of pairs), so each tile's list stays in
depth order; each pair gets one record, and the forward and backward kernels
(:mod:`.tiles_kernels`) read a tile's records as one contiguous run. The work
is the number of real pixel/Gaussian candidates instead of pixels x
tile-list length. Per-pair gradients are reduced per Gaussian sequentially,
so results are deterministic. Works in float32 and float64.

Reference: :func:`..pairs.rasterize_pairs` (pure torch) and
:func:`..dense.rasterize_dense` (brute force); tests compare all three.
"""

from __future__ import annotations

import os
import threading

import numba
import numpy as np
import torch
from numba import njit

from . import tiles_kernels as kern
from .tiles_kernels import _alpha, _tile_bounds, _window

TILE = 16

# numba's own work queue does not busy-wait after a parallel region (an
# OpenMP pool does, and then starves torch's OpenMP threads on small
# machines); it allows no concurrent launches, hence the lock.
if "NUMBA_THREADING_LAYER" not in os.environ:
    numba.config.THREADING_LAYER = "workqueue"
_LAUNCH_LOCK = threading.Lock()


@njit(cache=True, error_model="numpy")
def _reduce_pairs(pairs, g_mean_p, g_conic_p, g_opac_p, g_color_p, g_mean, g_conic, g_opac, g_color):
    for k in range(pairs.shape[0]):
        g = pairs[k]
        g_mean[g, 0] += g_mean_p[k, 0]
        g_mean[g, 1] += g_mean_p[k, 1]
        for j in range(3):
            g_conic[g, j] += g_conic_p[k, j]
        g_opac[g] += g_opac_p[k]
        for c in range(g_color_p.shape[1]):
            g_color[g, c] += g_color_p[k, c]


def _np(x: torch.Tensor) -> np.ndarray:
    return x.detach().contiguous().numpy()


def _records(pairs: np.ndarray, means2d: np.ndarray, conics: np.ndarray, opac: np.ndarray, bbox: np.ndarray,
             colors: np.ndarray) -> np.ndarray:
    rec = np.empty((pairs.shape[0], 10 + colors.shape[1]), colors.dtype)
    kern.pack(pairs, means2d, conics, opac, bbox, colors, rec)
    return rec


def _forward(means2d, conics, opac, colors, bbox, tile_start, pairs, width, height, tiles_x, tile, background,
             out, t_final, n_contrib) -> None:
    """Blend (the records packed, then the forward kernel): what the benchmarks time as the blend phase."""
    rec = _records(pairs, means2d, conics, opac, bbox, colors)
    kern.forward(rec, tile_start, width, height, tiles_x, tile, background, out, t_final, n_contrib)


def _depth_order(depths: np.ndarray) -> np.ndarray:
    """Stable front-to-back order: a radix sort of positive float32 depths
    (what every visible Gaussian has), else np.argsort."""
    n = depths.shape[0]
    if depths.dtype != np.float32 or n < 4096 or not depths.min() > 0:
        return np.argsort(depths, kind="stable").astype(np.int64)
    from .infer_kernels import radix_argsort

    order = np.empty(n, np.int64)
    radix_argsort(depths.view(np.uint32), numba.get_num_threads(), order, np.empty(n, np.int64),
                  np.empty(n, np.uint32), np.empty(n, np.uint32))
    return order


class _TileRasterize(torch.autograd.Function):
    @staticmethod
    def forward(ctx, means2d, conics, opacities, colors, depths, bbox, width, height, background):
        dt = colors.dtype
        tiles_x, tiles_y = -(-width // TILE), -(-height // TILE)
        with _LAUNCH_LOCK:  # the radix sort is a parallel kernel too
            order = _depth_order(_np(depths))
        # The kernels read the Gaussians in depth order, packed: each tile's
        # list is then ascending in memory (reading them through the order
        # cost most of the binning's time at 100k Gaussians).
        m2, cn, op, col = (np.take(_np(x), order, axis=0) for x in (means2d, conics, opacities, colors))
        bb = np.take(_np(bbox), order, axis=0).astype(np.int64, copy=False)
        n_ch = col.shape[1]
        out = np.empty((height, width, n_ch), col.dtype)
        t_final = np.empty((height, width), np.float64)
        n_contrib = np.empty((height, width), np.int64)
        bg = _np(background).astype(np.float64)
        with _LAUNCH_LOCK:
            tile_start, pairs, rec = kern.bin_records(bb, m2, cn, op, col, tiles_x, tiles_x * tiles_y, TILE)
            kern.forward(rec, tile_start, width, height, tiles_x, TILE, bg, out, t_final, n_contrib)
        ctx.save_for_backward(means2d, conics, opacities, colors)
        ctx.extra = (order, rec, bg, tile_start, pairs, t_final, n_contrib, width, height, tiles_x)
        alpha = torch.from_numpy((1.0 - t_final).astype(col.dtype))
        return torch.from_numpy(out).to(dt), alpha

    @staticmethod
    def backward(ctx, grad_out, grad_alpha):
        means2d, conics, opacities, colors = ctx.saved_tensors
        order, rec, bg, tile_start, pairs, t_final, n_contrib, width, height, tiles_x = ctx.extra
        n_pairs, n, n_ch = pairs.shape[0], order.shape[0], rec.shape[1] - 10
        dt = rec.dtype
        go = np.zeros((height, width, n_ch), dt) if grad_out is None else _np(grad_out).astype(dt, copy=False)
        ga = np.zeros((height, width), dt) if grad_alpha is None else _np(grad_alpha).astype(dt, copy=False)
        gm_p, gc_p = np.empty((n_pairs, 2), dt), np.empty((n_pairs, 3), dt)
        go_p, gcol_p = np.empty(n_pairs, dt), np.empty((n_pairs, n_ch), dt)
        with _LAUNCH_LOCK:
            kern.backward(rec, tile_start, width, height, tiles_x, TILE, bg, t_final, n_contrib, go, ga,
                          gm_p, gc_p, go_p, gcol_p)
        sorted_grads = (np.zeros((n, 2), dt), np.zeros((n, 3), dt), np.zeros(n, dt), np.zeros((n, n_ch), dt))
        _reduce_pairs(pairs, gm_p, gc_p, go_p, gcol_p, *sorted_grads)
        grads = []
        for a, like in zip(sorted_grads, (means2d, conics, opacities, colors)):
            full = np.empty_like(a)
            full[order] = a  # back from depth order to the caller's rows
            grads.append(torch.from_numpy(full).to(like.dtype))
        bg_grad = None
        if ctx.needs_input_grad[8]:
            # d out / d background = T_final per pixel.
            bg_grad = (grad_out * torch.from_numpy(t_final).to(grad_out.dtype)[..., None]).sum((0, 1))
        return (*grads, None, None, None, None, bg_grad)


def rasterize_tiles(means2d: torch.Tensor, conics: torch.Tensor, opacities: torch.Tensor, colors: torch.Tensor,
                    depths: torch.Tensor, bbox: torch.Tensor, width: int, height: int,
                    background: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Composite (M visible Gaussians) front to back; returns image (H, W, C)
    and alpha (H, W). CPU tensors only."""
    if means2d.shape[0] == 0:
        img = background.reshape(1, 1, -1).expand(height, width, -1).clone() + 0 * colors.sum()
        return img, torch.zeros(height, width, dtype=colors.dtype)
    n_ch = colors.shape[1]
    if n_ch < 4:  # the kernels take at least four channels
        pad = 4 - n_ch
        colors = torch.cat([colors, colors.new_zeros(colors.shape[0], pad)], 1)
        background = torch.cat([background, background.new_zeros(pad)])
    img, alpha = _TileRasterize.apply(means2d, conics, opacities, colors, depths, bbox, int(width), int(height), background)
    return img[..., :n_ch], alpha


def set_threads(n: int) -> None:
    """Use up to ``n`` threads in the kernels."""
    numba.set_num_threads(max(1, min(int(n), numba.config.NUMBA_NUM_THREADS)))


# the shared helpers are re-exported for render.work and the inference kernels
__all__ = ["TILE", "_alpha", "_depth_order", "_tile_bounds", "_window", "rasterize_tiles", "set_threads"]
