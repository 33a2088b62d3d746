"""Time-variant Gaussian scenes: static background plus per-instance
Gaussians in box-local unit cubes (VEGS).

Every Gaussian carries ``instance_ids`` (-1 static). An instance's means,
rotations and scales are in its box's object space ([-0.5, 0.5]^3); at frame
t :func:`fpgs_flow.gaussians.render.render` maps them with the box's
``obj_to_world(t)`` (``instance_transforms``), so colours never depend on
time and stylising the store once stylises every frame.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass

import numpy as np

from .boxes import BoxTracks

#: random initial points per box when no LiDAR point falls inside it (VEGS)
RANDOM_POINTS_PER_BOX = 8196


def points_in_box(xyz: np.ndarray, obj_to_world: np.ndarray, margin: float = 0.0) -> np.ndarray:
    """Object-space coordinates of the world points inside one box (mask, local)."""
    inv = np.linalg.inv(np.asarray(obj_to_world, np.float64))
    local = xyz @ inv[:3, :3].T + inv[:3, 3]
    inside = np.all(np.abs(local) <= 0.5 + margin, axis=1)
    return inside, local


@dataclass(frozen=True)
class DynamicPoints:
    """Points of moving objects (KITTI-360's dynamic LiDAR maps): world xyz,
    rgb, global instance id and the frame each was measured at."""

    xyz: np.ndarray  # (N, 3) float64
    rgb: np.ndarray  # (N, 3) uint8
    instance_ids: np.ndarray  # (N,) int64
    timestamps: np.ndarray  # (N,) int64 frame index


def load_dynamic_points(manifest_dir, sequence: str | None = None) -> DynamicPoints | None:
    """The manifest's ``dynamic_points.parquet`` (of one sequence), or None."""
    from ..data.manifest import read_sequence_rows, xyz_rgb

    t = read_sequence_rows(manifest_dir, "dynamic_points", sequence)
    if t is None:
        return None
    return DynamicPoints(*xyz_rgb(t), t.column("instance_id").to_numpy().astype(np.int64),
                         t.column("timestamp").to_numpy().astype(np.int64))


#: fewer timestamped points than this in a box: random initialisation instead
MIN_LIDAR_POINTS = 50


def timestamped_box_points(tracks: BoxTracks, inst: int, dyn: DynamicPoints,
                           margin: float = 0.05) -> tuple[np.ndarray, np.ndarray]:
    """Object-space coordinates (clipped to the unit cube) and colours of the
    dynamic points of instance ``inst``, each mapped by the box of the frame
    it was measured at; points outside that box (plus ``margin``) or at
    frames without a box are dropped."""
    mine = np.flatnonzero(dyn.instance_ids == inst)
    loc, col = [np.zeros((0, 3))], [np.zeros((0, 3), np.uint8)]
    for ts in np.unique(dyn.timestamps[mine]):
        box = tracks.tracks[inst].box_at(float(ts))
        if box is None:
            continue
        sel = mine[dyn.timestamps[mine] == ts]
        inside, local = points_in_box(dyn.xyz[sel], box, margin=margin)
        loc.append(np.clip(local[inside], -0.5, 0.5))
        col.append(dyn.rgb[sel][inside])
    return np.concatenate(loc), np.concatenate(col).astype(np.uint8)


def instance_init_points(tracks: BoxTracks, xyz: np.ndarray | None, rgb: np.ndarray | None,
                         point_instances: np.ndarray | None = None, n_random: int = RANDOM_POINTS_PER_BOX,
                         seed: int = 0, dynamic_points: DynamicPoints | None = None,
                         ) -> tuple[dict[int, tuple[np.ndarray, np.ndarray]], dict[int, str], np.ndarray | None]:
    """Initial object-space points per instance, VEGS-style: the instance's
    timestamped points of a dynamic map (``dynamic_points``, each placed by
    its own frame's box), else the points of ``xyz`` labelled with its
    instance id (``point_instances``) that lie inside one of its boxes, else
    ``n_random`` uniform points in the cube with random colours. Unlabelled
    points (a static map) are never used: a box sweeping over the road would
    pick up road points. Returns ({id: (local xyz, rgb uint8)}, {id:
    "lidar"|"random"}, mask of the ``xyz`` points given to an instance)."""
    rng = np.random.default_rng(seed)
    used = None if xyz is None else np.zeros(len(xyz), bool)
    out, source = {}, {}
    for inst in tracks.instance_ids:
        tr = tracks.tracks[inst]
        loc_pts, cols = [], []
        if dynamic_points is not None:
            loc, col = timestamped_box_points(tracks, inst, dynamic_points)
            if len(loc) >= MIN_LIDAR_POINTS:
                loc_pts.append(loc)
                cols.append(col)
        if not loc_pts and xyz is not None and point_instances is not None and len(xyz):
            mine = np.asarray(point_instances) == inst
            for m in tr.obj_to_world:
                inside, local = points_in_box(xyz, m, margin=0.05)
                inside &= mine & ~used
                if inside.any():
                    loc_pts.append(np.clip(local[inside], -0.5, 0.5))
                    cols.append(rgb[inside])
                    used |= inside
        if loc_pts:
            out[inst] = (np.concatenate(loc_pts), np.concatenate(cols).astype(np.uint8))
            source[inst] = "lidar"
        else:
            out[inst] = (rng.uniform(-0.5, 0.5, size=(n_random, 3)),
                         rng.integers(0, 256, size=(n_random, 3), dtype=np.uint8))
            source[inst] = "random"
    return out, source, used


def build_dynamic_init(static_xyz: np.ndarray, static_rgb: np.ndarray, tracks: BoxTracks, *,
                       point_instances: np.ndarray | None = None, sh_degree: int = 3,
                       n_random: int = RANDOM_POINTS_PER_BOX, max_static_points: int | None = None,
                       seed: int = 0, opacity: float = 0.1, dynamic_points: DynamicPoints | None = None):
    """GaussianTensors: static Gaussians from the points (minus those given to
    an instance, see :func:`instance_init_points`; ``dynamic_points``: a
    dynamic map, see :class:`DynamicPoints`) followed by each
    instance's Gaussians in its unit cube, ``instance_ids`` set. Returns
    (gaussians, {instance id: "lidar"|"random"})."""
    import torch

    from ..gaussians.tensors import GaussianTensors
    from ..recon.init import gaussians_from_points

    inst_pts, source, used = instance_init_points(tracks, static_xyz, static_rgb, point_instances,
                                                  n_random=n_random, seed=seed, dynamic_points=dynamic_points)
    if used is not None and used.any():
        static_xyz, static_rgb = static_xyz[~used], static_rgb[~used]
    parts = [gaussians_from_points(static_xyz, static_rgb, sh_degree=sh_degree, max_points=max_static_points,
                                   seed=seed, opacity=opacity)]
    ids = [torch.full((parts[0].n,), -1, dtype=torch.int64)]
    for inst in tracks.instance_ids:
        loc, col = inst_pts[inst]
        g = gaussians_from_points(loc, col, sh_degree=sh_degree, seed=seed + inst, opacity=opacity)
        parts.append(g)
        ids.append(torch.full((g.n,), int(inst), dtype=torch.int64))
    cat = lambda name: torch.cat([getattr(p, name) for p in parts])  # noqa: E731
    g = GaussianTensors(cat("means"), cat("quats"), cat("log_scales"), cat("opacity_logits"), cat("sh"),
                        instance_ids=torch.cat(ids))
    return g, source


def world_gaussians_at(gaussians, transforms: Mapping[int, np.ndarray]):
    """A static copy of ``gaussians`` with every instance placed in the world
    by ``transforms`` (means moved, covariances A S S A^T re-factorised into
    rotation and scales); instances without a transform are dropped. SH
    coefficients beyond DC stay in the object frame (not rotated)."""
    import torch

    from ..gaussians.render import apply_instance_transforms
    from ..gaussians.tensors import GaussianTensors

    g = gaussians
    if g.instance_ids is None or not bool((g.instance_ids >= 0).any()):
        return g
    with torch.no_grad():
        means, covars, _ = apply_instance_transforms(g, {int(k): v for k, v in transforms.items()})
        keep = ~torch.isnan(means).any(-1)
        moved = (g.instance_ids >= 0) & keep
        quats, log_scales = g.quats.clone(), g.log_scales.clone()
        if bool(moved.any()):
            evals, evecs = torch.linalg.eigh(covars[moved].double())
            det = torch.linalg.det(evecs)
            evecs[:, :, 2] *= torch.where(det < 0, -1.0, 1.0).to(evecs.dtype)[:, None]
            quats[moved] = _rotmat_to_quat(evecs).to(quats.dtype)
            log_scales[moved] = (0.5 * torch.log(evals.clamp_min(1e-20))).to(log_scales.dtype)
        out = GaussianTensors(means[keep], quats[keep], log_scales[keep], g.opacity_logits[keep], g.sh[keep],
                              latents=None if g.latents is None else g.latents[keep],
                              instance_ids=g.instance_ids[keep],
                              block_ids=None if g.block_ids is None else g.block_ids[keep])
    return out


def _rotmat_to_quat(r):
    """(N,3,3) rotation matrices -> (N,4) wxyz quaternions (via scipy)."""
    import torch
    from scipy.spatial.transform import Rotation

    xyzw = Rotation.from_matrix(r.cpu().numpy()).as_quat()
    return torch.from_numpy(np.concatenate([xyzw[:, 3:], xyzw[:, :3]], axis=1))
