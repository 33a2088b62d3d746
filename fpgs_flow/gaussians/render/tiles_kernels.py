"""The tile rasterizer's numba kernels (:mod:`.tiles_numba` bins and calls them).

Both kernels read one record per tile-Gaussian pair (:func:`pack`), each
tile's in depth order. Inside a tile the loop is Gaussian-major: each
Gaussian visits only the pixels of its box, while per-pixel transmittance and
colour accumulators keep every pixel's compositing front to back (INRIA
rules). exp(power) is not evaluated per pixel: over a window the power is a
quadratic in the pixel offsets, so it steps by ratios (:func:`_pair_start`,
:func:`_row_start`; a few exps a pair, exact to float64 rounding). The
backward pass replays each pixel back to front from the saved final
transmittance and last-contributor count (as the INRIA CUDA backward does, no
autograd graph) and writes per-pair gradients without races (a pair belongs
to one tile, a tile to one thread).
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit, prange

from .projection import ALPHA_MAX, ALPHA_MIN, T_MIN

#: |exponent| past which a window's rows take exp per pixel (the ratios could under/overflow)
_REC_LIMIT = 300.0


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


@njit(cache=True, inline="always")
def _row_start(ca, cb, cc, dx, dy):
    """The power at a row's first pixel (offset ``dx, dy`` from the mean) and
    its increment to the next pixel; along a row the power is a parabola, so
    exp(power) steps by a ratio that itself steps by exp(-ca): two exps a
    row instead of one a pixel. ``exact``: the recurrence could under- or
    overflow (far tails), so that row takes exp per pixel."""
    power = -0.5 * (ca * dx * dx + cc * dy * dy) - cb * dx * dy
    step = ca * dx - 0.5 * ca + cb * dy
    exact = power < -_REC_LIMIT or abs(step) > _REC_LIMIT
    return math.exp(power), math.exp(step), exact


@njit(cache=True, inline="always")
def _pair_start(ca, cb, cc, dx, dy, n_x, n_y):
    """The recurrence down the rows of a window (first pixel at offset ``dx,
    dy``, ``n_x`` by ``n_y`` pixels): exp(power) at the first row's first pixel,
    its ratio to the next pixel, its ratio to the next row's first pixel, and
    the factors that step the ratios from row to row (the power is a
    quadratic in dx, dy). ``ok`` false where a corner of the window is far
    enough in the tails for the products to under- or overflow: then every
    row starts afresh (_row_start)."""
    ex, ey = dx - (n_x - 1), dy - (n_y - 1)  # the far corner
    p_min = -0.5 * max(max(ca * dx * dx + cc * dy * dy + 2 * cb * dx * dy, ca * ex * ex + cc * dy * dy + 2 * cb * ex * dy),
                       max(ca * dx * dx + cc * ey * ey + 2 * cb * dx * ey, ca * ex * ex + cc * ey * ey + 2 * cb * ex * ey))
    h_max = max(max(abs(ca * dx - 0.5 * ca + cb * dy), abs(ca * ex - 0.5 * ca + cb * dy)),
                max(abs(ca * dx - 0.5 * ca + cb * ey), abs(ca * ex - 0.5 * ca + cb * ey)))
    v_max = max(abs(cc * dy - 0.5 * cc + cb * dx), abs(cc * ey - 0.5 * cc + cb * dx))
    ok = p_min > -_REC_LIMIT and h_max < _REC_LIMIT and v_max < _REC_LIMIT
    gauss, ratio, _ = _row_start(ca, cb, cc, dx, dy)
    return ok, gauss, ratio, math.exp(cc * dy - 0.5 * cc + cb * dx), math.exp(-cb), math.exp(-cc)


@njit(cache=True, inline="always")
def _record(rec, k, x_lo, y_lo, x_hi, y_hi):
    """Pair ``k``'s screen mean, conic and opacity (float64: ratios of
    float32 exps drift past the alpha tests within a few pixels) and its
    window in the tile (as _window)."""
    px0, px1 = max(int(rec[k, 6]), x_lo), min(int(rec[k, 8]), x_hi - 1) + 1
    py0, py1 = max(int(rec[k, 7]), y_lo), min(int(rec[k, 9]), y_hi - 1) + 1
    return (np.float64(rec[k, 0]), np.float64(rec[k, 1]), np.float64(rec[k, 2]), np.float64(rec[k, 3]),
            np.float64(rec[k, 4]), np.float64(rec[k, 5]), px0, px1, py0, py1)


@njit(cache=True, inline="always")
def _gauss(ca, cb, cc, dx, dy):
    """exp(power) at offset ``dx, dy``; 2.0 (not blended) where the power is positive."""
    power = -0.5 * (ca * dx * dx + cc * dy * dy) - cb * dx * dy
    return math.exp(power) if power <= 0.0 else 2.0


@njit(cache=True, inline="always")
def _first4(rec, k):
    """The first four channels of pair ``k`` (RGB | depth: the kernels keep
    them in registers; further channels go through loops; at least 4 channels)."""
    return np.float64(rec[k, 10]), np.float64(rec[k, 11]), np.float64(rec[k, 12]), np.float64(rec[k, 13])


@njit(cache=True, error_model="numpy")
def bin_records(bbox, means2d, conics, opac, colors, tiles_x, n_tiles, tile):
    """Bin the Gaussians (rows in depth order) into tiles: tile_start (T + 1,),
    the Gaussian of each pair and its record (:func:`pack`'s layout), all
    from one count and one fill pass over the rows in order (each tile's
    pairs stay in depth order; the reads are sequential)."""
    n, n_ch = bbox.shape[0], colors.shape[1]
    counts = np.zeros(n_tiles + 1, np.int64)
    for g in range(n):
        for ty in range(bbox[g, 1] // tile, bbox[g, 3] // tile + 1):
            for tx in range(bbox[g, 0] // tile, bbox[g, 2] // tile + 1):
                counts[ty * tiles_x + tx + 1] += 1
    for t in range(n_tiles):
        counts[t + 1] += counts[t]
    fill = counts[:-1].copy()
    pairs = np.empty(counts[n_tiles], np.int32)
    rec = np.empty((counts[n_tiles], 10 + n_ch), colors.dtype)
    for g in range(n):
        for ty in range(bbox[g, 1] // tile, bbox[g, 3] // tile + 1):
            for tx in range(bbox[g, 0] // tile, bbox[g, 2] // tile + 1):
                t = ty * tiles_x + tx
                q = fill[t]
                fill[t] = q + 1
                pairs[q] = g
                rec[q, 0], rec[q, 1] = means2d[g, 0], means2d[g, 1]
                rec[q, 2], rec[q, 3], rec[q, 4], rec[q, 5] = conics[g, 0], conics[g, 1], conics[g, 2], opac[g]
                rec[q, 6], rec[q, 7], rec[q, 8], rec[q, 9] = bbox[g, 0], bbox[g, 1], bbox[g, 2], bbox[g, 3]
                for c in range(n_ch):
                    rec[q, 10 + c] = colors[g, c]
    return counts, pairs, rec


@njit(parallel=True, cache=True)
def pack(pairs, means2d, conics, opac, bbox, colors, rec):
    """One record per tile-Gaussian pair, in tile order (each tile's
    Gaussians are then one contiguous run for both kernels): screen mean,
    conic, opacity, box x0, y0, x1, y1, values."""
    for k in prange(pairs.shape[0]):
        g = pairs[k]
        rec[k, 0], rec[k, 1] = means2d[g, 0], means2d[g, 1]
        rec[k, 2], rec[k, 3], rec[k, 4], rec[k, 5] = conics[g, 0], conics[g, 1], conics[g, 2], opac[g]
        for j in range(4):
            rec[k, 6 + j] = bbox[g, j]
        for c in range(colors.shape[1]):
            rec[k, 10 + c] = colors[g, c]


@njit(parallel=True, cache=True, error_model="numpy")
def forward(rec, tile_start, width, height, tiles_x, tile, background, out, t_final, n_contrib):
    n_ch = rec.shape[1] - 10
    for t in prange(tile_start.shape[0] - 1):
        x_lo, y_lo, x_hi, y_hi, tw, n_px = _tile_bounds(t, tiles_x, tile, width, height)
        trans = np.ones(n_px, np.float64)
        acc = np.zeros((n_px, n_ch), np.float64)
        last = np.zeros(n_px, np.int64)
        done_rows = np.zeros(y_hi - y_lo, np.int64)  # bit x - x_lo: pixel x of the row has terminated
        n_done = 0
        s, e = tile_start[t], tile_start[t + 1]
        # Gaussian-major inside the tile: each Gaussian only visits the pixels
        # of its box; every pixel still sees its Gaussians front to back.
        for k in range(s, e):
            mx, my, ca, cb, cc, o, px0, px1, py0, py1 = _record(rec, k, x_lo, y_lo, x_hi, y_hi)
            decay = math.exp(-ca)
            ok, g_row, r_row, v_row, r_step, v_step = _pair_start(ca, cb, cc, mx - (px0 + 0.5), my - (py0 + 0.5),
                                                                  px1 - px0, py1 - py0)
            c0, c1, c2, c3 = _first4(rec, k)
            wmask = ((1 << (px1 - px0)) - 1) << (px0 - x_lo)
            for py in range(py0, py1):
                if py > py0:  # step the recurrence to this row (also past skipped rows)
                    g_row *= v_row
                    v_row *= v_step
                    r_row *= r_step
                drow = done_rows[py - y_lo]
                if drow & wmask == wmask:
                    continue  # every pixel of the window's row has terminated
                dy = my - (py + 0.5)
                if ok:
                    gauss, ratio, exact = g_row, r_row, False
                else:
                    gauss, ratio, exact = _row_start(ca, cb, cc, mx - (px0 + 0.5), dy)
                row = (py - y_lo) * tw - x_lo
                for px in range(px0, px1):
                    if exact:
                        gauss = _gauss(ca, cb, cc, mx - (px + 0.5), dy)
                    li = row + px
                    # branch-free: a Gaussian not blended here composites with alpha 0 (no change)
                    alpha = min(ALPHA_MAX, o * gauss)
                    alpha = alpha if (gauss <= 1.0 and alpha >= ALPHA_MIN and (drow >> (px - x_lo)) & 1 == 0) else 0.0
                    tr = trans[li]
                    test_t = tr * (1.0 - alpha)
                    if test_t < T_MIN:
                        drow |= 1 << (px - x_lo)
                        n_done += 1
                    else:
                        w = alpha * tr
                        acc[li, 0] += c0 * w
                        acc[li, 1] += c1 * w
                        acc[li, 2] += c2 * w
                        acc[li, 3] += c3 * w
                        for c in range(4, n_ch):
                            acc[li, c] += rec[k, 10 + c] * w
                        trans[li] = test_t
                        last[li] = k - s + 1 if alpha > 0.0 else last[li]
                    gauss *= ratio
                    ratio *= decay
                done_rows[py - y_lo] = drow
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
def backward(rec, tile_start, width, height, tiles_x, tile, background,
             t_final, n_contrib, grad_out, grad_alpha, g_mean, g_conic, g_opac, g_color):
    n_ch = rec.shape[1] - 10
    for t in prange(tile_start.shape[0] - 1):
        x_lo, y_lo, x_hi, y_hi, tw, n_px = _tile_bounds(t, tiles_x, tile, width, height)
        trans = np.empty(n_px, np.float64)
        # sum over the Gaussians behind (already replayed) of (colour . dL/dout) * weight:
        # d out / d alpha_k = colour_k T_k - (what is behind k + T_final bg) / (1 - alpha_k)
        behind = np.zeros(n_px, np.float64)
        coef = np.empty(n_px, np.float64)  # (dL/dalpha_out - bg . dL/dout) * T_final
        go = np.empty((n_px, n_ch), np.float64)  # dL/dout, tile-local
        contrib = np.empty(n_px, np.int64)
        row_max = np.zeros(y_hi - y_lo, np.int64)  # a row's largest n_contrib: rows past it are skipped
        gcol = np.zeros(n_ch, np.float64)
        max_contrib = 0
        for py in range(y_lo, y_hi):
            for px in range(x_lo, x_hi):
                li = (py - y_lo) * tw + (px - x_lo)
                trans[li] = t_final[py, px]
                bg_dot = 0.0
                for c in range(n_ch):
                    go[li, c] = grad_out[py, px, c]
                    bg_dot += background[c] * grad_out[py, px, c]
                coef[li] = (grad_alpha[py, px] - bg_dot) * t_final[py, px]
                contrib[li] = n_contrib[py, px]
                row_max[py - y_lo] = max(row_max[py - y_lo], contrib[li])
            max_contrib = max(max_contrib, row_max[py - y_lo])
        s = tile_start[t]
        # Back to front, replaying the forward decisions exactly.
        for k in range(s + max_contrib - 1, s - 1, -1):
            kl = k - s
            mx, my, ca, cb, cc, o, px0, px1, py0, py1 = _record(rec, k, x_lo, y_lo, x_hi, y_hi)
            gmx = gmy = gca = gcb = gcc = gop = 0.0
            gcol[:] = 0.0
            h0 = h1 = h2 = h3 = 0.0  # colour gradients of the first four channels, in registers
            c0, c1, c2, c3 = _first4(rec, k)
            decay = math.exp(-ca)
            ok, g_row, r_row, v_row, r_step, v_step = _pair_start(ca, cb, cc, mx - (px0 + 0.5), my - (py0 + 0.5),
                                                                  px1 - px0, py1 - py0)
            for py in range(py0, py1):
                if py > py0:
                    g_row *= v_row
                    v_row *= v_step
                    r_row *= r_step
                if kl >= row_max[py - y_lo]:
                    continue
                dy = my - (py + 0.5)
                if ok:
                    gauss, ratio, exact = g_row, r_row, False
                else:
                    gauss, ratio, exact = _row_start(ca, cb, cc, mx - (px0 + 0.5), dy)
                row = (py - y_lo) * tw - x_lo
                for px in range(px0, px1):
                    if exact:
                        gauss = _gauss(ca, cb, cc, mx - (px + 0.5), dy)
                    li = row + px
                    raw = o * gauss
                    alpha = min(ALPHA_MAX, raw)
                    if kl < contrib[li] and gauss <= 1.0 and alpha >= ALPHA_MIN:
                        inv = 1.0 / (1.0 - alpha)
                        tr = trans[li] * inv
                        trans[li] = tr
                        w = alpha * tr
                        q0, q1, q2, q3 = go[li, 0], go[li, 1], go[li, 2], go[li, 3]
                        h0 += w * q0
                        h1 += w * q1
                        h2 += w * q2
                        h3 += w * q3
                        cg = c0 * q0 + c1 * q1 + c2 * q2 + c3 * q3
                        for c in range(4, n_ch):
                            gcol[c] += w * go[li, c]
                            cg += rec[k, 10 + c] * go[li, c]
                        d_alpha = cg * tr + (coef[li] - behind[li]) * inv
                        behind[li] += cg * w
                        if raw < ALPHA_MAX:  # clamped: no gradient to opacity or shape
                            gop += gauss * d_alpha
                            d_power = raw * d_alpha
                            dx = mx - (px + 0.5)
                            gmx -= d_power * (ca * dx + cb * dy)
                            gmy -= d_power * (cb * dx + cc * dy)
                            gca -= 0.5 * d_power * dx * dx
                            gcb -= d_power * dx * dy
                            gcc -= 0.5 * d_power * dy * dy
                    gauss *= ratio
                    ratio *= decay
            g_mean[k, 0] = gmx
            g_mean[k, 1] = gmy
            g_conic[k, 0] = gca
            g_conic[k, 1] = gcb
            g_conic[k, 2] = gcc
            g_opac[k] = gop
            g_color[k, 0], g_color[k, 1], g_color[k, 2], g_color[k, 3] = h0, h1, h2, h3
            for c in range(4, n_ch):
                g_color[k, c] = gcol[c]
        for k in range(s + max_contrib, tile_start[t + 1]):  # behind every pixel's last contributor
            g_mean[k, :] = 0.0
            g_conic[k, :] = 0.0
            g_opac[k] = 0.0
            g_color[k, :] = 0.0


__all__ = ["backward", "bin_records", "forward", "pack"]
