"""Splitting a large scene into blocks on the ground plane.

Following VastGaussian (and CityGaussian for quantile edges): the ground plane
is cut into m columns, each column into n cells, with edges at camera (or
point) quantiles so that blocks get similar amounts of data. Each block has a
*core* (the cells tile the whole plane: the outer edges are unbounded) and an
*expanded* region (the core grown by a margin, default 20 %, clipped to the
data). A camera belongs to a block when it stands in the expanded region, or
when the block's expanded 3D box covers at least a share of its image
(airspace-aware visibility, default 0.25). Points belong to every block whose
expanded region holds them. The merge keeps each block's Gaussians inside its
core only, so no Gaussian is in two blocks.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np

from fpgs_flow.errors import UserInputError


@dataclass(frozen=True)
class GroundFrame:
    """World -> ground coordinates (u, v along the ground, h up)."""

    origin: np.ndarray  # (3,)
    u: np.ndarray
    v: np.ndarray
    up: np.ndarray

    @property
    def matrix(self) -> np.ndarray:
        return np.stack([self.u, self.v, self.up])

    def to_ground(self, xyz: np.ndarray) -> np.ndarray:
        return (np.asarray(xyz, np.float64) - self.origin) @ self.matrix.T

    def as_dict(self) -> dict:
        return {k: getattr(self, k).tolist() for k in ("origin", "u", "v", "up")}

    @classmethod
    def from_dict(cls, d: dict) -> GroundFrame:
        return cls(**{k: np.asarray(d[k], np.float64) for k in ("origin", "u", "v", "up")})


def estimate_ground_frame(cam_to_world: np.ndarray, up: Sequence[float] | None = None) -> GroundFrame:
    """Up is given, or the mean 'up' of the cameras (OpenCV: -Y of each
    camera), which holds for street-level and most aerial captures."""
    c2w = np.asarray(cam_to_world, np.float64).reshape(-1, 4, 4)
    if up is None:
        ups = -c2w[:, :3, 1]
        up_v = ups.mean(axis=0)
        if np.linalg.norm(up_v) < 1e-6:
            raise UserInputError("cannot estimate the up direction from the cameras; set `up` explicitly")
    else:
        up_v = np.asarray(up, np.float64)
    up_v = up_v / np.linalg.norm(up_v)
    helper = np.array([1.0, 0.0, 0.0]) if abs(up_v[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
    u = helper - up_v * (helper @ up_v)
    u /= np.linalg.norm(u)
    v = np.cross(up_v, u)
    return GroundFrame(origin=np.zeros(3), u=u, v=v, up=up_v)


@dataclass
class Block:
    block_id: str
    index: int
    core_min: np.ndarray  # (2,) in ground (u, v); -inf/inf on outer sides
    core_max: np.ndarray
    expanded_min: np.ndarray  # (2,) finite
    expanded_max: np.ndarray
    height_range: tuple[float, float]
    frame_ids: list[str] = field(default_factory=list)
    by_location: int = 0
    by_visibility: int = 0
    n_points: int = 0


@dataclass
class BlockLayout:
    frame: GroundFrame
    u_edges: np.ndarray  # (m-1,) interior column edges
    v_edges: list[np.ndarray]  # per column, (n-1,) interior row edges
    blocks: list[Block]

    def assign_core(self, xyz: np.ndarray) -> np.ndarray:
        """Index of the block whose core holds each point (exactly one)."""
        g = self.frame.to_ground(xyz)
        col = np.searchsorted(self.u_edges, g[:, 0], side="right")
        n_rows = len(self.v_edges[0]) + 1
        row = np.empty(len(g), np.int64)
        for c in range(len(self.v_edges)):
            sel = col == c
            row[sel] = np.searchsorted(self.v_edges[c], g[sel, 1], side="right")
        return col * n_rows + row


def _edges(values: np.ndarray, parts: int, lo: float, hi: float, mode: str) -> np.ndarray:
    if parts <= 1:
        return np.zeros(0)
    if mode == "uniform" or len(values) < parts:
        return np.linspace(lo, hi, parts + 1)[1:-1]
    return np.quantile(values, np.arange(1, parts) / parts)


def image_coverage(
    box_min: np.ndarray, box_max: np.ndarray, frame: GroundFrame, cam_to_world: np.ndarray,
    fx: float, fy: float, cx: float, cy: float, width: int, height: int, samples: int = 24,
) -> float:
    """Share of the image whose viewing rays hit the 3D box (ground coords
    [box_min, box_max] incl. height), from a grid of rays."""
    c2w = np.asarray(cam_to_world, np.float64).reshape(4, 4)
    xs = (np.arange(samples) + 0.5) / samples * width
    ys = (np.arange(samples) + 0.5) / samples * height * 1.0
    px, py = np.meshgrid(xs, ys)
    d_cam = np.stack([(px - cx) / fx, (py - cy) / fy, np.ones_like(px)], -1).reshape(-1, 3)
    d_world = d_cam @ c2w[:3, :3].T
    o = frame.to_ground(c2w[:3, 3][None])[0]
    d = d_world @ frame.matrix.T
    with np.errstate(divide="ignore", invalid="ignore"):
        inv = 1.0 / d
        t0 = (box_min - o) * inv
        t1 = (box_max - o) * inv
    tmin = np.nanmax(np.minimum(t0, t1), axis=1)
    tmax = np.nanmin(np.maximum(t0, t1), axis=1)
    hit = (tmax >= np.maximum(tmin, 0.0)) & np.isfinite(tmax)
    return float(hit.mean())


def partition_scene(
    cam_to_world: np.ndarray,
    frame_ids: Sequence[str],
    intrinsics: np.ndarray,  # (F, 6): fx fy cx cy width height
    points: np.ndarray | None,
    *,
    grid: tuple[int, int] = (2, 2),
    edges: str = "camera_quantiles",
    expand: float = 0.2,
    visibility_threshold: float = 0.25,
    up: Sequence[float] | None = None,
    extent_quantile: float = 0.05,
) -> BlockLayout:
    """Lay out ``grid`` = (columns, rows) blocks and assign cameras and points.
    ``extent_quantile``: the points outside the [q, 1 - q] quantiles of each
    ground axis do not size the blocks (they still fall in the unbounded
    outer cores)."""
    c2w = np.asarray(cam_to_world, np.float64).reshape(-1, 4, 4)
    if len(c2w) == 0:
        raise UserInputError("no cameras to partition")
    frame = estimate_ground_frame(c2w, up)
    cams = frame.to_ground(c2w[:, :3, 3])
    pts = frame.to_ground(points) if points is not None and len(points) else np.zeros((0, 3))
    everything = np.concatenate([cams, pts]) if len(pts) else cams
    lo, hi = everything.min(axis=0), everything.max(axis=0)
    if len(pts):
        # The blocks' finite extent is the capture area: the cameras' extent
        # and the central share of the points. Distant points (background,
        # SfM outliers: about 1 % of the synthetic city's lie 5x farther out
        # than its buildings) would otherwise size the edge blocks, and a
        # 20 % margin of such a block spans the whole town.
        q = float(np.clip(extent_quantile, 0.0, 0.5))
        lo[:2] = np.minimum(np.quantile(pts[:, :2], q, axis=0), cams[:, :2].min(axis=0))
        hi[:2] = np.maximum(np.quantile(pts[:, :2], 1.0 - q, axis=0), cams[:, :2].max(axis=0))
    ref = {"camera_quantiles": cams, "point_quantiles": pts if len(pts) else cams, "uniform": cams}.get(edges)
    if ref is None:
        raise UserInputError(f"unknown edges mode {edges!r}; use camera_quantiles, point_quantiles or uniform")
    m, n = grid
    u_edges = _edges(ref[:, 0], m, lo[0], hi[0], edges)
    u_bounds = np.concatenate([[-np.inf], u_edges, [np.inf]])
    v_edges: list[np.ndarray] = []
    blocks: list[Block] = []
    h_lo = float(min(lo[2], cams[:, 2].min()))
    h_hi = float(max(hi[2], cams[:, 2].max()))
    for c in range(m):
        in_col = (ref[:, 0] >= u_bounds[c]) & (ref[:, 0] < u_bounds[c + 1])
        ve = _edges(ref[in_col, 1], n, lo[1], hi[1], edges)
        v_edges.append(ve)
        v_bounds = np.concatenate([[-np.inf], ve, [np.inf]])
        for r in range(n):
            core_min = np.array([u_bounds[c], v_bounds[r]])
            core_max = np.array([u_bounds[c + 1], v_bounds[r + 1]])
            fin_min = np.maximum(core_min, lo[:2])
            fin_max = np.minimum(core_max, hi[:2])
            margin = (fin_max - fin_min) * expand
            blocks.append(Block(
                block_id=f"b{len(blocks):03d}", index=len(blocks), core_min=core_min, core_max=core_max,
                expanded_min=fin_min - margin, expanded_max=fin_max + margin, height_range=(h_lo, h_hi),
            ))
    layout = BlockLayout(frame=frame, u_edges=u_edges, v_edges=v_edges, blocks=blocks)

    intr = np.asarray(intrinsics, np.float64).reshape(-1, 6)
    for b in blocks:
        inside = np.all((cams[:, :2] >= b.expanded_min) & (cams[:, :2] <= b.expanded_max), axis=1)
        box_min = np.array([*b.expanded_min, h_lo])
        box_max = np.array([*b.expanded_max, h_hi])
        for i, fid in enumerate(frame_ids):
            if inside[i]:
                b.frame_ids.append(str(fid))
                b.by_location += 1
                continue
            fx, fy, cx, cy, w, h = intr[i]
            if image_coverage(box_min, box_max, frame, c2w[i], fx, fy, cx, cy, int(w), int(h)) >= visibility_threshold:
                b.frame_ids.append(str(fid))
                b.by_visibility += 1
        if len(pts):
            b.n_points = int(np.all((pts[:, :2] >= b.expanded_min) & (pts[:, :2] <= b.expanded_max), axis=1).sum())
    return layout


def points_in_expanded(layout: BlockLayout, block: Block, xyz: np.ndarray) -> np.ndarray:
    g = layout.frame.to_ground(xyz)
    return np.all((g[:, :2] >= block.expanded_min) & (g[:, :2] <= block.expanded_max), axis=1)
