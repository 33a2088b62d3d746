"""Spatial order and index of a Gaussian store.

A city scene is read view by view, and a view sees a small part of it. Rows
written in block and Morton (Z-order) order make every chunk of rows a
compact piece of space, so the axis-aligned bounds of each chunk (means plus
3 sigma of the largest axis) let a view read only the chunks that can reach
its frustum. The bounds live in the store's ``row_bounds`` attribute
(``{"rows": R, "lo": [[x, y, z], ...], "hi": [...]}``, one box per R rows);
writing ``means`` or ``log_scales`` drops it, since it would be stale.

:func:`sort_spatially` reorders a store out of core (a distribution sort:
one pass to compute the order, one to spill rows to their destination
shard, one shard at a time to write), holding one shard plus 12 bytes per
Gaussian of sort keys.
"""

from __future__ import annotations

import tempfile
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from .camera import Camera

if TYPE_CHECKING:  # store.py imports this module; a sorted copy is made by type(src).create
    from .store import GaussianStore

INDEX_ATTR = "row_bounds"
#: {block id: [start, stop]} of a block-sorted store
BLOCK_ROWS_ATTR = "block_rows"
#: bits per axis of a Morton code (3 x 21 = 63 bits of a uint64)
MORTON_BITS = 21
#: the bounds of a Gaussian reach this many sigmas of its largest axis: the
#: rasterizers skip alpha < 1/255, which an opacity-1 Gaussian reaches at
#: sqrt(2 ln 255) = 3.33 sigma (gsplat's footprint is 3.33 sigma too)
SIGMAS = 3.34
#: image margin of the frustum test, in pixels: the screen-space low-pass
#: (0.3 px^2 added to every 2D covariance) widens a footprint by < 2 px
MARGIN_PX = 4.0


def _spread_bits(v: np.ndarray) -> np.ndarray:
    """Insert two zero bits between each of the low 21 bits of ``v``."""
    x = v.astype(np.uint64) & np.uint64(0x1FFFFF)
    for shift, mask in ((32, 0x1F00000000FFFF), (16, 0x1F0000FF0000FF), (8, 0x100F00F00F00F00F),
                        (4, 0x10C30C30C30C30C3), (2, 0x1249249249249249)):
        x = (x | (x << np.uint64(shift))) & np.uint64(mask)
    return x


def morton_codes(points: np.ndarray, lo: Sequence[float], hi: Sequence[float]) -> np.ndarray:
    """Z-order codes (uint64) of ``points`` (N, 3) quantised in the box [lo, hi]."""
    lo_a, hi_a = np.asarray(lo, np.float64), np.asarray(hi, np.float64)
    span = np.maximum(hi_a - lo_a, 1e-12)
    top = (1 << MORTON_BITS) - 1
    q = np.clip((np.asarray(points, np.float64) - lo_a) / span * top, 0, top).astype(np.uint64)
    return _spread_bits(q[:, 0]) | (_spread_bits(q[:, 1]) << np.uint64(1)) | (_spread_bits(q[:, 2]) << np.uint64(2))


