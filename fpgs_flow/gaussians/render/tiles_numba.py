"""Fast CPU rasterizer: per-tile Gaussian lists and fused numba kernels.

Gaussians are binned into 16x16 pixel tiles with a stable counting sort (no
comparison sort of pairs) and each tile's list stays in depth order. Inside a
tile the loop is Gaussian-major: each Gaussian visits only the pixels of its
tight box, while per-pixel transmittance and colour accumulators keep every
pixel's compositing front to back (INRIA rules), so the work is the number of
real pixel/Gaussian candidates instead of pixels x tile-list length. The backward
pass replays each pixel back to front from the saved final transmittance and
last-contributor count (as the INRIA CUDA backward does, no autograd graph),
writes per-(tile, Gaussian) gradients without races (a pair belongs to one
tile, a tile to one thread) and reduces them per Gaussian sequentially, so
results are deterministic. Works in float32 and float64.

Reference: :func:`..pairs.rasterize_pairs` (pure torch) and
:func:`..dense.rasterize_dense` (brute force); tests compare all three.
"""

from __future__ import annotations

import math
import os
import threading

import numba
import numpy as np
import torch
from numba import njit, prange

from .projection import ALPHA_MAX, ALPHA_MIN, T_MIN

TILE = 16

# numba's own work queue does not busy-wait after a parallel region (an
# OpenMP pool does, and then starves torch's OpenMP threads on small
# machines); it allows no concurrent launches, hence the lock.
if "NUMBA_THREADING_LAYER" not in os.environ:
    numba.config.THREADING_LAYER = "workqueue"
_LAUNCH_LOCK = threading.Lock()


