"""A small ray caster for the synthetic worlds (:mod:`.world`): closest hits
of unit rays with the ground plane, oriented boxes and spheres. The compiled
per-ray loop lives in :mod:`._raycast_numba`; the vectorised numpy version,
processed in ray chunks to bound memory, is the reference the tests compare
against."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from fpgs_flow.errors import UserInputError

from .world import World

_EPS = 1e-4
#: Hit kinds besides -1 (sky).
HIT_GROUND, HIT_BOX, HIT_SPHERE = 0, 1, 2


@dataclass
class Hits:
    t: np.ndarray  # (R,) distance along the (unit) ray, inf for sky
    kind: np.ndarray  # (R,) -1 sky, 0 ground, 1 box, 2 sphere
    index: np.ndarray  # (R,) primitive index within its kind


def intersect(world: World, o: np.ndarray, d: np.ndarray, *, any_hit: bool = False, backend: str = "auto") -> Hits:
    """Closest hit of unit rays (o, d) with the world.

    ``backend="numba"`` is the compiled per-ray loop over primitive groups
    (used by default when numba imports); ``"numpy"`` is the vectorised
    brute-force reference. Both resolve equal distances the same way (lowest
    box index, then boxes before spheres). With ``any_hit`` the ground is
    ignored and any box/sphere hit is reported (shadow rays); only
    ``kind > 0`` is meaningful then.
    """
    if backend == "auto":
        backend = "numba" if _numba_kernel() is not None else "numpy"
    if backend == "numba":
        kernel = _numba_kernel()
        if kernel is None:
            raise RuntimeError("backend='numba' requested but numba is not importable")
        acc = _groups(world)
        t, kind, index = kernel(
            np.ascontiguousarray(o, np.float64), np.ascontiguousarray(d, np.float64),
            acc["bc"], acc["bh"], acc["brt"], acc["sc"], acc["sr"],
            acc["gb_lo"], acc["gb_hi"], acc["gb_start"], acc["gb_idx"],
            acc["gs_lo"], acc["gs_hi"], acc["gs_start"], acc["gs_idx"],
            bool(any_hit),
        )
        return Hits(t, kind, index)
    if backend != "numpy":
        raise UserInputError(f"unknown ray-cast backend {backend!r}")
    return _intersect_numpy(world, o, d, any_hit=any_hit)


def _group(lo: np.ndarray, hi: np.ndarray, per_group: int = 8):
    """Bucket primitives (world AABBs lo/hi) into a 2D grid over their x/y
    centres; returns the groups' AABBs and CSR member lists (members sorted
    by index, so the scan order within a group is the reference order)."""
    n = len(lo)
    if n == 0:
        z = np.zeros((0, 3))
        return z, z, np.zeros(1, np.int64), np.zeros(0, np.int64)
    c = (lo + hi) / 2
    g = max(1, int(np.ceil(np.sqrt(n / per_group))))
    mn, mx = c[:, :2].min(axis=0), c[:, :2].max(axis=0)
    cell = np.clip(((c[:, :2] - mn) / np.maximum(mx - mn, 1e-9) * g).astype(np.int64), 0, g - 1)
    key = cell[:, 0] * g + cell[:, 1]
    order = np.lexsort((np.arange(n), key))
    keys, starts = np.unique(key[order], return_index=True)
    start = np.append(starts, n).astype(np.int64)
    glo = np.array([lo[order[start[i] : start[i + 1]]].min(axis=0) for i in range(len(keys))])
    ghi = np.array([hi[order[start[i] : start[i + 1]]].max(axis=0) for i in range(len(keys))])
    return glo, ghi, start, order.astype(np.int64)


def _groups(world: World) -> dict:
    cached = world.__dict__.get("_accel")
    if cached is not None:
        return cached
    ext = np.einsum("mij,mj->mi", np.abs(world.box_rot), world.box_half) if world.n_boxes else np.zeros((0, 3))
    gb = _group(world.box_center - ext, world.box_center + ext)
    r = world.sphere_radius[:, None]
    gs = _group(world.sphere_center - r, world.sphere_center + r)
    acc = {
        "bc": np.ascontiguousarray(world.box_center, np.float64),
        "bh": np.ascontiguousarray(world.box_half, np.float64),
        "brt": np.ascontiguousarray(np.transpose(world.box_rot, (0, 2, 1)), np.float64),
        "sc": np.ascontiguousarray(world.sphere_center, np.float64).reshape(-1, 3),
        "sr": np.ascontiguousarray(world.sphere_radius, np.float64),
        "gb_lo": gb[0], "gb_hi": gb[1], "gb_start": gb[2], "gb_idx": gb[3],
        "gs_lo": gs[0], "gs_hi": gs[1], "gs_start": gs[2], "gs_idx": gs[3],
    }
    world.__dict__["_accel"] = acc
    return acc


_KERNEL = None
_KERNEL_TRIED = False


def _numba_kernel():
    """Compile (once, cached on disk) the per-ray intersection loop."""
    global _KERNEL, _KERNEL_TRIED
    if _KERNEL_TRIED:
        return _KERNEL
    _KERNEL_TRIED = True
    try:
        from ._raycast_numba import kernel
    except ImportError:
        return None
    _KERNEL = kernel
    return _KERNEL


def _intersect_numpy(world: World, o: np.ndarray, d: np.ndarray, *, any_hit: bool = False, chunk_pairs: int = 3_000_000) -> Hits:
    n = len(o)
    t = np.full(n, np.inf)
    kind = np.full(n, -1, dtype=np.int64)
    index = np.full(n, -1, dtype=np.int64)
    if not any_hit:
        with np.errstate(divide="ignore", invalid="ignore"):
            tg = -o[:, 2] / d[:, 2]
        ok = (d[:, 2] < -1e-9) & (tg > _EPS)
        t[ok] = tg[ok]
        kind[ok] = HIT_GROUND
        index[ok] = 0

    m = world.n_boxes
    if m:
        step = max(1, chunk_pairs // (m * 3))
        for s in range(0, n, step):
            tb, ib = _boxes_closest(o[s : s + step], d[s : s + step], world.box_center, world.box_half, world.box_rot)
            better = tb < t[s : s + step]
            sl = np.arange(s, s + len(tb))[better]
            t[sl] = tb[better]
            kind[sl] = HIT_BOX
            index[sl] = ib[better]
    k = len(world.sphere_center)
    if k:
        step = max(1, chunk_pairs // k)
        for s in range(0, n, step):
            ts, isp = _spheres_closest(o[s : s + step], d[s : s + step], world.sphere_center, world.sphere_radius)
            better = ts < t[s : s + step]
            sl = np.arange(s, s + len(ts))[better]
            t[sl] = ts[better]
            kind[sl] = HIT_SPHERE
            index[sl] = isp[better]
    return Hits(t, kind, index)


def _boxes_closest(o, d, c, h, rot):
    # World -> box-local: v_local = R^T v, i.e. row vectors times R.
    ol = np.einsum("rk,mkj->rmj", o, rot) - np.einsum("mk,mkj->mj", c, rot)[None]
    dl = np.einsum("rk,mkj->rmj", d, rot)
    dl = np.where(np.abs(dl) < 1e-12, np.float32(1e-12), dl)
    inv = 1.0 / dl
    t1 = (-h[None] - ol) * inv
    t2 = (h[None] - ol) * inv
    tnear = np.minimum(t1, t2).max(axis=2)
    tfar = np.maximum(t1, t2).min(axis=2)
    hit = (tfar >= tnear) & (tnear > _EPS)
    tnear = np.where(hit, tnear, np.inf)
    ib = tnear.argmin(axis=1)
    return tnear[np.arange(len(o)), ib].astype(np.float64), ib


def _spheres_closest(o, d, c, r):
    oc = o[:, None, :] - c[None]
    b = np.einsum("rmk,rk->rm", oc, d)
    cc = np.einsum("rmk,rmk->rm", oc, oc) - (r * r)[None]
    disc = b * b - cc
    with np.errstate(invalid="ignore"):
        ts = -b - np.sqrt(disc)
    ts = np.where((disc >= 0) & (ts > _EPS), ts, np.inf)
    isp = ts.argmin(axis=1)
    return ts[np.arange(len(o)), isp], isp
