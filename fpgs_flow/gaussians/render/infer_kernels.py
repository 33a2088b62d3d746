"""Numba kernels of the inference-only forward renderer (:mod:`.infer`).

The order of work is the usual tile renderer's: a cheap conservative
frustum cull over every Gaussian (camera transform, a bound of the screen
footprint from the largest scale; no covariance, no colour), then the exact
projection and colours of the survivors only, one stable depth sort, binning
into tiles in that order, and front-to-back blending per tile. The rules are
:mod:`.projection`'s and :mod:`.tiles_numba`'s (same ALPHA_MIN / ALPHA_MAX /
T_MIN, the same tight box, the same per-pixel decisions); only the order of
the arithmetic differs, in the last bits.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit, prange

from .projection import EPS2D, T_MIN
from .sh import SH_C0, SH_C1, SH_C2, SH_C3
from .tiles_kernels import _alpha, _tile_bounds

# 2 ln(255): the largest "level" of the tight box (opacity 1), with a margin
LEVEL_MAX = 2.0 * math.log(255.0) * (1.0 + 1e-5) + 1e-6


@njit(cache=True, inline="always")
def _moved(means, i, slot, amat):
    """Gaussian ``i``'s mean after its instance transform (slot >= 0)."""
    x, y, z = means[i, 0], means[i, 1], means[i, 2]
    if slot < 0:
        return x, y, z
    a = amat[slot]
    return (a[0, 0] * x + a[0, 1] * y + a[0, 2] * z + a[0, 3], a[1, 0] * x + a[1, 1] * y + a[1, 2] * z + a[1, 3],
            a[2, 0] * x + a[2, 1] * y + a[2, 2] * z + a[2, 3])


@njit(cache=True, inline="always")
def _rot_scale(quats, log_scales, i):
    """R S of Gaussian ``i`` (its rotation from the normalised quaternion
    times its scales), row-major, float64."""
    qw, qx, qy, qz = np.float64(quats[i, 0]), np.float64(quats[i, 1]), np.float64(quats[i, 2]), np.float64(quats[i, 3])
    qn = max(math.sqrt(qw * qw + qx * qx + qy * qy + qz * qz), 1e-12)
    qw, qx, qy, qz = qw / qn, qx / qn, qy / qn, qz / qn
    s0, s1, s2 = math.exp(np.float64(log_scales[i, 0])), math.exp(np.float64(log_scales[i, 1])), math.exp(np.float64(log_scales[i, 2]))
    return ((1 - 2 * (qy * qy + qz * qz)) * s0, 2 * (qx * qy - qw * qz) * s1, 2 * (qx * qz + qw * qy) * s2,
            2 * (qx * qy + qw * qz) * s0, (1 - 2 * (qx * qx + qz * qz)) * s1, 2 * (qy * qz - qw * qx) * s2,
            2 * (qx * qz - qw * qy) * s0, 2 * (qy * qz + qw * qx) * s1, (1 - 2 * (qx * qx + qy * qy)) * s2)


@njit(cache=True, inline="always")
def _mat_col(a, x, y, z):
    """The 3x3 part of ``a`` times the column x, y, z."""
    return (a[0, 0] * x + a[0, 1] * y + a[0, 2] * z, a[1, 0] * x + a[1, 1] * y + a[1, 2] * z,
            a[2, 0] * x + a[2, 1] * y + a[2, 2] * z)


