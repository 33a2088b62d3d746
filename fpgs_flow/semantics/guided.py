"""Guided filtering of feature maps (He et al.), as FPGS does to sharpen DINO
features along image edges before distilling them.

Fast path: ``cv2.ximgproc`` (its guided filter takes at most 128 channels per
call, so the 384 channels are filtered in groups against one precomputed
guide). Reference: :func:`guided_filter_reference`, a plain-torch version of
the colour-guide filter used by the tests.

Difference from the official code: FPGS uses the *fast* guided filter
(subsampling 2); OpenCV's filter is the exact one, so results are slightly
sharper and the cost is about 4x higher.
"""

from __future__ import annotations

import numpy as np
import torch
import torch.nn.functional as F

MAX_CV_CHANNELS = 128


def _as_float_guide(guide: np.ndarray) -> np.ndarray:
    g = np.asarray(guide)
    if g.dtype == np.uint8:
        g = g.astype(np.float32) / 255.0
    return np.ascontiguousarray(g, dtype=np.float32)


def resize_features(features: np.ndarray, size: tuple[int, int]) -> np.ndarray:
    """Bilinear resize of an (h, w, C) map to ``size`` (H, W) (pixel-centre aligned)."""
    if features.shape[:2] == tuple(size):
        return np.ascontiguousarray(features, dtype=np.float32)
    t = torch.from_numpy(np.ascontiguousarray(features, dtype=np.float32)).permute(2, 0, 1)[None]
    t = F.interpolate(t, size=tuple(size), mode="bilinear", align_corners=False)
    return t[0].permute(1, 2, 0).contiguous().numpy()


def guided_filter(guide: np.ndarray, src: np.ndarray, radius: int = 30, eps: float = 1e-3) -> np.ndarray:
    """Filter ``src`` (H, W, C) float with ``guide`` (H, W, 3) image (uint8 or [0,1] float)."""
    import cv2

    g = _as_float_guide(guide)
    src = np.ascontiguousarray(src, dtype=np.float32)
    if g.shape[:2] != src.shape[:2]:
        raise ValueError(f"guide {g.shape[:2]} and features {src.shape[:2]} differ in size")
    flt = cv2.ximgproc.createGuidedFilter(g, int(radius), float(eps))
    if src.ndim == 2:
        return flt.filter(src)
    out = np.empty_like(src)
    for c0 in range(0, src.shape[2], MAX_CV_CHANNELS):
        part = np.ascontiguousarray(src[..., c0 : c0 + MAX_CV_CHANNELS])
        res = flt.filter(part)
        out[..., c0 : c0 + part.shape[2]] = res.reshape(part.shape)
    return out


def guided_upsample(
    features: np.ndarray,
    guide: np.ndarray,
    radius: int = 30,
    eps: float = 1e-3,
    out_size: tuple[int, int] | None = None,
) -> np.ndarray:
    """Token-grid features (h, w, C) -> guided-filtered features at the guide's
    resolution, optionally resized to ``out_size`` (H', W') afterwards."""
    up = resize_features(features, guide.shape[:2])
    out = guided_filter(guide, up, radius, eps)
    if out_size is not None and tuple(out_size) != out.shape[:2]:
        out = resize_features(out, out_size)
    return out


def _box_mean(x: torch.Tensor, r: int) -> torch.Tensor:
    """Mean over (2r+1)^2 windows of a (B, H, W) tensor; borders mirrored with the
    edge pixel repeated (OpenCV's BORDER_REFLECT, which its guided filter uses)."""
    rows = torch.from_numpy(np.pad(np.arange(x.shape[1]), r, mode="symmetric"))
    cols = torch.from_numpy(np.pad(np.arange(x.shape[2]), r, mode="symmetric"))
    x = x[:, rows][:, :, cols]
    return F.avg_pool2d(x[:, None], 2 * r + 1, stride=1)[:, 0]


def guided_filter_reference(guide: np.ndarray, src: np.ndarray, radius: int = 30, eps: float = 1e-3) -> np.ndarray:
    """Plain-torch colour-guide guided filter (float64), for checking the fast path."""
    g = torch.from_numpy(_as_float_guide(guide)).double().permute(2, 0, 1)  # (3,H,W)
    p = torch.from_numpy(np.ascontiguousarray(src, dtype=np.float32)).double()
    squeeze = p.ndim == 2
    p = (p[None] if squeeze else p.permute(2, 0, 1))  # (C,H,W)
    r = int(radius)
    mean_i = _box_mean(g, r)  # (3,H,W)
    mean_p = _box_mean(p, r)  # (C,H,W)
    ii = torch.stack([g[i] * g[j] for i in range(3) for j in range(3)])
    cov_ii = (_box_mean(ii, r) - torch.stack([mean_i[i] * mean_i[j] for i in range(3) for j in range(3)]))
    cov_ii = cov_ii.reshape(3, 3, *g.shape[1:]).permute(2, 3, 0, 1) + eps * torch.eye(3, dtype=torch.float64)
    ip = (g[:, None] * p[None]).reshape(-1, *p.shape[1:])  # (3*C,H,W)
    cov_ip = (_box_mean(ip, r).reshape(3, p.shape[0], *p.shape[1:]) - mean_i[:, None] * mean_p[None])
    a = torch.linalg.solve(cov_ii[None].expand(p.shape[0], -1, -1, -1, -1), cov_ip.permute(1, 2, 3, 0)[..., None])[..., 0]
    a = a.permute(0, 3, 1, 2)  # (C,3,H,W)
    b = mean_p - (a * mean_i[None]).sum(1)
    mean_a = _box_mean(a.reshape(-1, *p.shape[1:]), r).reshape(a.shape)
    mean_b = _box_mean(b, r)
    q = (mean_a * g[None]).sum(1) + mean_b
    out = q[0] if squeeze else q.permute(1, 2, 0)
    return out.float().numpy()
