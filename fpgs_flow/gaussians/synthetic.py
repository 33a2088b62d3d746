"""Random Gaussian scenes for tests, benchmarks and demos."""

from __future__ import annotations

import torch

from .tensors import GaussianTensors


def random_gaussians(n: int, sh_degree: int = 3, seed: int = 0, extent: float = 1.0,
                     log_scale_range: tuple[float, float] = (-4.5, -3.5), dtype: torch.dtype = torch.float32,
                     latent_dim: int | None = None) -> GaussianTensors:
    """``n`` Gaussians uniform in the cube [-extent, extent]^3 with random
    rotations, log-scales in ``log_scale_range`` (relative to extent 1),
    opacities and SH coefficients."""
    g = torch.Generator().manual_seed(seed)
    lo, hi = log_scale_range
    scale_shift = float(torch.log(torch.tensor(extent)))
    sh = torch.randn(n, (sh_degree + 1) ** 2, 3, generator=g, dtype=dtype) * 0.3
    sh[:, 0] *= 3.0
    return GaussianTensors(
        means=(torch.rand(n, 3, generator=g, dtype=dtype) * 2 - 1) * extent,
        quats=torch.randn(n, 4, generator=g, dtype=dtype),
        log_scales=torch.rand(n, 3, generator=g, dtype=dtype) * (hi - lo) + lo + scale_shift,
        opacity_logits=torch.randn(n, generator=g, dtype=dtype),
        sh=sh,
        latents=None if latent_dim is None else torch.randn(n, latent_dim, generator=g, dtype=dtype),
    )