@njit(parallel=True, cache=True, error_model="numpy")
def cull(means, log_scales, logits, slots, amat, anorm2, w2c, cam, logit_min, keep):
    """keep[i] = 1 unless Gaussian i cannot reach a pixel: hidden, at or
    behind the near plane, opacity <= 1/255, or its footprint bounded from
    the largest scale (|row of J W| <= fx / z (|W0| + lim |W2|), lambda_max of
    the covariance <= max scale^2 ||A||_F^2) outside the image by more than
    a pixel. ``cam``: fx, fy, cx, cy, width, height, near, lim_x, lim_y, |W0|, |W1|, |W2|."""
    fx, fy, cx, cy, w, h, near, lim_x, lim_y = cam[0], cam[1], cam[2], cam[3], cam[4], cam[5], cam[6], cam[7], cam[8]
    kx, ky = cam[9] + lim_x * cam[11], cam[10] + lim_y * cam[11]
    has_slots = slots.shape[0] > 0
    for i in prange(means.shape[0]):
        keep[i] = 0
        if not logits[i] > logit_min:
            continue
        s = slots[i] if has_slots else -1
        if s == -2:
            continue
        x, y, z = _moved(means, i, s, amat)
        pz = w2c[2, 0] * x + w2c[2, 1] * y + w2c[2, 2] * z + w2c[2, 3]
        if not pz > near:
            continue
        px = w2c[0, 0] * x + w2c[0, 1] * y + w2c[0, 2] * z + w2c[0, 3]
        py = w2c[1, 0] * x + w2c[1, 1] * y + w2c[1, 2] * z + w2c[1, 3]
        iz = 1.0 / pz
        mx, my = fx * px * iz + cx, fy * py * iz + cy
        if 0.0 <= mx <= w and 0.0 <= my <= h:  # centred on screen: kept without the bound
            keep[i] = 1
            continue
        ls = max(log_scales[i, 0], max(log_scales[i, 1], log_scales[i, 2]))
        s2 = math.exp(2.0 * ls) * (anorm2[s] if s >= 0 else 1.0)
        ex = math.sqrt(LEVEL_MAX * ((fx * iz * kx) ** 2 * s2 + EPS2D)) + 1.0
        ey = math.sqrt(LEVEL_MAX * ((fy * iz * ky) ** 2 * s2 + EPS2D)) + 1.0
        if mx + ex < 0.5 or mx - ex > w - 0.5 or my + ey < 0.5 or my - ey > h - 0.5:
            continue
        keep[i] = 1


@njit(cache=True, inline="always")
def _sh_color(sh, i, deg, x, y, z, c):
    """SH colour channel ``c`` of Gaussian ``i`` along the unit direction x, y, z (no +0.5)."""
    v = SH_C0 * sh[i, 0, c]
    if deg >= 1:
        v += -SH_C1 * y * sh[i, 1, c] + SH_C1 * z * sh[i, 2, c] - SH_C1 * x * sh[i, 3, c]
    if deg >= 2:
        xx, yy, zz, xy, yz, xz = x * x, y * y, z * z, x * y, y * z, x * z
        v += (SH_C2[0] * xy * sh[i, 4, c] + SH_C2[1] * yz * sh[i, 5, c] + SH_C2[2] * (2 * zz - xx - yy) * sh[i, 6, c]
              + SH_C2[3] * xz * sh[i, 7, c] + SH_C2[4] * (xx - yy) * sh[i, 8, c])
        if deg >= 3:
            v += (SH_C3[0] * y * (3 * xx - yy) * sh[i, 9, c] + SH_C3[1] * xy * z * sh[i, 10, c]
                  + SH_C3[2] * y * (4 * zz - xx - yy) * sh[i, 11, c] + SH_C3[3] * z * (2 * zz - 3 * xx - 3 * yy) * sh[i, 12, c]
                  + SH_C3[4] * x * (4 * zz - xx - yy) * sh[i, 13, c] + SH_C3[5] * z * (xx - yy) * sh[i, 14, c]
                  + SH_C3[6] * x * (xx - 3 * yy) * sh[i, 15, c])
    return v


