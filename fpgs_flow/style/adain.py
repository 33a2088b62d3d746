"""AdaIN pieces: exact streaming statistics, style attention, local AdaIN.

* :class:`RunningMoments` accumulates per-channel count, mean and M2 over
  chunks (each chunk reduced in its own dtype) and merges them with Chan et
  al.'s pairwise formula in float64, so chunked statistics equal a one-shot
  evaluation up to the rounding inside each chunk.
* :class:`MatchedMoments` accumulates the attention-weighted content moments
  per dictionary row (``content_stats: matched``), merged by addition.
* :func:`style_attention` is softmax(F K^T / temperature) (the official code:
  raw dot products, temperature 100) or the same on unit vectors (cosine).
* :func:`local_adain` is the paper's eq. for Gaussians:
  Sigma_w * (f - mu_c) / (sigma_c + eps) + M_w, eps = 0.01 as in the official code.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

import numpy as np
import torch
import torch.nn.functional as F
from torch import Tensor


@dataclass
class RunningMoments:
    """Per-channel count / mean / M2 with exact chunk merging (Chan's method)."""

    n: float
    mean: np.ndarray  # (C,) float64
    m2: np.ndarray  # (C,) float64

    @classmethod
    def empty(cls, dim: int) -> RunningMoments:
        return cls(0.0, np.zeros(dim), np.zeros(dim))

    @classmethod
    def of(cls, x: Tensor | np.ndarray) -> RunningMoments:
        """Moments of the rows of x (N, C). A torch chunk is reduced in its own
        precision (float32 over a chunk of a few thousand rows loses nothing
        that matters, and converting the chunk to float64 first cost more than
        the whole AdaIN pass); the chunks are merged in float64."""
        if isinstance(x, Tensor):
            t = x.detach()
            if t.shape[0] == 0:
                return cls.empty(t.shape[1])
            mean = t.mean(0)
            m2 = (t - mean).square_().sum(0)
            return cls(float(t.shape[0]), mean.double().cpu().numpy(), m2.double().cpu().numpy())
        a = np.asarray(x, dtype=np.float64)
        if a.shape[0] == 0:
            return cls.empty(a.shape[1])
        mean = a.mean(axis=0)
        return cls(float(a.shape[0]), mean, ((a - mean) ** 2).sum(axis=0))

    def merge(self, other: RunningMoments) -> RunningMoments:
        if other.n == 0:
            return self
        if self.n == 0:
            return other
        n = self.n + other.n
        delta = other.mean - self.mean
        mean = self.mean + delta * (other.n / n)
        m2 = self.m2 + other.m2 + delta**2 * (self.n * other.n / n)
        return RunningMoments(n, mean, m2)

    def add(self, x: Tensor | np.ndarray) -> RunningMoments:
        return self.merge(RunningMoments.of(x))

    def std(self, unbiased: bool = True) -> np.ndarray:
        if self.n < (2 if unbiased else 1):
            raise ValueError(f"cannot compute a std from {self.n:g} samples")
        return np.sqrt(self.m2 / (self.n - 1 if unbiased else self.n))

    def to_dict(self) -> dict:
        return {"n": self.n, "mean": self.mean.tolist(), "m2": self.m2.tolist()}

    @classmethod
    def from_dict(cls, d: dict) -> RunningMoments:
        return cls(float(d["n"]), np.asarray(d["mean"], dtype=np.float64), np.asarray(d["m2"], dtype=np.float64))


@dataclass
class MatchedMoments:
    """Attention-weighted content moments per dictionary row (``content_stats:
    matched``): sums of A_ik, A_ik f_i and A_ik f_i^2 in float64, merged across
    chunks by addition."""

    weight: Tensor  # (T,)
    s1: Tensor  # (T, C)
    s2: Tensor  # (T, C)

    @classmethod
    def empty(cls, rows: int, dim: int) -> MatchedMoments:
        z = torch.zeros(rows, dim, dtype=torch.float64)
        return cls(torch.zeros(rows, dtype=torch.float64), z, z.clone())

    def add(self, attn: Tensor, f: Tensor) -> MatchedMoments:
        """Accumulate rows (opaque Gaussians only): attention (n, T), features (n, C)."""
        a, x = attn.double(), f.double()
        return MatchedMoments(self.weight + a.sum(0), self.s1 + a.T @ x, self.s2 + a.T @ (x * x))

    def finalize(self, fallback_mean: Tensor, fallback_std: Tensor) -> tuple[Tensor, Tensor]:
        """(T, C) mean and std (weighted, with the n/(n-1) correction of an
        unbiased std); rows that almost no Gaussian attends to take the global
        statistics (their weight in any Gaussian's mix is negligible anyway)."""
        w = self.weight[:, None]
        mean = self.s1 / w.clamp_min(1e-12)
        var = (self.s2 / w.clamp_min(1e-12) - mean * mean).clamp_min(0.0) * (w / (w - 1.0).clamp_min(1e-12))
        used = self.weight > 1.0
        mean = torch.where(used[:, None], mean, fallback_mean.double()[None])
        std = torch.where(used[:, None], var.sqrt(), fallback_std.double()[None])
        return mean.float(), std.float()


def mean_std_maps(feat: Tensor, eps: float = 1e-5) -> tuple[Tensor, Tensor]:
    """Per-sample, per-channel mean and std over space of (B,C,H,W) (AdaIN's)."""
    b, c = feat.shape[:2]
    flat = feat.reshape(b, c, -1)
    return flat.mean(-1), (flat.var(-1, unbiased=True) + eps).sqrt()


def adain_maps(content: Tensor, style: Tensor, eps: float = 1e-5) -> Tensor:
    """Classic AdaIN on (B,C,H,W) feature maps."""
    mc, sc = mean_std_maps(content, eps)
    ms, ss = mean_std_maps(style, eps)
    return (content - mc[..., None, None]) / sc[..., None, None] * ss[..., None, None] + ms[..., None, None]


def style_attention(
    features: Tensor, keys: Tensor, temperature: float = 100.0, metric: Literal["dot", "cosine"] = "dot"
) -> Tensor:
    """Attention (N, T) of N query features over T dictionary keys."""
    if metric == "cosine":
        features = F.normalize(features, dim=-1)
        keys = F.normalize(keys, dim=-1)
    elif metric != "dot":
        raise ValueError(f"unknown attention metric {metric!r} (dot or cosine)")
    return torch.softmax(features @ keys.T / temperature, dim=-1)


def local_adain(
    content: Tensor, mu_c: Tensor, sigma_c: Tensor, mean_w: Tensor, std_w: Tensor, eps: float = 0.01
) -> Tensor:
    """Sigma_w * (f - mu_c) / (sigma_c + eps) + M_w, rows = Gaussians."""
    return torch.addcmul(mean_w, content - mu_c, std_w / (sigma_c + eps))
