"""K-means on token features, cosine by default (the official FPGS setting).

Uses the maintained ``fast-pytorch-kmeans`` package (torch, spherical mode for
cosine) for the Lloyd iterations. Seeding is done here (k-means++ with a
private generator): the package's own k-means++ indexes past the end when the
data hold many duplicate points (label maps do), and a private generator keeps
runs reproducible without touching the global RNG.
"""

from __future__ import annotations

from typing import Literal

import torch
import torch.nn.functional as F
from torch import Tensor


def kmeans(
    x: Tensor,
    k: int,
    *,
    metric: Literal["cosine", "euclidean"] = "cosine",
    max_iter: int = 100,
    tol: float = 1e-4,
    seed: int = 0,
) -> Tensor:
    """Cluster the rows of x (N, D); returns labels (N,) int64 in [0, k').

    k' <= k: clusters that end up empty are dropped and the rest renumbered
    by first occurrence, so labels are dense and deterministic.
    """
    from fast_pytorch_kmeans import KMeans

    if x.ndim != 2 or x.shape[0] == 0:
        raise ValueError(f"kmeans expects a non-empty (N, D) tensor, got shape {tuple(x.shape)}")
    if k < 1:
        raise ValueError(f"kmeans needs k >= 1, got {k}")
    if metric not in ("cosine", "euclidean"):
        raise ValueError(f"unknown k-means metric {metric!r} (cosine or euclidean)")
    x = x.detach().float()
    if metric == "cosine":
        x = F.normalize(x, dim=-1)  # spherical k-means: seeding on unit vectors too
    k = min(k, x.shape[0])
    init = kmeans_pp_init(x, k, torch.Generator().manual_seed(seed))
    km = KMeans(n_clusters=init.shape[0], mode=metric, max_iter=max_iter, tol=tol)
    labels = km.fit_predict(x, centroids=init).long()
    return _renumber(labels)


def kmeans_pp_init(x: Tensor, k: int, gen: torch.Generator) -> Tensor:
    """k-means++ seeds (k, D): each next seed drawn with probability ~ squared
    distance to the nearest seed; stops early (fewer seeds) when every point
    coincides with a seed."""
    first = int(torch.randint(x.shape[0], (1,), generator=gen))
    seeds = [x[first]]
    d2 = ((x - seeds[0]) ** 2).sum(1)
    for _ in range(1, k):
        total = float(d2.sum())
        if total <= 0:
            break
        idx = int(torch.multinomial(d2 / total, 1, generator=gen))
        seeds.append(x[idx])
        d2 = torch.minimum(d2, ((x - x[idx]) ** 2).sum(1))
    return torch.stack(seeds).clone()


def _renumber(labels: Tensor) -> Tensor:
    """Map labels to 0..k'-1 in order of first occurrence."""
    uniq, first = [], {}
    for v in labels.tolist():
        if v not in first:
            first[v] = len(uniq)
            uniq.append(v)
    lut = torch.full((int(labels.max()) + 1,), -1, dtype=torch.long)
    for v, i in first.items():
        lut[v] = i
    return lut[labels]