@njit(parallel=True, cache=True, error_model="numpy")
def project(idx, means, quats, log_scales, logits, sh, deg, colors, feats, slots, amat, ainv, w2c, w2c_t, cam,
            center, params, box, values, depth, valid):
    """Exact projection (:func:`.projection.project`'s rules) of the
    Gaussians ``idx``: params (M, 6) screen mean, conic, opacity; box (M, 4)
    inclusive; values (M, D) colour | camera z | features; depth (M,) camera z
    in the inputs' dtype (as torch computes it: the sort key); valid (M,)."""
    fx, fy, cx, cy, w, h, near = cam[0], cam[1], cam[2], cam[3], cam[4], cam[5], cam[6]
    lim_xp, lim_xn = (w - cx) / fx + 0.3 * 0.5 * w / fx, cx / fx + 0.3 * 0.5 * w / fx
    lim_yp, lim_yn = (h - cy) / fy + 0.3 * 0.5 * h / fy, cy / fy + 0.3 * 0.5 * h / fy
    big = max(w, h) * 4.0 + 16.0
    has_slots, own_colors, n_feat = slots.shape[0] > 0, colors.shape[0] > 0, feats.shape[1]
    for j in prange(idx.shape[0]):
        i = idx[j]
        s = slots[i] if has_slots else -1
        x, y, z = _moved(means, i, s, amat)
        pz = w2c_t[2, 0] * x + w2c_t[2, 1] * y + w2c_t[2, 2] * z + w2c_t[2, 3]  # inputs' dtype, torch's order
        depth[j] = pz
        px = w2c[0, 0] * x + w2c[0, 1] * y + w2c[0, 2] * z + w2c[0, 3]
        py = w2c[1, 0] * x + w2c[1, 1] * y + w2c[1, 2] * z + w2c[1, 3]
        zf = np.float64(pz)
        # world covariance M M^T with M = R S (then A M for a moved instance), in scalars
        m00, m01, m02, m10, m11, m12, m20, m21, m22 = _rot_scale(quats, log_scales, i)
        if s >= 0:
            a = amat[s]
            m00, m10, m20 = _mat_col(a, m00, m10, m20)
            m01, m11, m21 = _mat_col(a, m01, m11, m21)
            m02, m12, m22 = _mat_col(a, m02, m12, m22)
        # T = J W (2x3) with the view ray clamped, then cov2d = T M M^T T^T = (T M)(T M)^T
        zs = zf if zf > near else 1.0
        tx = zs * min(max(px / zs, -lim_xn), lim_xp)
        ty = zs * min(max(py / zs, -lim_yn), lim_yp)
        j00, j02, j11, j12 = fx / zs, -fx * tx / (zs * zs), fy / zs, -fy * ty / (zs * zs)
        t00, t01, t02 = j00 * w2c[0, 0] + j02 * w2c[2, 0], j00 * w2c[0, 1] + j02 * w2c[2, 1], j00 * w2c[0, 2] + j02 * w2c[2, 2]
        t10, t11, t12 = j11 * w2c[1, 0] + j12 * w2c[2, 0], j11 * w2c[1, 1] + j12 * w2c[2, 1], j11 * w2c[1, 2] + j12 * w2c[2, 2]
        a_ = b_ = c_ = 0.0
        for k in range(3):
            r0, r1, r2 = (m00, m10, m20) if k == 0 else ((m01, m11, m21) if k == 1 else (m02, m12, m22))
            u = t00 * r0 + t01 * r1 + t02 * r2
            v = t10 * r0 + t11 * r1 + t12 * r2
            a_ += u * u
            b_ += u * v
            c_ += v * v
        a_ += EPS2D
        c_ += EPS2D
        det = a_ * c_ - b_ * b_
        o = 1.0 / (1.0 + math.exp(-np.float64(logits[i])))
        mx, my = fx * px / zs + cx, fy * py / zs + cy
        level = 2.0 * math.log(max(o * 255.0, 1e-30))
        ok = zf > near and det > 1e-12 and level > 0.0
        det = det if det > 1e-12 else 1.0
        level = max(level, 0.0) * (1.0 + 1e-6) + 1e-9
        ex, ey = math.sqrt(level * max(a_, 0.0)), math.sqrt(level * max(c_, 0.0))
        x0 = max(math.ceil(min(max(mx - ex - 0.5, -big), big)), 0.0)
        x1 = min(math.floor(min(max(mx + ex - 0.5, -big), big)), w - 1.0)
        y0 = max(math.ceil(min(max(my - ey - 0.5, -big), big)), 0.0)
        y1 = min(math.floor(min(max(my + ey - 0.5, -big), big)), h - 1.0)
        ok = ok and math.isfinite(a_ + b_ + c_) and math.isfinite(mx) and math.isfinite(my) and x0 <= x1 and y0 <= y1
        valid[j] = ok
        if not ok:
            continue
        params[j, 0], params[j, 1] = mx, my
        params[j, 2], params[j, 3], params[j, 4], params[j, 5] = c_ / det, -b_ / det, a_ / det, o
        box[j, 0], box[j, 1], box[j, 2], box[j, 3] = int(x0), int(y0), int(x1), int(y1)
        if own_colors:
            for c in range(3):
                values[j, c] = colors[i, c]
        else:
            dx, dy, dz = x - center[0], y - center[1], z - center[2]
            if s >= 0:  # the view direction in the object frame
                b = ainv[s]
                dx, dy, dz = b[0, 0] * dx + b[0, 1] * dy + b[0, 2] * dz, b[1, 0] * dx + b[1, 1] * dy + b[1, 2] * dz, \
                    b[2, 0] * dx + b[2, 1] * dy + b[2, 2] * dz
            nrm = max(math.sqrt(dx * dx + dy * dy + dz * dz), 1e-12)
            dx, dy, dz = dx / nrm, dy / nrm, dz / nrm
            for c in range(3):
                values[j, c] = max(_sh_color(sh, i, deg, dx, dy, dz, c) + 0.5, 0.0)
        values[j, 3] = pz
        for c in range(n_feat):
            values[j, 4 + c] = feats[i, c]


