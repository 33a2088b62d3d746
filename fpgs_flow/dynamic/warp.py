"""Correspondences between two frames of a 4D scene for the warp error:
static pixels move with the cameras (rendered depth), pixels of a dynamic
instance also move with its box: world point at t -> object space by
inv(obj_to_world(t)) -> world at s by obj_to_world(s)."""

from __future__ import annotations

from collections.abc import Mapping

import numpy as np


def instance_map(gaussians, camera, transforms: Mapping[int, np.ndarray], min_share: float = 0.5) -> np.ndarray:
    """(H, W) int64: the instance id whose Gaussians make up most of each
    pixel's rendered weight (at least ``min_share`` of the alpha), else -1."""
    import torch

    from ..gaussians.render import render

    ids = gaussians.instance_ids
    h, w = camera.height, camera.width
    if ids is None or not bool((ids >= 0).any()):
        return np.full((h, w), -1, np.int64)
    insts = sorted(int(i) for i in torch.unique(ids[ids >= 0]).tolist())
    onehot = torch.stack([(ids == i).float() for i in insts], dim=1)
    with torch.no_grad():
        res = render(gaussians, camera, features=onehot, instance_transforms=transforms, sh_degree=0)
    share = (res.features / res.alpha.clamp_min(1e-6)[..., None]).numpy()
    best = share.argmax(-1)
    out = np.where(share.max(-1) >= min_share, np.asarray(insts)[best], -1)
    return np.where(res.alpha.numpy() > 1e-3, out, -1).astype(np.int64)


def dynamic_depth_correspondence(cam_t, depth_t: np.ndarray, inst_t: np.ndarray, tf_t: Mapping[int, np.ndarray],
                                 cam_s, depth_s: np.ndarray, tf_s: Mapping[int, np.ndarray], *,
                                 alpha_t: np.ndarray | None = None, alpha_s: np.ndarray | None = None,
                                 alpha_min: float = 0.5, rel_tol: float = 0.05):
    """:class:`fpgs_flow.evaluation.warp.Correspondence` target t -> source s
    with per-instance motion; pixels of instances absent at s are invalid."""
    from ..evaluation.warp import Correspondence

    dt = np.asarray(depth_t, np.float64)
    h, w = dt.shape
    v, u = np.meshgrid(np.arange(h) + 0.5, np.arange(w) + 0.5, indexing="ij")
    pc = np.stack([(u - cam_t.cx) / cam_t.fx * dt, (v - cam_t.cy) / cam_t.fy * dt, dt], -1).reshape(-1, 3)
    c2w = cam_t.cam_to_world
    pw = pc @ c2w[:3, :3].T + c2w[:3, 3]
    inst = np.asarray(inst_t).reshape(-1)
    valid = dt.reshape(-1) > 0
    for i in np.unique(inst[inst >= 0]):
        sel = inst == i
        if int(i) not in tf_t or int(i) not in tf_s:
            valid &= ~sel
            continue
        move = np.asarray(tf_s[int(i)]) @ np.linalg.inv(np.asarray(tf_t[int(i)]))
        pw[sel] = pw[sel] @ move[:3, :3].T + move[:3, 3]
    w2s = cam_s.world_to_cam
    ps = pw @ w2s[:3, :3].T + w2s[:3, 3]
    z = ps[:, 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        xs = cam_s.fx * ps[:, 0] / z + cam_s.cx
        ys = cam_s.fy * ps[:, 1] / z + cam_s.cy
    ds = np.asarray(depth_s, np.float64)
    hs, ws = ds.shape
    valid &= (z > 1e-6) & np.isfinite(xs) & np.isfinite(ys) & (xs >= 0) & (xs < ws) & (ys >= 0) & (ys < hs)
    ix = np.clip(np.floor(np.nan_to_num(xs)).astype(np.int64), 0, ws - 1)
    iy = np.clip(np.floor(np.nan_to_num(ys)).astype(np.int64), 0, hs - 1)
    d_src = ds[iy, ix]
    valid &= (d_src > 0) & (np.abs(z - d_src) <= rel_tol * np.maximum(d_src, 1e-9))
    if alpha_t is not None:
        valid &= np.asarray(alpha_t).reshape(-1) >= alpha_min
    if alpha_s is not None:
        valid &= np.asarray(alpha_s)[iy, ix] >= alpha_min
    grid = np.where(valid[:, None], np.stack([xs, ys], -1), -1.0).reshape(h, w, 2).astype(np.float32)
    return Correspondence(grid=grid, valid=valid.reshape(h, w), method="depth+boxes")
