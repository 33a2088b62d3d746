"""Held-out metrics of 4D reconstructions: PSNR over whole frames and PSNR
inside the moving instances' boxes (the pixels covered by the projected box
of each dynamic instance at the view's frame, pooled over views)."""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence

import numpy as np

from .boxes import BoxTracks

_CORNERS = np.array([[x, y, z] for x in (-0.5, 0.5) for y in (-0.5, 0.5) for z in (-0.5, 0.5)], np.float64)


#: the box's 12 edges: corner pairs that differ in one coordinate
_EDGES = [(i, j) for i in range(8) for j in range(i + 1, 8) if int(np.sum(_CORNERS[i] != _CORNERS[j])) == 1]
_NEAR = 0.05


def box_mask(camera, transforms: Mapping[int, np.ndarray]) -> np.ndarray:
    """(H, W) bool: pixels inside the projected box. A box partly behind the
    camera (a car alongside) is cut at the near plane first: the hull of its
    corners in front and of the points where its edges cross that plane. A
    pose that is not finite covers nothing."""
    import cv2

    mask = np.zeros((camera.height, camera.width), np.uint8)
    w2c = camera.world_to_cam
    for m in transforms.values():
        m = np.asarray(m, np.float64)
        if not np.all(np.isfinite(m)):
            continue
        world = _CORNERS @ m[:3, :3].T + m[:3, 3]
        pc = world @ w2c[:3, :3].T + w2c[:3, 3]
        front = pc[:, 2] > _NEAR
        if not front.any():
            continue
        cut = [pc[i] + (pc[j] - pc[i]) * ((_NEAR - pc[i, 2]) / (pc[j, 2] - pc[i, 2]))
               for i, j in _EDGES if front[i] != front[j]]
        pc = np.concatenate([pc[front], np.asarray(cut).reshape(-1, 3)])
        pc[:, 2] = np.maximum(pc[:, 2], _NEAR)
        uv = np.stack([camera.fx * pc[:, 0] / pc[:, 2] + camera.cx, camera.fy * pc[:, 1] / pc[:, 2] + camera.cy], 1)
        uv = np.clip(uv, -4 * camera.width, 5 * camera.width)  # keep cv2 integer maths sane
        hull = cv2.convexHull(np.round(uv - 0.5).astype(np.int32))
        cv2.fillConvexPoly(mask, hull, 1)
    return mask.astype(bool)


def _psnr(mse: float) -> float:
    return float("inf") if mse <= 0 else -10.0 * math.log10(mse)


def evaluate_4d(gaussians, tracks: BoxTracks, views: Sequence, background=(0.0, 0.0, 0.0)) -> dict:
    """Mean per-view PSNR, and PSNR over all pixels inside moving boxes
    (``psnr_dynamic``; None when no box is seen). ``gaussians`` may be a
    static-only model: it is then rendered without transforms."""
    import torch

    from ..gaussians.render import render
    from ..recon.losses import psnr

    values, sq_sum, n_dyn, n_all = [], 0.0, 0, 0
    dynamic = gaussians.instance_ids is not None and bool((gaussians.instance_ids >= 0).any())
    bg = torch.tensor(background, dtype=torch.float32)
    with torch.no_grad():
        for v in views:
            tf = tracks.transforms_at(float(v.camera.frame_index))
            out = render(gaussians, v.camera, background=bg, instance_transforms=tf if dynamic else None)
            values.append(psnr(out.rgb, v.image))
            mask = box_mask(v.camera, tf)
            if mask.any():
                diff = (out.rgb.clamp(0, 1) - v.image).numpy()[mask]
                sq_sum += float((diff.astype(np.float64) ** 2).sum())
                n_dyn += int(diff.size)
            n_all += mask.size
    return {"psnr": float(np.mean(values)) if values else None, "psnr_per_view": values,
            "psnr_dynamic": _psnr(sq_sum / n_dyn) if n_dyn else None,
            "dynamic_fraction": (n_dyn / 3) / n_all if n_all else 0.0}
