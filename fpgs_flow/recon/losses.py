"""Photometric losses: L1, SSIM (11x11 Gaussian window, sigma 1.5, as INRIA
3DGS) and PSNR."""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F


def _window(size: int, sigma: float, channels: int, dtype: torch.dtype, device: torch.device) -> torch.Tensor:
    x = torch.arange(size, dtype=dtype, device=device) - (size - 1) / 2
    g = torch.exp(-(x * x) / (2 * sigma * sigma))
    g = g / g.sum()
    return (g[:, None] * g[None, :]).expand(channels, 1, size, size).contiguous()


def ssim(a: torch.Tensor, b: torch.Tensor, window: int = 11, sigma: float = 1.5,
         mask: torch.Tensor | None = None) -> torch.Tensor:
    """Mean SSIM of two (H, W, C) images in [0, 1] (zero-padded borders);
    with ``mask`` (H, W) the mask-weighted mean of the SSIM map."""
    x = a.permute(2, 0, 1)[None]
    y = b.permute(2, 0, 1)[None]
    c = x.shape[1]
    w = _window(window, sigma, c, x.dtype, x.device)
    pad = window // 2
    mu_x = F.conv2d(x, w, padding=pad, groups=c)
    mu_y = F.conv2d(y, w, padding=pad, groups=c)
    sxx = F.conv2d(x * x, w, padding=pad, groups=c) - mu_x * mu_x
    syy = F.conv2d(y * y, w, padding=pad, groups=c) - mu_y * mu_y
    sxy = F.conv2d(x * y, w, padding=pad, groups=c) - mu_x * mu_y
    c1, c2 = 0.01 ** 2, 0.03 ** 2
    s = ((2 * mu_x * mu_y + c1) * (2 * sxy + c2)) / ((mu_x * mu_x + mu_y * mu_y + c1) * (sxx + syy + c2))
    if mask is None:
        return s.mean()
    m = mask.to(s.dtype)
    return (s[0].mean(0) * m).sum() / m.sum().clamp_min(1.0)


def l1(a: torch.Tensor, b: torch.Tensor, mask: torch.Tensor | None = None) -> torch.Tensor:
    """Mean absolute difference; with ``mask`` (H, W) the mask-weighted mean."""
    if mask is None:
        return (a - b).abs().mean()
    m = mask.to(a.dtype)
    return ((a - b).abs().mean(-1) * m).sum() / m.sum().clamp_min(1.0)


def photometric_loss(render: torch.Tensor, target: torch.Tensor, lambda_dssim: float = 0.2,
                     mask: torch.Tensor | None = None) -> torch.Tensor:
    """(1 - lambda) * L1 + lambda * (1 - SSIM), over the pixels of ``mask``
    (H, W) weights when given."""
    return (1.0 - lambda_dssim) * l1(render, target, mask) + lambda_dssim * (1.0 - ssim(render, target, mask=mask))


def psnr(a: torch.Tensor, b: torch.Tensor) -> float:
    """PSNR in dB of images in [0, 1] (a is clamped)."""
    mse = float(((a.clamp(0, 1) - b) ** 2).mean())
    return float("inf") if mse == 0 else -10.0 * math.log10(mse)