@njit(parallel=True, cache=True)
def compact(mask, n_parts, out):
    """np.flatnonzero(mask) (int64, ascending) into the start of ``out``
    (at least as long as ``mask``), ``n_parts`` slices at once; returns its length."""
    n = mask.shape[0]
    step = (n + n_parts - 1) // n_parts
    counts = np.zeros(n_parts + 1, np.int64)
    for p in prange(n_parts):
        c = 0
        for i in range(p * step, min(n, (p + 1) * step)):
            c += mask[i] != 0
        counts[p + 1] = c
    for p in range(n_parts):
        counts[p + 1] += counts[p]
    for p in prange(n_parts):
        at = counts[p]
        for i in range(p * step, min(n, (p + 1) * step)):
            if mask[i] != 0:
                out[at] = i
                at += 1
    return counts[n_parts]


@njit(parallel=True, cache=True)
def radix_argsort(keys, n_parts, order, tmp, k_cur, k_tmp):
    """Stable argsort of uint32 ``keys`` (the bits of positive float32
    depths, ordered as the floats): three passes of 11 bits, each counted
    and scattered by ``n_parts`` slices in parallel (slice p's items of a
    digit after slice p-1's: stable), the keys moved with their indices.
    order, tmp (int64), k_cur, k_tmp (uint32): work buffers of len(keys);
    the result is in ``order`` (three passes: it ends in the other buffer, copied back)."""
    n = keys.shape[0]
    for i in prange(n):
        order[i] = i
        k_cur[i] = keys[i]
    res = order
    step = (n + n_parts - 1) // n_parts
    count = np.empty((n_parts, 2048), np.int64)
    for shift in (0, 11, 22):
        for p in prange(n_parts):
            count[p, :] = 0
            for i in range(p * step, min(n, (p + 1) * step)):
                count[p, (k_cur[i] >> shift) & 2047] += 1
        at = 0
        for d in range(2048):
            for p in range(n_parts):
                c = count[p, d]
                count[p, d] = at
                at += c
        for p in prange(n_parts):
            for i in range(p * step, min(n, (p + 1) * step)):
                d = (k_cur[i] >> shift) & 2047
                q = count[p, d]
                tmp[q] = order[i]
                k_tmp[q] = k_cur[i]
                count[p, d] = q + 1
        order, tmp = tmp, order
        k_cur, k_tmp = k_tmp, k_cur
    for i in prange(n):
        res[i] = order[i]


@njit(parallel=True, cache=True)
def gather_sorted(order, params, box, values, params_s, box_s, values_s):
    """Rows of ``order`` (front to back) packed contiguously: the binning
    then reads them in order (reading them through ``order`` in both of its
    passes took twice as long)."""
    for r in prange(order.shape[0]):
        g = order[r]
        for k in range(6):
            params_s[r, k] = params[g, k]
        for k in range(4):
            box_s[r, k] = box[g, k]
        for k in range(values.shape[1]):
            values_s[r, k] = values[g, k]


