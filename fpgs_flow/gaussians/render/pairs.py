"""Pure-PyTorch rasterizer on sparse (pixel, Gaussian) pairs.

Every visible Gaussian emits one pair per pixel of its tight footprint box;
pairs are sorted by pixel (stable, after a depth sort, so each pixel's list is
front to back), transmittance is a segmented cumulative sum of log(1 - alpha)
in float64, and colours are scattered with ``index_add``. Autograd does the
backward pass. This is the plain-torch path that the numba tile kernels are
checked against; it needs memory proportional to the number of pairs.
"""

from __future__ import annotations

import torch

from .projection import ALPHA_MAX, ALPHA_MIN, T_MIN


def make_pairs(bbox: torch.Tensor, order: torch.Tensor, width: int) -> tuple[torch.Tensor, torch.Tensor]:
    """(pixel id, Gaussian index) of every pixel in every box, Gaussians
    visited in ``order``; returns them sorted by pixel, depth order kept."""
    b = bbox[order]
    bw = (b[:, 2] - b[:, 0] + 1).clamp_min(0)
    bh = (b[:, 3] - b[:, 1] + 1).clamp_min(0)
    counts = bw * bh
    total = int(counts.sum())
    gid = torch.repeat_interleave(order, counts, output_size=total)
    starts = torch.cumsum(counts, 0) - counts
    local = torch.arange(total, device=bbox.device) - torch.repeat_interleave(starts, counts, output_size=total)
    bw_r = torch.repeat_interleave(bw, counts, output_size=total)
    px = torch.repeat_interleave(b[:, 0], counts, output_size=total) + local % bw_r
    py = torch.repeat_interleave(b[:, 1], counts, output_size=total) + local // bw_r
    pix = py * width + px
    pix_sorted, perm = torch.sort(pix, stable=True)
    return pix_sorted, gid[perm]


def rasterize_pairs(means2d: torch.Tensor, conics: torch.Tensor, opacities: torch.Tensor, colors: torch.Tensor,
                    depths: torch.Tensor, bbox: torch.Tensor, width: int, height: int,
                    background: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Composite (M visible Gaussians) front to back; returns image (H, W, C)
    and alpha (H, W)."""
    dt, dev = colors.dtype, colors.device
    n_pix, n_ch = width * height, colors.shape[1]
    order = torch.argsort(depths.detach(), stable=True)
    pix, gid = make_pairs(bbox, order, width)
    px = (pix % width).to(dt) + 0.5
    py = torch.div(pix, width, rounding_mode="floor").to(dt) + 0.5
    dx = means2d[gid, 0] - px
    dy = means2d[gid, 1] - py
    q = conics[gid]
    power = -0.5 * (q[:, 0] * dx * dx + q[:, 2] * dy * dy) - q[:, 1] * dx * dy
    alpha = torch.clamp(opacities[gid] * torch.exp(power), max=ALPHA_MAX)
    alpha = torch.where((alpha >= ALPHA_MIN) & (power <= 0), alpha, torch.zeros_like(alpha))
    log1m = torch.log1p(-alpha.to(torch.float64))
    # Segmented cumulative sums: subtract the running total at each pixel's start.
    cum = torch.cumsum(log1m, 0)
    first = torch.ones_like(pix, dtype=torch.bool)
    first[1:] = pix[1:] != pix[:-1]
    seg_id = torch.cumsum(first.to(torch.int64), 0) - 1
    start_cum = (cum - log1m)[first]
    incl = cum - start_cum[seg_id]  # log T after this pair
    excl = incl - log1m  # log T before this pair
    keep = incl >= torch.log(torch.tensor(T_MIN, dtype=torch.float64))
    weights = (alpha.to(torch.float64) * torch.exp(excl) * keep).to(dt)
    image = torch.zeros(n_pix, n_ch, dtype=dt, device=dev).index_add_(0, pix, weights[:, None] * colors[gid])
    log_t = torch.zeros(n_pix, dtype=torch.float64, device=dev).index_add_(0, pix, log1m * keep)
    t_final = torch.exp(log_t).to(dt)
    image = image + t_final[:, None] * background[None, :]
    return image.reshape(height, width, n_ch), (1.0 - t_final).reshape(height, width)
