"""Compiled (numba) intersection loop of :mod:`.raycast`; imported lazily
so that numba is only loaded when a synthetic dataset is rendered. Compiled
code is cached on disk (``__pycache__``) after the first run."""

import os

import numba
import numpy as np

# numba picks its threading layer once, at the first parallel launch in the
# process: the renderer's choice (workqueue, see gaussians/render/tiles_numba)
# must hold when synthetic data is ray cast first, or numba's OpenMP layer
# loads a second libgomp beside torch's.
if "NUMBA_THREADING_LAYER" not in os.environ:
    numba.config.THREADING_LAYER = "workqueue"


@numba.njit(cache=True, inline="always")
def aabb_enter(ox, oy, oz, ix, iy, iz, lo, hi, g):
    t1 = (lo[g, 0] - ox) * ix
    t2 = (hi[g, 0] - ox) * ix
    tn, tf = min(t1, t2), max(t1, t2)
    t1 = (lo[g, 1] - oy) * iy
    t2 = (hi[g, 1] - oy) * iy
    tn, tf = max(tn, min(t1, t2)), min(tf, max(t1, t2))
    t1 = (lo[g, 2] - oz) * iz
    t2 = (hi[g, 2] - oz) * iz
    tn, tf = max(tn, min(t1, t2)), min(tf, max(t1, t2))
    if tf < tn or tf < 1e-4:
        return np.inf
    return max(tn, 0.0)


@numba.njit(cache=True, inline="always")
def entered_groups(ox, oy, oz, ix, iy, iz, lo, hi):
    """(entry distances, group ids, order front to back) of the groups the
    ray enters: only those are sorted (most are missed, and a member can
    only be hit inside its group's box)."""
    ng = lo.shape[0]
    enter = np.empty(ng)
    hit = np.empty(ng, dtype=np.int64)
    nh = 0
    for g in range(ng):
        e = aabb_enter(ox, oy, oz, ix, iy, iz, lo, hi, g)
        if e < np.inf:
            enter[nh] = e
            hit[nh] = g
            nh += 1
    return enter[:nh], hit[:nh], np.argsort(enter[:nh])


@numba.njit(cache=True, inline="always")
def box_entry(m, ox, oy, oz, dx, dy, dz, bc, bh, brt):
    """Entry distance of the ray into oriented box ``m`` (slab test in its
    frame), -inf when the ray misses it."""
    px, py, pz = ox - bc[m, 0], oy - bc[m, 1], oz - bc[m, 2]
    tnear = -np.inf
    tfar = np.inf
    for a in range(3):
        ol = brt[m, a, 0] * px + brt[m, a, 1] * py + brt[m, a, 2] * pz
        dl = brt[m, a, 0] * dx + brt[m, a, 1] * dy + brt[m, a, 2] * dz
        if abs(dl) < 1e-12:
            dl = 1e-12
        t1 = (-bh[m, a] - ol) / dl
        t2 = (bh[m, a] - ol) / dl
        if t1 > t2:
            t1, t2 = t2, t1
        if t1 > tnear:
            tnear = t1
        if t2 < tfar:
            tfar = t2
    return tnear if tfar >= tnear else -np.inf


@numba.njit(cache=True, inline="always")
def sphere_entry(s, ox, oy, oz, dx, dy, dz, sc, sr):
    """Entry distance of the (unit) ray into sphere ``s``, -inf when it misses it."""
    qx, qy, qz = ox - sc[s, 0], oy - sc[s, 1], oz - sc[s, 2]
    b = qx * dx + qy * dy + qz * dz
    c = qx * qx + qy * qy + qz * qz - sr[s] * sr[s]
    disc = b * b - c
    if disc >= 0.0:
        return -b - np.sqrt(disc)
    return -np.inf


@numba.njit(cache=True, inline="always")
def closest_in_groups(code, ox, oy, oz, dx, dy, dz, ix, iy, iz, lo, hi, start, members, bc, bh, brt, sc, sr,
                      best, kind, idx, any_hit):
    """(best, kind, idx, found) after the members of one primitive kind
    (``code`` 1: boxes, 2: spheres): groups are visited front to back and
    the visit stops at the first group that starts beyond the closest hit so
    far; ties go to the lower index; with ``any_hit`` the first hit ends it."""
    found = False
    enter, hit_g, order = entered_groups(ox, oy, oz, ix, iy, iz, lo, hi)
    for q in range(order.shape[0]):
        g = hit_g[order[q]]
        if found or enter[order[q]] > best * (1.0 + 1e-9) + 1e-9:
            break
        for j in range(start[g], start[g + 1]):
            m = members[j]
            if code == 1:
                t = box_entry(m, ox, oy, oz, dx, dy, dz, bc, bh, brt)
            else:
                t = sphere_entry(m, ox, oy, oz, dx, dy, dz, sc, sr)
            if t > 1e-4 and (t < best or (t == best and kind == code and m < idx)):
                best = t
                kind = code
                idx = m
                if any_hit:
                    found = True
                    break
    return best, kind, idx, found


# Rays are independent: prange spreads them over the cores (results do not
# depend on the thread count).
@numba.njit(cache=True, parallel=True)
def kernel(o, d, bc, bh, brt, sc, sr, gb_lo, gb_hi, gb_start, gb_idx, gs_lo, gs_hi, gs_start, gs_idx, any_hit):
    n = o.shape[0]
    t_out = np.full(n, np.inf)
    kind_out = np.full(n, -1, dtype=np.int64)
    idx_out = np.full(n, -1, dtype=np.int64)
    for r in numba.prange(n):
        ox, oy, oz = o[r, 0], o[r, 1], o[r, 2]
        dx, dy, dz = d[r, 0], d[r, 1], d[r, 2]
        ix = 1.0 / dx if abs(dx) > 1e-12 else 1e12
        iy = 1.0 / dy if abs(dy) > 1e-12 else 1e12
        iz = 1.0 / dz if abs(dz) > 1e-12 else 1e12
        best = np.inf
        kind = -1
        idx = -1
        if not any_hit and dz < -1e-9:
            tg = -oz / dz
            if tg > 1e-4:
                best = tg
                kind = 0
                idx = 0
        best, kind, idx, found = closest_in_groups(1, ox, oy, oz, dx, dy, dz, ix, iy, iz, gb_lo, gb_hi, gb_start, gb_idx,
                                                   bc, bh, brt, sc, sr, best, kind, idx, any_hit)
        if not found:
            best, kind, idx, found = closest_in_groups(2, ox, oy, oz, dx, dy, dz, ix, iy, iz, gs_lo, gs_hi, gs_start,
                                                       gs_idx, bc, bh, brt, sc, sr, best, kind, idx, any_hit)
        t_out[r] = best
        kind_out[r] = kind
        idx_out[r] = idx
    return t_out, kind_out, idx_out
