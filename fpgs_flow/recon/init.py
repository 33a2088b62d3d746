"""Initial Gaussians from points (SfM, LiDAR) or random in a box, and
sky points on a far sphere."""

from __future__ import annotations

from collections.abc import Sequence
from typing import TYPE_CHECKING

import numpy as np
import torch

from ..gaussians.layout import SH_C0, num_sh_rest
from ..gaussians.tensors import GaussianTensors

if TYPE_CHECKING:
    from .views import View


def _inverse_sigmoid(p: float) -> float:
    return float(np.log(p / (1.0 - p)))


def gaussians_from_points(xyz: np.ndarray, rgb: np.ndarray, sh_degree: int = 3, opacity: float = 0.1,
                          max_points: int | None = None, seed: int = 0) -> GaussianTensors:
    """One isotropic Gaussian per point: scale = RMS distance to its 3
    nearest neighbours (INRIA), colour from ``rgb`` (uint8), opacity 0.1."""
    from scipy.spatial import cKDTree

    xyz = np.asarray(xyz, np.float64)
    rgb = np.asarray(rgb)
    if xyz.ndim != 2 or xyz.shape[1] != 3 or len(xyz) == 0:
        raise ValueError(f"initial points must be a non-empty (N, 3) array, got {xyz.shape}")
    if max_points is not None and len(xyz) > max_points:
        idx = np.sort(np.random.default_rng(seed).choice(len(xyz), max_points, replace=False))
        xyz, rgb = xyz[idx], rgb[idx]
    n = len(xyz)
    k = min(4, n)
    if n > 1:
        d, _ = cKDTree(xyz).query(xyz, k=k)
        mean_sq = np.mean(d[:, 1:] ** 2, axis=1)
    else:
        mean_sq = np.ones(1)
    scale = np.sqrt(np.maximum(mean_sq, 1e-14))
    colors = rgb.astype(np.float32) / 255.0 if rgb.dtype == np.uint8 else rgb.astype(np.float32)
    sh = torch.zeros(n, 1 + num_sh_rest(sh_degree), 3)
    sh[:, 0] = torch.from_numpy((colors - 0.5) / SH_C0)
    quats = torch.zeros(n, 4)
    quats[:, 0] = 1.0
    return GaussianTensors(
        means=torch.from_numpy(xyz.astype(np.float32)),
        quats=quats,
        log_scales=torch.from_numpy(np.log(scale).astype(np.float32))[:, None].repeat(1, 3),
        opacity_logits=torch.full((n,), _inverse_sigmoid(opacity)),
        sh=sh,
    )


def random_points(n: int, lo: np.ndarray, hi: np.ndarray, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """``n`` uniform points in the box [lo, hi] with random colours."""
    rng = np.random.default_rng(seed)
    xyz = rng.uniform(np.asarray(lo, float), np.asarray(hi, float), size=(n, 3))
    rgb = rng.integers(0, 256, size=(n, 3), dtype=np.uint8)
    return xyz, rgb


def add_sky_points(xyz: np.ndarray, rgb: np.ndarray, views: Sequence[View], center: np.ndarray, extent: float,
                   n: int, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """``xyz``/``rgb`` plus ``n`` points on a sphere of 3x the scene extent
    (beyond the farthest point), coloured by the mean image colour, so that
    distant background (sky) has Gaussians to fit it."""
    rng = np.random.default_rng(seed + 1)
    d = rng.normal(size=(n, 3))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    radius = 3.0 * extent + float(np.linalg.norm(xyz - center, axis=1).max()) if len(xyz) else 3.0 * extent
    mean_rgb = np.mean([v.image.reshape(-1, 3).mean(0).numpy() for v in views], axis=0)
    sky = np.repeat((np.clip(mean_rgb, 0, 1) * 255).astype(np.uint8)[None], n, axis=0)
    return np.concatenate([xyz, center + radius * d]), np.concatenate([rgb, sky])
