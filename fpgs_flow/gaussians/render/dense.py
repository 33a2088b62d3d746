"""Brute-force dense reference rasterizer: every pixel against every
Gaussian, O(H*W*N) memory. Only for tests on tiny scenes; it applies the
INRIA compositing rules literally and shares nothing with the fast paths but
their inputs."""

from __future__ import annotations

import torch

from .projection import ALPHA_MAX, ALPHA_MIN, T_MIN


def rasterize_dense(means2d: torch.Tensor, conics: torch.Tensor, opacities: torch.Tensor, colors: torch.Tensor,
                    depths: torch.Tensor, width: int, height: int,
                    background: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Composite front to back; returns image (H, W, C) and alpha (H, W)."""
    dt, dev = colors.dtype, colors.device
    order = torch.argsort(depths, stable=True)
    m, q, o, col = means2d[order], conics[order], opacities[order], colors[order]
    ys, xs = torch.meshgrid(torch.arange(height, device=dev, dtype=dt) + 0.5,
                            torch.arange(width, device=dev, dtype=dt) + 0.5, indexing="ij")
    dx = m[:, 0, None] - xs.reshape(1, -1)  # (N, P)
    dy = m[:, 1, None] - ys.reshape(1, -1)
    power = -0.5 * (q[:, 0, None] * dx * dx + q[:, 2, None] * dy * dy) - q[:, 1, None] * dx * dy
    alpha = torch.clamp(o[:, None] * torch.exp(power), max=ALPHA_MAX)
    alpha = torch.where((alpha >= ALPHA_MIN) & (power <= 0), alpha, torch.zeros_like(alpha))
    one_minus = 1.0 - alpha
    after = torch.cumprod(one_minus, dim=0)  # transmittance after each Gaussian
    before = torch.cat([torch.ones_like(after[:1]), after[:-1]], dim=0)
    keep = (after >= T_MIN).to(dt)  # INRIA stops before the Gaussian that drops T below 1e-4
    weights = alpha * before * keep  # (N, P)
    image = weights.T @ col  # (P, C)
    t_final = torch.prod(torch.where(keep > 0, one_minus, torch.ones_like(one_minus)), dim=0)
    image = image + t_final[:, None] * background[None, :]
    return image.reshape(height, width, -1), (1.0 - t_final).reshape(height, width)