@njit(cache=True, error_model="numpy")
def _bin_tiles(bbox: np.ndarray, order: np.ndarray, tiles_x: int, n_tiles: int, tile: int):
    counts = np.zeros(n_tiles + 1, np.int64)
    for oi in range(order.shape[0]):
        g = order[oi]
        for ty in range(bbox[g, 1] // tile, bbox[g, 3] // tile + 1):
            for tx in range(bbox[g, 0] // tile, bbox[g, 2] // tile + 1):
                counts[ty * tiles_x + tx + 1] += 1
    for t in range(n_tiles):
        counts[t + 1] += counts[t]
    fill = counts[:-1].copy()
    pairs = np.empty(counts[n_tiles], np.int32)
    for oi in range(order.shape[0]):
        g = order[oi]
        for ty in range(bbox[g, 1] // tile, bbox[g, 3] // tile + 1):
            for tx in range(bbox[g, 0] // tile, bbox[g, 2] // tile + 1):
                t = ty * tiles_x + tx
                pairs[fill[t]] = g
                fill[t] += 1
    return counts, pairs


@njit(cache=True, inline="always")
def _tile_bounds(t, tiles_x, tile, width, height):
    """Pixel bounds [x_lo, x_hi) x [y_lo, y_hi) of tile ``t`` (clipped at the
    image edge), its width in pixels and its pixel count."""
    x_lo, y_lo = (t % tiles_x) * tile, (t // tiles_x) * tile
    x_hi, y_hi = min(x_lo + tile, width), min(y_lo + tile, height)
    return x_lo, y_lo, x_hi, y_hi, x_hi - x_lo, (x_hi - x_lo) * (y_hi - y_lo)


@njit(cache=True, inline="always")
def _window(bbox, g, x_lo, y_lo, x_hi, y_hi):
    """The pixels of Gaussian ``g``'s box inside the tile: x range, y range."""
    return (max(bbox[g, 0], x_lo), min(bbox[g, 2], x_hi - 1) + 1,
            max(bbox[g, 1], y_lo), min(bbox[g, 3], y_hi - 1) + 1)


@njit(cache=True, inline="always")
def _alpha(ca, cb, cc, o, dx, dy):
    """The alpha of a Gaussian (conic ``ca, cb, cc``, opacity ``o``) at the
    offset ``dx, dy`` of a pixel centre from its mean, capped at ALPHA_MAX;
    0.0 where the power is positive or the alpha under 1/255 (not blended)."""
    power = -0.5 * (ca * dx * dx + cc * dy * dy) - cb * dx * dy
    if power > 0.0:
        return 0.0
    alpha = min(ALPHA_MAX, o * math.exp(power))
    return alpha if alpha >= ALPHA_MIN else 0.0


@njit(parallel=True, cache=True, error_model="numpy")
def _forward(means2d, conics, opac, colors, bbox, tile_start, pairs, width, height, tiles_x, tile, background,
             out, t_final, n_contrib):
    n_ch = colors.shape[1]
    for t in prange(tile_start.shape[0] - 1):
        x_lo, y_lo, x_hi, y_hi, tw, n_px = _tile_bounds(t, tiles_x, tile, width, height)
        trans = np.ones(n_px, np.float64)
        acc = np.zeros((n_px, n_ch), np.float64)
        last = np.zeros(n_px, np.int64)
        done = np.zeros(n_px, np.bool_)
        n_done = 0
        s, e = tile_start[t], tile_start[t + 1]
        # Gaussian-major inside the tile: each Gaussian only visits the pixels
        # of its box; every pixel still sees its Gaussians front to back.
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
                    alpha = _alpha(ca, cb, cc, o, mx - (px + 0.5), dy)
                    if alpha == 0.0:
                        continue
                    test_t = trans[li] * (1.0 - alpha)
                    if test_t < T_MIN:
                        done[li] = True
                        n_done += 1
                        continue
                    w = alpha * trans[li]
                    for c in range(n_ch):
                        acc[li, c] += colors[g, c] * w
                    trans[li] = test_t
                    last[li] = k - s + 1
            if n_done == n_px:
                break
        for py in range(y_lo, y_hi):
            for px in range(x_lo, x_hi):
                li = (py - y_lo) * tw + (px - x_lo)
                for c in range(n_ch):
                    out[py, px, c] = acc[li, c] + trans[li] * background[c]
                t_final[py, px] = trans[li]
                n_contrib[py, px] = last[li]


@njit(parallel=True, cache=True, error_model="numpy")
def _backward(means2d, conics, opac, colors, bbox, tile_start, pairs, width, height, tiles_x, tile, background,
              t_final, n_contrib, grad_out, grad_alpha, g_mean, g_conic, g_opac, g_color):
    n_ch = colors.shape[1]
    for t in prange(tile_start.shape[0] - 1):
        x_lo, y_lo, x_hi, y_hi, tw, n_px = _tile_bounds(t, tiles_x, tile, width, height)
        trans = np.empty(n_px, np.float64)
        accum = np.zeros((n_px, n_ch), np.float64)
        last_color = np.zeros((n_px, n_ch), np.float64)
        last_alpha = np.zeros(n_px, np.float64)
        coef = np.empty(n_px, np.float64)  # (dL/dalpha_out - bg . dL/dout) * T_final
        gcol = np.zeros(n_ch, np.float64)
        max_contrib = 0
        for py in range(y_lo, y_hi):
            for px in range(x_lo, x_hi):
                li = (py - y_lo) * tw + (px - x_lo)
                trans[li] = t_final[py, px]
                bg_dot = 0.0
                for c in range(n_ch):
                    bg_dot += background[c] * grad_out[py, px, c]
                coef[li] = (grad_alpha[py, px] - bg_dot) * t_final[py, px]
                max_contrib = max(max_contrib, n_contrib[py, px])
        s = tile_start[t]
        # Back to front, replaying the forward decisions exactly.
        for k in range(s + max_contrib - 1, s - 1, -1):
            g = pairs[k]
            kl = k - s
            mx, my = means2d[g, 0], means2d[g, 1]
            ca, cb, cc, o = conics[g, 0], conics[g, 1], conics[g, 2], opac[g]
            gmx = gmy = gca = gcb = gcc = gop = 0.0
            gcol[:] = 0.0
            px0, px1, py0, py1 = _window(bbox, g, x_lo, y_lo, x_hi, y_hi)
            for py in range(py0, py1):
                dy = my - (py + 0.5)
                for px in range(px0, px1):
                    if kl >= n_contrib[py, px]:
                        continue
                    li = (py - y_lo) * tw + (px - x_lo)
                    dx = mx - (px + 0.5)
                    power = -0.5 * (ca * dx * dx + cc * dy * dy) - cb * dx * dy
                    if power > 0.0:
                        continue
                    gauss = math.exp(power)
                    raw = o * gauss
                    alpha = min(ALPHA_MAX, raw)
                    if alpha < ALPHA_MIN:
                        continue
                    tr = trans[li] / (1.0 - alpha)
                    trans[li] = tr
                    w = alpha * tr
                    la = last_alpha[li]
                    d_alpha = 0.0
                    for c in range(n_ch):
                        go = grad_out[py, px, c]
                        gcol[c] += w * go
                        acc_c = la * last_color[li, c] + (1.0 - la) * accum[li, c]
                        accum[li, c] = acc_c
                        last_color[li, c] = colors[g, c]
                        d_alpha += (colors[g, c] - acc_c) * go
                    d_alpha = d_alpha * tr + coef[li] / (1.0 - alpha)
                    last_alpha[li] = alpha
                    if raw >= ALPHA_MAX:
                        continue  # clamped: no gradient to opacity or shape
                    gop += gauss * d_alpha
                    d_power = raw * d_alpha
                    gmx -= d_power * (ca * dx + cb * dy)
                    gmy -= d_power * (cb * dx + cc * dy)
                    gca -= 0.5 * d_power * dx * dx
                    gcb -= d_power * dx * dy
                    gcc -= 0.5 * d_power * dy * dy
            g_mean[k, 0] = gmx
            g_mean[k, 1] = gmy
            g_conic[k, 0] = gca
            g_conic[k, 1] = gcb
            g_conic[k, 2] = gcc
            g_opac[k] = gop
            for c in range(n_ch):
                g_color[k, c] = gcol[c]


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


class _TileRasterize(torch.autograd.Function):
    @staticmethod
    def forward(ctx, means2d, conics, opacities, colors, depths, bbox, width, height, background):
        dt = colors.dtype
        tiles_x, tiles_y = -(-width // TILE), -(-height // TILE)
        m2, cn, op, col = _np(means2d), _np(conics), _np(opacities), _np(colors)
        bb = _np(bbox).astype(np.int64, copy=False)
        order = np.argsort(_np(depths), kind="stable").astype(np.int64)
        tile_start, pairs = _bin_tiles(bb, order, tiles_x, tiles_x * tiles_y, TILE)
        n_ch = col.shape[1]
        out = np.empty((height, width, n_ch), col.dtype)
        t_final = np.empty((height, width), np.float64)
        n_contrib = np.empty((height, width), np.int64)
        bg = _np(background).astype(np.float64)
        with _LAUNCH_LOCK:
            _forward(m2, cn, op, col, bb, tile_start, pairs, width, height, tiles_x, TILE, bg, out, t_final, n_contrib)
        ctx.save_for_backward(means2d, conics, opacities, colors, bbox, background)
        ctx.extra = (tile_start, pairs, t_final, n_contrib, width, height, tiles_x)
        alpha = torch.from_numpy((1.0 - t_final).astype(col.dtype))
        return torch.from_numpy(out).to(dt), alpha

    @staticmethod
    def backward(ctx, grad_out, grad_alpha):
        means2d, conics, opacities, colors, bbox, background = ctx.saved_tensors
        tile_start, pairs, t_final, n_contrib, width, height, tiles_x = ctx.extra
        m2, cn, op, col = _np(means2d), _np(conics), _np(opacities), _np(colors)
        bb = _np(bbox).astype(np.int64, copy=False)
        n_pairs, n, n_ch = pairs.shape[0], col.shape[0], col.shape[1]
        dt = np.float64 if col.dtype == np.float64 else np.float32
        go = np.zeros((height, width, n_ch), dt) if grad_out is None else _np(grad_out).astype(dt, copy=False)
        ga = np.zeros((height, width), dt) if grad_alpha is None else _np(grad_alpha).astype(dt, copy=False)
        gm_p, gc_p = np.zeros((n_pairs, 2), dt), np.zeros((n_pairs, 3), dt)
        go_p, gcol_p = np.zeros(n_pairs, dt), np.zeros((n_pairs, n_ch), dt)
        with _LAUNCH_LOCK:
            _backward(m2, cn, op, col, bb, tile_start, pairs, width, height, tiles_x, TILE,
                      _np(background).astype(np.float64), t_final, n_contrib, go, ga, gm_p, gc_p, go_p, gcol_p)
        gm, gc = np.zeros((n, 2), dt), np.zeros((n, 3), dt)
        gop, gcol = np.zeros(n, dt), np.zeros((n, n_ch), dt)
        _reduce_pairs(pairs, gm_p, gc_p, go_p, gcol_p, gm, gc, gop, gcol)
        bg_grad = None
        if ctx.needs_input_grad[8]:
            # d out / d background = T_final per pixel.
            bg_grad = (grad_out * torch.from_numpy(t_final).to(grad_out.dtype)[..., None]).sum((0, 1))
        t = lambda a, like: torch.from_numpy(a).to(like.dtype)  # noqa: E731
        return (t(gm, means2d), t(gc, conics), t(gop, opacities), t(gcol, colors), None, None, None, None, bg_grad)


def rasterize_tiles(means2d: torch.Tensor, conics: torch.Tensor, opacities: torch.Tensor, colors: torch.Tensor,
                    depths: torch.Tensor, bbox: torch.Tensor, width: int, height: int,
                    background: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Composite (M visible Gaussians) front to back; returns image (H, W, C)
    and alpha (H, W). CPU tensors only."""
    if means2d.shape[0] == 0:
        img = background.reshape(1, 1, -1).expand(height, width, -1).clone() + 0 * colors.sum()
        return img, torch.zeros(height, width, dtype=colors.dtype)
    return _TileRasterize.apply(means2d, conics, opacities, colors, depths, bbox, int(width), int(height), background)


def set_threads(n: int) -> None:
    """Use up to ``n`` threads in the kernels."""
    numba.set_num_threads(max(1, min(int(n), numba.config.NUMBA_NUM_THREADS)))
