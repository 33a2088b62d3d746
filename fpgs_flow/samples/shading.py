"""Surface attributes and shading of ray hits in the synthetic worlds.

Shading is Lambertian with a sun (hard shadows from one shadow ray), a
sky-dependent ambient term and emissive lit windows; textures are procedural
(window grids, dashed lane markings, paving joints, value noise), so every
image is a deterministic function of the world, the palette and the camera.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from fpgs_flow.data import labels as L
from .palettes import Palette
from .raycast import HIT_BOX, HIT_GROUND, HIT_SPHERE, Hits, intersect
from .world import CAR_BODY, GLASS, POLE, TRUNK, WALL, World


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

    g = hits.kind == HIT_GROUND
    if g.any():
        normal[g] = (0.0, 0.0, 1.0)
        lab, alb = _ground(world, palette, p[g, :2], seed)
        label[g] = lab
        albedo[g] = alb

    b = hits.kind == HIT_BOX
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

    s = hits.kind == HIT_SPHERE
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