@njit(parallel=True, cache=True)
def bin_count(box, tiles_x, n_tiles, tile, n_parts):
    """The counting sort's first half: tile_start (T + 1,) of the (tile,
    depth rank) pairs of the Gaussians ``box`` (front to back), and where
    slice p of that order writes its first pair of each tile (slices after
    one another: each tile's pairs stay in depth order)."""
    n = box.shape[0]
    counts = np.zeros((n_parts, n_tiles), np.int64)
    step = (n + n_parts - 1) // n_parts
    for p in prange(n_parts):
        for r in range(p * step, min(n, (p + 1) * step)):
            for ty in range(box[r, 1] // tile, box[r, 3] // tile + 1):
                for tx in range(box[r, 0] // tile, box[r, 2] // tile + 1):
                    counts[p, ty * tiles_x + tx] += 1
    tile_start = np.zeros(n_tiles + 1, np.int64)
    fill = np.empty((n_parts, n_tiles), np.int64)
    at = 0
    for t in range(n_tiles):
        tile_start[t] = at
        for p in range(n_parts):
            fill[p, t] = at
            at += counts[p, t]
    tile_start[n_tiles] = at
    return tile_start, fill


@njit(parallel=True, cache=True)
def bin_fill(params, box, values, tiles_x, tile, fill, rec):
    """The second half: one record per pair, each tile's in depth order:
    screen mean, conic, opacity, box (x0, y0, x1, y1), values. The blend
    then reads each tile's Gaussians as one contiguous run (gathering them
    there was most of its time)."""
    n, n_ch, n_parts = box.shape[0], values.shape[1], fill.shape[0]
    step = (n + n_parts - 1) // n_parts
    for p in prange(n_parts):
        for r in range(p * step, min(n, (p + 1) * step)):
            for ty in range(box[r, 1] // tile, box[r, 3] // tile + 1):
                for tx in range(box[r, 0] // tile, box[r, 2] // tile + 1):
                    t = ty * tiles_x + tx
                    q = fill[p, t]
                    for c in range(6):
                        rec[q, c] = params[r, c]
                    for c in range(4):
                        rec[q, 6 + c] = box[r, c]
                    for c in range(n_ch):
                        rec[q, 10 + c] = values[r, c]
                    fill[p, t] = q + 1


@njit(parallel=True, cache=True, error_model="numpy")
def blend(rec, tile_start, schedule, n_workers, width, height, tiles_x, tile, background, out, alpha_out):
    """Front-to-back compositing per tile, each pixel stopping before the
    Gaussian that takes its transmittance below T_MIN and each tile when all
    its pixels stopped (:func:`.tiles_kernels.forward`'s decisions). The done
    pixels are a bit mask per tile row, so a Gaussian over finished pixels
    costs one test per row. Worker w takes the tiles schedule[w::n_workers]
    (tiles sorted by pair count)."""
    n_ch = rec.shape[1] - 10
    for wk in prange(n_workers):
        for si in range(wk, schedule.shape[0], n_workers):
            t = schedule[si]
            x_lo, y_lo, x_hi, y_hi, tw, n_px = _tile_bounds(t, tiles_x, tile, width, height)
            trans = np.ones(n_px, np.float64)
            acc = np.zeros((n_px, n_ch), np.float64)
            done_rows = np.zeros(tile, np.uint32)
            n_done = 0
            for k in range(tile_start[t], tile_start[t + 1]):
                mx, my = rec[k, 0], rec[k, 1]
                ca, cb, cc, o = rec[k, 2], rec[k, 3], rec[k, 4], rec[k, 5]
                px0, px1 = max(int(rec[k, 6]), x_lo), min(int(rec[k, 8]), x_hi - 1) + 1
                py0, py1 = max(int(rec[k, 7]), y_lo), min(int(rec[k, 9]), y_hi - 1) + 1
                wmask = np.uint32(((1 << (px1 - px0)) - 1) << (px0 - x_lo))
                for py in range(py0, py1):
                    ry = py - y_lo
                    if done_rows[ry] & wmask == wmask:
                        continue
                    dy = my - (py + 0.5)
                    row = ry * tw - x_lo
                    for px in range(px0, px1):
                        if (done_rows[ry] >> (px - x_lo)) & 1:
                            continue
                        li = row + px
                        a = _alpha(ca, cb, cc, o, mx - (px + 0.5), dy)
                        if a == 0.0:
                            continue
                        test_t = trans[li] * (1.0 - a)
                        if test_t < T_MIN:
                            done_rows[ry] |= np.uint32(1 << (px - x_lo))
                            n_done += 1
                            continue
                        wgt = a * trans[li]
                        for c in range(n_ch):
                            acc[li, c] += rec[k, 10 + c] * wgt
                        trans[li] = test_t
                if n_done == n_px:
                    break
            for py in range(y_lo, y_hi):
                for px in range(x_lo, x_hi):
                    li = (py - y_lo) * tw + (px - x_lo)
                    for c in range(n_ch):
                        out[py, px, c] = acc[li, c] + trans[li] * background[c]
                    alpha_out[py, px] = 1.0 - trans[li]


__all__ = ["bin_count", "bin_fill", "blend", "compact", "cull", "gather_sorted", "project", "radix_argsort"]
