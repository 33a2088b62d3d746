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
    from ..evaluation.warp import depth_correspondence

    inst = np.asarray(inst_t).reshape(-1)

    def move_with_boxes(pw: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        pw = pw.copy()
        ok = np.ones(len(pw), bool)
        for i in np.unique(inst[inst >= 0]):
            sel = inst == i
            if int(i) not in tf_t or int(i) not in tf_s:
                ok &= ~sel
                continue
            move = np.asarray(tf_s[int(i)]) @ np.linalg.inv(np.asarray(tf_t[int(i)]))
            pw[sel] = pw[sel] @ move[:3, :3].T + move[:3, 3]
        return pw, ok

    return depth_correspondence(cam_t, depth_t, cam_s, depth_s, alpha_t=alpha_t, alpha_s=alpha_s,
                                alpha_min=alpha_min, rel_tol=rel_tol, world_motion=move_with_boxes,
                                method="depth+boxes")