def gaussian_extent(means: np.ndarray, log_scales: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(lo, hi) of each Gaussian's box: its mean +- 3 sigma of its largest axis
    (a sphere that holds the ellipsoid, so a rotation never escapes it)."""
    r = SIGMAS * np.exp(np.max(np.asarray(log_scales, np.float64), axis=1, keepdims=True))
    m = np.asarray(means, np.float64)
    return m - r, m + r


def compute_row_bounds(store: GaussianStore, rows: int | None = None) -> dict:
    """One box per ``rows`` rows (the store's chunk by default), streamed.
    A block holding a moving instance's Gaussians (``instance_id >= 0``, kept
    in object coordinates) gets an unbounded box: every view reads it."""
    rows = int(rows or store.chunk_rows)
    lo, hi = [], []
    big = float(np.finfo(np.float32).max)
    for _, _, c in store.iter_chunks(["means", "log_scales", "instance_id"], rows):
        if np.any(c["instance_id"] >= 0):
            lo.append([-big] * 3)
            hi.append([big] * 3)
            continue
        a, b = gaussian_extent(c["means"], c["log_scales"])
        lo.append(a.min(axis=0).tolist())
        hi.append(b.max(axis=0).tolist())
    return {"rows": rows, "lo": lo, "hi": hi}


def build_index(store: GaussianStore, rows: int | None = None) -> dict:
    """Compute and record the row bounds of a writable store."""
    bounds = compute_row_bounds(store, rows)
    store.update_attrs(**{INDEX_ATTR: bounds})
    return bounds


def frustum_planes(camera: Camera, near: float = 0.01, far: float | None = None, margin_px: float = MARGIN_PX) -> np.ndarray:
    """World-space planes (P, 4) with n . x + d >= 0 inside the view frustum
    (the image widened by ``margin_px`` on every side)."""
    fx, fy, w, h = camera.fx, camera.fy, camera.width + 2 * margin_px, camera.height + 2 * margin_px
    cx, cy = camera.cx + margin_px, camera.cy + margin_px
    # camera space (OpenCV axes): u = fx x / z + cx in [0, w], likewise v, z >= near
    planes = [
        (fx, 0.0, cx, 0.0),            # u >= 0
        (-fx, 0.0, w - cx, 0.0),       # u <= w
        (0.0, fy, cy, 0.0),            # v >= 0
        (0.0, -fy, h - cy, 0.0),       # v <= h
        (0.0, 0.0, 1.0, -near),        # z >= near
    ]
    if far is not None:
        planes.append((0.0, 0.0, -1.0, far))
    cam = np.asarray(planes, np.float64)
    w2c = camera.world_to_cam
    rot, t = w2c[:3, :3], w2c[:3, 3]
    normals = cam[:, :3] @ rot  # (R^T n)^T as rows
    offsets = cam[:, :3] @ t + cam[:, 3]
    return np.concatenate([normals, offsets[:, None]], axis=1)


def boxes_in_frustum(lo: np.ndarray, hi: np.ndarray, planes: np.ndarray) -> np.ndarray:
    """Boolean mask of the boxes not wholly outside any plane (conservative:
    a box near a frustum corner may be kept although it misses)."""
    lo, hi = np.asarray(lo, np.float64).reshape(-1, 3), np.asarray(hi, np.float64).reshape(-1, 3)
    n = planes[:, :3]
    # the box corner furthest along each plane's normal, n . corner = n . centre + |n| . half-size
    # (two small matrix products instead of a per-box, per-plane corner array)
    reach = (lo + hi) @ (0.5 * n.T) + (hi - lo) @ (0.5 * np.abs(n).T)
    return np.all(reach + planes[None, :, 3] >= 0, axis=1)


def merge_ranges(ranges: Sequence[tuple[int, int]]) -> list[tuple[int, int]]:
    """Join touching or overlapping [start, stop) ranges (sorted input)."""
    out: list[tuple[int, int]] = []
    for a, b in ranges:
        if out and a <= out[-1][1]:
            out[-1] = (out[-1][0], max(out[-1][1], b))
        else:
            out.append((a, b))
    return out


def ranges_in_frustum(bounds: dict, n: int, camera: Camera, near: float = 0.01, far: float | None = None) -> list[tuple[int, int]]:
    """Row ranges whose boxes meet the camera's frustum."""
    rows = int(bounds["rows"])
    keep = boxes_in_frustum(np.asarray(bounds["lo"]), np.asarray(bounds["hi"]), frustum_planes(camera, near, far))
    return merge_ranges([(i * rows, min((i + 1) * rows, n)) for i in np.flatnonzero(keep)])


BlockOf = Callable[[np.ndarray], np.ndarray]


def spatial_order(store: GaussianStore, by_block: bool = True, block_of: BlockOf | None = None) -> tuple[np.ndarray, np.ndarray]:
    """(permutation, block ids in that order): the row order by (block id,
    Morton code of the mean), from streamed means and block ids.
    ``block_of(means) -> ids`` replaces the stored block ids."""
    means, blocks = [], []
    for _, _, c in store.iter_chunks(["means", "block_id"]):
        means.append(c["means"].astype(np.float32))
        blocks.append(block_of(c["means"]).astype(np.int32) if block_of is not None else c["block_id"])
    if not means:
        return np.zeros(0, np.int64), np.zeros(0, np.int32)
    xyz = np.concatenate(means)
    # a cube, so that one unit of length weighs the same on every axis (a
    # flat scene's thin axis would otherwise scramble the order)
    lo = np.nanmin(xyz, axis=0)
    hi = lo + float(np.max(np.nanmax(xyz, axis=0) - lo))
    codes = morton_codes(xyz, lo, hi)
    del xyz
    ids = np.concatenate(blocks)
    perm = np.lexsort((codes, ids)) if by_block else np.argsort(codes, kind="stable")
    return perm.astype(np.int64), ids[perm]


def block_row_ranges(sorted_ids: np.ndarray) -> dict[int, tuple[int, int]]:
    """block id -> [start, stop) of its rows in a block-sorted store."""
    values, starts, counts = np.unique(sorted_ids, return_index=True, return_counts=True)
    return {int(v): (int(a), int(a + c)) for v, a, c in zip(values, starts, counts)}


def sort_spatially(src: GaussianStore, path: str | Path, by_block: bool = True, block_of: BlockOf | None = None,
                   spill_dir: str | Path | None = None, chunk_rows: int | None = None) -> GaussianStore:
    """A copy of ``src`` at ``path`` in (block, Morton) order with its row
    bounds and (when ``by_block``) each block's row range recorded
    (``block_rows``: {block id: [start, stop]}). ``block_of(means) -> ids``
    assigns the blocks. ``chunk_rows`` (default: the source's) is the row
    chunk of the copy, so also the rows of each bounds box: what a view reads
    at least. Nothing but one shard of rows is held in memory."""
    perm, sorted_ids = spatial_order(src, by_block, block_of)
    ranges = block_row_ranges(sorted_ids) if by_block else {}
    del sorted_ids
    rank = np.empty_like(perm)
    rank[perm] = np.arange(perm.size, dtype=np.int64)
    del perm
    attrs = {k: v for k, v in src.attrs.items() if k not in ("chunk_rows", "shard_rows", INDEX_ATTR, BLOCK_ROWS_ATTR)}
    if by_block:
        attrs[BLOCK_ROWS_ATTR] = {str(k): list(v) for k, v in ranges.items()}
    dst = type(src).create(path, src.n, sh_degree=src.sh_degree, latent_dim=src.latent_dim,
                               chunk_rows=chunk_rows or src.chunk_rows, shard_rows=None if chunk_rows else src.shard_rows,
                               attrs={**attrs, "order": "block_morton" if by_block else "morton"})
    for name in src.fields:
        if name not in dst.fields:
            tail, dt = src.field_spec(name)
            dst.add_field(name, tail, dt)
    fields = dst.fields
    dtypes = {name: dst.field_spec(name)[1] for name in fields}
    shard = dst.shard_rows
    with tempfile.TemporaryDirectory(prefix="fpgs-spatial-", dir=spill_dir) as tmp:
        spill = Path(tmp)
        # pass 2: every source chunk's rows go to the spill file of their shard
        for start, stop, chunk in src.iter_chunks(fields):
            if block_of is not None:
                chunk["block_id"] = block_of(chunk["means"]).astype(np.int32)
            r = rank[start:stop]
            dest = r // shard
            for s in np.unique(dest):
                sel = dest == s
                with open(spill / f"{s}.rank", "ab") as f:
                    f.write(np.ascontiguousarray(r[sel]).tobytes())
                for name in fields:
                    with open(spill / f"{s}.{name}", "ab") as f:
                        f.write(np.ascontiguousarray(chunk[name][sel], dtype=dtypes[name]).tobytes())
        del rank
        # pass 3: one shard at a time, rows put in their final order
        for s, (a, b) in enumerate(dst.shard_ranges()):
            order = np.argsort(np.fromfile(spill / f"{s}.rank", dtype=np.int64) - a)
            data = {}
            for name in fields:
                tail, dt = dst.field_spec(name)
                values = np.fromfile(spill / f"{s}.{name}", dtype=dt).reshape((b - a,) + tail)
                data[name] = values[order]
            dst.write_rows(a, data)
    build_index(dst)
    return dst
