"""A small vectorised ray caster for the synthetic worlds.

The worlds are made of an infinite ground plane (z = 0, world +Z up) whose
surface type comes from axis-aligned road / sidewalk rectangles, oriented
boxes (buildings, car bodies and cabins, tree trunks) and spheres (tree
canopies). Shading is Lambertian with a sun (hard shadows from one shadow
ray), a sky-dependent ambient term and emissive lit windows; textures are
procedural (window grids, dashed lane markings, paving joints, value noise),
so every image is a deterministic function of the world, the palette and the
camera. Pure numpy, processed in ray chunks to bound memory.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from fpgs_flow.errors import UserInputError

from .. import labels as L
from .palettes import Palette

# Box / sphere materials.
WALL, CAR_BODY, GLASS, TRUNK, CANOPY, POLE = 0, 1, 2, 3, 4, 5
# Ground surface types (derived from the layout, not stored per primitive).
G_ROAD, G_SIDEWALK, G_TERRAIN = 0, 1, 2

_EPS = 1e-4
_HIT_GROUND, _HIT_BOX, _HIT_SPHERE = 0, 1, 2


@dataclass
class World:
    """Geometry of a synthetic world (metres, world +Z up)."""

    #: Oriented boxes: centre (M,3), half extents (M,3), rotation local->world (M,3,3).
    box_center: np.ndarray
    box_half: np.ndarray
    box_rot: np.ndarray
    box_material: np.ndarray  # (M,) int
    box_label: np.ndarray  # (M,) int, KITTI-360 label id
    box_instance: np.ndarray  # (M,) int, -1 for static stuff
    box_color: np.ndarray  # (M,) int, index into the palette's colour list
    sphere_center: np.ndarray  # (S,3)
    sphere_radius: np.ndarray  # (S,)
    sphere_label: np.ndarray  # (S,)
    #: Ground layout rectangles (x0, y0, x1, y1); road rects along x have
    #: their lane marking along x (and likewise along y).
    road_rects: np.ndarray  # (R,4)
    sidewalk_rects: np.ndarray  # (K,4)
    seed: int = 0
    #: Sun direction (unit, pointing towards the sun), shared by all palettes
    #: so that a palette swap keeps the shadows.
    sun_dir: np.ndarray = field(default_factory=lambda: np.array([0.45, 0.3, 0.84]))

    @property
    def n_boxes(self) -> int:
        return len(self.box_center)

    def with_boxes(self, center, half, rot, material, label, instance, color) -> "World":
        """A copy with extra boxes appended (used for per-frame moving cars)."""
        return World(
            np.concatenate([self.box_center, np.asarray(center, float).reshape(-1, 3)]),
            np.concatenate([self.box_half, np.asarray(half, float).reshape(-1, 3)]),
            np.concatenate([self.box_rot, np.asarray(rot, float).reshape(-1, 3, 3)]),
            np.concatenate([self.box_material, np.asarray(material, int).reshape(-1)]),
            np.concatenate([self.box_label, np.asarray(label, int).reshape(-1)]),
            np.concatenate([self.box_instance, np.asarray(instance, int).reshape(-1)]),
            np.concatenate([self.box_color, np.asarray(color, int).reshape(-1)]),
            self.sphere_center,
            self.sphere_radius,
            self.sphere_label,
            self.road_rects,
            self.sidewalk_rects,
            self.seed,
            self.sun_dir,
        )


class WorldBuilder:
    """Accumulates primitives, then freezes them into a :class:`World`."""

    def __init__(self, seed: int) -> None:
        self.seed = seed
        self.boxes: list[tuple] = []
        self.spheres: list[tuple] = []
        self.roads: list[tuple] = []
        self.sidewalks: list[tuple] = []

    def box(self, center, half, yaw: float = 0.0, *, material: int, label: int, instance: int = -1, color: int = 0) -> None:
        self.boxes.append((np.asarray(center, float), np.asarray(half, float), yaw_matrix(yaw), material, label, instance, color))

    def sphere(self, center, radius: float, label: int = L.VEGETATION) -> None:
        self.spheres.append((np.asarray(center, float), float(radius), label))

    def tree(self, x: float, y: float, height: float, radius: float) -> None:
        self.box((x, y, height / 2), (0.15, 0.15, height / 2), material=TRUNK, label=L.VEGETATION)
        self.sphere((x, y, height + radius * 0.6), radius)

    def car(self, x: float, y: float, yaw: float, color: int, instance: int = -1) -> None:
        for c, h, m in car_parts(np.array([x, y, 0.0]), yaw):
            self.box(c, h, yaw, material=m, label=L.CAR, instance=instance, color=color)

    def build(self, sun_dir=None) -> World:
        b = self.boxes
        s = self.spheres
        world = World(
            box_center=np.array([x[0] for x in b]).reshape(-1, 3),
            box_half=np.array([x[1] for x in b]).reshape(-1, 3),
            box_rot=np.array([x[2] for x in b]).reshape(-1, 3, 3),
            box_material=np.array([x[3] for x in b], dtype=np.int64),
            box_label=np.array([x[4] for x in b], dtype=np.int64),
            box_instance=np.array([x[5] for x in b], dtype=np.int64),
            box_color=np.array([x[6] for x in b], dtype=np.int64),
            sphere_center=np.array([x[0] for x in s]).reshape(-1, 3),
            sphere_radius=np.array([x[1] for x in s], dtype=float),
            sphere_label=np.array([x[2] for x in s], dtype=np.int64),
            road_rects=np.array(self.roads, dtype=float).reshape(-1, 4),
            sidewalk_rects=np.array(self.sidewalks, dtype=float).reshape(-1, 4),
            seed=self.seed,
        )
        if sun_dir is not None:
            world.sun_dir = np.asarray(sun_dir, float) / np.linalg.norm(sun_dir)
        return world


#: Car dimensions (KITTI-style box: length along local +X, width Y, height Z).
CAR_LENGTH, CAR_WIDTH, CAR_HEIGHT = 4.2, 1.8, 1.5


def car_parts(base: np.ndarray, yaw: float) -> list[tuple[np.ndarray, np.ndarray, int]]:
    """Body and glass cabin boxes of a car standing at ``base`` (ground point)."""
    r = yaw_matrix(yaw)
    body_h = 0.95
    parts = [
        (np.array([0.0, 0.0, 0.25 + (body_h - 0.25) / 2]), np.array([CAR_LENGTH / 2, CAR_WIDTH / 2, (body_h - 0.25) / 2]), CAR_BODY),
        (np.array([-0.2, 0.0, body_h + (CAR_HEIGHT - body_h) / 2]), np.array([1.1, CAR_WIDTH / 2 - 0.1, (CAR_HEIGHT - body_h) / 2]), GLASS),
        # Wheels as dark boxes under the body, so the body floats on something.
        (np.array([0.0, 0.0, 0.13]), np.array([CAR_LENGTH / 2 - 0.5, CAR_WIDTH / 2 - 0.05, 0.13]), GLASS),
    ]
    return [(base + r @ c, h, m) for c, h, m in parts]


def yaw_matrix(yaw: float) -> np.ndarray:
    c, s = np.cos(yaw), np.sin(yaw)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


# --------------------------------------------------------------------------
# Procedural noise (integer hashing, deterministic across platforms).

def _hash(*ints: np.ndarray, seed: int = 0) -> np.ndarray:
    """Hash integer arrays to floats in [0, 1)."""
    h = np.full(np.broadcast(*ints).shape, (seed * 0x9E3779B1 + 0x85EBCA6B) & 0xFFFFFFFF, dtype=np.uint64)
    for k, a in zip((0x8DA6B343, 0xD8163841, 0xCB1AB31F, 0x165667B1), ints):
        h ^= (np.asarray(a).astype(np.int64).astype(np.uint64) * np.uint64(k)) & np.uint64(0xFFFFFFFF)
        h = (h * np.uint64(0x2C1B3C6D)) & np.uint64(0xFFFFFFFF)
        h ^= h >> np.uint64(15)
    h = (h * np.uint64(0x297A2D39)) & np.uint64(0xFFFFFFFF)
    h ^= h >> np.uint64(13)
    return (h & np.uint64(0xFFFFFF)).astype(np.float64) / float(1 << 24)


def value_noise(p: np.ndarray, seed: int) -> np.ndarray:
    """Smooth value noise in [0, 1) at points p (..., D), D = 2 or 3."""
    base = np.floor(p)
    f = p - base
    w = f * f * (3.0 - 2.0 * f)
    base = base.astype(np.int64)
    dim = p.shape[-1]
    out = np.zeros(p.shape[:-1])
    for corner in range(1 << dim):
        offs = [(corner >> k) & 1 for k in range(dim)]
        weight = np.ones(p.shape[:-1])
        for k, o in enumerate(offs):
            weight = weight * (w[..., k] if o else 1.0 - w[..., k])
        out += weight * _hash(*[base[..., k] + o for k, o in enumerate(offs)], seed=seed)
    return out


def fbm(p: np.ndarray, seed: int, octaves: int = 2) -> np.ndarray:
    total, amp, norm = np.zeros(p.shape[:-1]), 1.0, 0.0
    for o in range(octaves):
        total += amp * value_noise(p * (2.0**o), seed + 17 * o)
        norm += amp
        amp *= 0.5
    return total / norm


# --------------------------------------------------------------------------
# Intersection.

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
        kind[ok] = _HIT_GROUND
        index[ok] = 0

    m = world.n_boxes
    if m:
        step = max(1, chunk_pairs // (m * 3))
        for s in range(0, n, step):
            tb, ib = _boxes_closest(o[s : s + step], d[s : s + step], world.box_center, world.box_half, world.box_rot)
            better = tb < t[s : s + step]
            sl = np.arange(s, s + len(tb))[better]
            t[sl] = tb[better]
            kind[sl] = _HIT_BOX
            index[sl] = ib[better]
    k = len(world.sphere_center)
    if k:
        step = max(1, chunk_pairs // k)
        for s in range(0, n, step):
            ts, isp = _spheres_closest(o[s : s + step], d[s : s + step], world.sphere_center, world.sphere_radius)
            better = ts < t[s : s + step]
            sl = np.arange(s, s + len(ts))[better]
            t[sl] = ts[better]
            kind[sl] = _HIT_SPHERE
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


# --------------------------------------------------------------------------
# Surface attributes and shading.

@dataclass
class Surface:
    point: np.ndarray  # (R,3)
    normal: np.ndarray  # (R,3)
    label: np.ndarray  # (R,) KITTI-360 label id (sky 23)
    instance: np.ndarray  # (R,) -1 static
    albedo: np.ndarray  # (R,3)
    emission: np.ndarray  # (R,3)


def surface(world: World, palette: Palette, o: np.ndarray, d: np.ndarray, hits: Hits) -> Surface:
    n = len(o)
    finite = np.isfinite(hits.t)
    p = o + d * np.where(finite, hits.t, 0.0)[:, None]
    normal = np.zeros((n, 3))
    label = np.full(n, L.SKY, dtype=np.int64)
    instance = np.full(n, -1, dtype=np.int64)
    albedo = np.zeros((n, 3))
    emission = np.zeros((n, 3))
    seed = world.seed

    g = hits.kind == _HIT_GROUND
    if g.any():
        normal[g] = (0.0, 0.0, 1.0)
        lab, alb = _ground(world, palette, p[g, :2], seed)
        label[g] = lab
        albedo[g] = alb

    b = hits.kind == _HIT_BOX
    if b.any():
        ib = hits.index[b]
        rot = world.box_rot[ib]
        pl = np.einsum("rk,rkj->rj", p[b] - world.box_center[ib], rot)
        half = world.box_half[ib]
        rel = np.abs(pl) / half
        axis = rel.argmax(axis=1)
        nl = np.zeros_like(pl)
        nl[np.arange(len(ib)), axis] = np.sign(pl[np.arange(len(ib)), axis])
        normal[b] = np.einsum("rij,rj->ri", rot, nl)
        label[b] = world.box_label[ib]
        instance[b] = world.box_instance[ib]
        alb, emi = _box_albedo(world, palette, ib, pl, half, axis, nl, seed)
        albedo[b] = alb
        emission[b] = emi

    s = hits.kind == _HIT_SPHERE
    if s.any():
        isp = hits.index[s]
        nrm = p[s] - world.sphere_center[isp]
        normal[s] = nrm / np.linalg.norm(nrm, axis=1, keepdims=True)
        label[s] = world.sphere_label[isp]
        v = fbm(p[s] * 1.3, seed + 5)
        albedo[s] = np.asarray(palette.canopy)[None] * (0.7 + 0.6 * v)[:, None]
    return Surface(p, normal, label, instance, albedo, emission)


def _in_rects(xy: np.ndarray, rects: np.ndarray) -> np.ndarray:
    if len(rects) == 0:
        return np.zeros((len(xy), 0), dtype=bool)
    x, y = xy[:, :1], xy[:, 1:2]
    return (x >= rects[None, :, 0]) & (x <= rects[None, :, 2]) & (y >= rects[None, :, 1]) & (y <= rects[None, :, 3])


def _ground(world: World, pal: Palette, xy: np.ndarray, seed: int):
    in_road = _in_rects(xy, world.road_rects)
    road = in_road.any(axis=1)
    side = _in_rects(xy, world.sidewalk_rects).any(axis=1) & ~road
    label = np.where(road, L.ROAD, np.where(side, L.SIDEWALK, L.TERRAIN))
    noise = fbm(xy * 0.35, seed + 1)
    alb = np.where(road[:, None], np.asarray(pal.road)[None], np.where(side[:, None], np.asarray(pal.sidewalk)[None], np.asarray(pal.terrain)[None]))
    alb = alb * (0.85 + 0.3 * noise)[:, None]
    # Terrain gets a second, coarser noise layer (patches of grass / soil).
    terr = ~road & ~side
    alb[terr] *= (0.8 + 0.4 * fbm(xy[terr] * 0.08, seed + 2))[:, None]
    # Paving joints on sidewalks: soft dark lines every 1.5 m.
    if side.any():
        q = xy[side] / 1.5
        dist = np.minimum(np.abs(q - np.round(q)).min(axis=1) * 1.5, 1.0)
        alb[side] *= (0.8 + 0.2 * np.clip(dist / 0.1, 0, 1))[:, None]
    # Dashed centre marking, only where exactly one road rect covers the point
    # (not inside crossings).
    single = in_road.sum(axis=1) == 1
    if single.any():
        r = world.road_rects[in_road[single].argmax(axis=1)]
        pts = xy[single]
        along_x = (r[:, 2] - r[:, 0]) >= (r[:, 3] - r[:, 1])
        centre = np.where(along_x, (r[:, 1] + r[:, 3]) / 2, (r[:, 0] + r[:, 2]) / 2)
        across = np.where(along_x, pts[:, 1], pts[:, 0]) - centre
        along = np.where(along_x, pts[:, 0], pts[:, 1])
        dash = (np.mod(along, 6.0) < 3.0) & (np.abs(across) < 0.12)
        idx = np.flatnonzero(single)[dash]
        alb[idx] = np.asarray(pal.marking)[None]
    return label, alb


def _box_albedo(world: World, pal: Palette, ib, pl, half, axis, nl, seed):
    mat = world.box_material[ib]
    color_idx = world.box_color[ib]
    alb = np.zeros((len(ib), 3))
    emi = np.zeros((len(ib), 3))
    walls = np.asarray(pal.walls)
    cars = np.asarray(pal.cars)

    w = mat == WALL
    if w.any():
        base = walls[color_idx[w] % len(walls)]
        side = axis[w] != 2
        # Face coordinates: u along the face's horizontal extent, v = height
        # above the box bottom.
        plw, hw = pl[w], half[w]
        u_axis = np.where(axis[w] == 0, 1, 0)
        u = plw[np.arange(len(plw)), u_axis] + hw[np.arange(len(plw)), u_axis]
        width = 2 * hw[np.arange(len(plw)), u_axis]
        v = plw[:, 2] + hw[:, 2]
        height = 2 * hw[:, 2]
        fu = np.mod(u, 2.6) / 2.6
        fv = np.mod(v, 3.2) / 3.2
        win = side & (fu > 0.25) & (fu < 0.75) & (fv > 0.3) & (fv < 0.75) & (u > 0.8) & (u < width - 0.8) & (v > 1.0) & (v < height - 0.8)
        noise = fbm(np.stack([u * 0.4, v * 0.4, ib[w] * 3.1], axis=1), seed + 3)
        a = base * (0.88 + 0.24 * noise)[:, None]
        a[~side] = np.asarray(pal.roof)[None] * (0.85 + 0.3 * noise[~side])[:, None]
        a[win] = np.asarray(pal.window)[None]
        alb[w] = a
        if pal.lit_window_fraction > 0 and win.any():
            face = axis[w] * 2 + (nl[w][np.arange(len(plw)), axis[w]] > 0)
            lit_h = _hash(ib[w], np.floor(u / 2.6), np.floor(v / 3.2), face, seed=seed + 11)
            lit = win & (lit_h < pal.lit_window_fraction)
            e = np.zeros((len(plw), 3))
            e[lit] = np.asarray(pal.window_lit)[None]
            emi[w] = e
    c = mat == CAR_BODY
    alb[c] = cars[color_idx[c] % len(cars)]
    alb[mat == GLASS] = np.asarray(pal.glass)[None]
    alb[mat == TRUNK] = np.asarray(pal.trunk)[None]
    alb[mat == POLE] = np.asarray(pal.pole)[None]
    return alb, emi


def sky_color(pal: Palette, d: np.ndarray, sun_dir: np.ndarray) -> np.ndarray:
    elev = np.clip(d[:, 2], 0.0, 1.0)
    t = elev ** 0.6
    col = np.asarray(pal.sky_horizon)[None] * (1 - t)[:, None] + np.asarray(pal.sky_zenith)[None] * t[:, None]
    if pal.sun_glow > 0:
        cosang = np.clip(d @ sun_dir, 0.0, 1.0)
        col = col + pal.sun_glow * (cosang**24)[:, None] * np.asarray(pal.sun_color)[None]
    return col


def shade(world: World, pal: Palette, o: np.ndarray, d: np.ndarray, backend: str = "auto") -> tuple[np.ndarray, Surface, Hits]:
    """RGB in [0, 1] of unit rays, with the surface record of their hits."""
    hits = intersect(world, o, d, backend=backend)
    surf = surface(world, pal, o, d, hits)
    sun = world.sun_dir
    rgb = np.zeros((len(o), 3))
    sky = hits.kind < 0
    rgb[sky] = sky_color(pal, d[sky], sun)
    hit = ~sky
    if hit.any():
        n = surf.normal[hit]
        ndl = np.clip(n @ sun, 0.0, None)
        lit = ndl > 0
        vis = np.ones(len(n))
        if lit.any():
            po = surf.point[hit][lit] + n[lit] * 2e-3
            sh = intersect(world, po, np.broadcast_to(sun, po.shape).copy(), any_hit=True, backend=backend)
            vis[np.flatnonzero(lit)[sh.kind > 0]] = 0.0
        ambient = np.asarray(pal.ambient)[None] * (0.75 + 0.25 * n[:, 2:3])
        direct = np.asarray(pal.sun_color)[None] * (ndl * vis)[:, None]
        rgb[hit] = surf.albedo[hit] * (ambient + direct) + surf.emission[hit]
    return np.clip(rgb, 0.0, 1.0), surf, hits
