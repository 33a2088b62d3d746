"""Pictures of the semantic field that users can look at.

- PCA colouring: the lifted latents projected on their first three principal
  components (opacity-weighted), rendered from a view;
- similarity heatmap: cosine similarity between a chosen reference patch's
  feature and every Gaussian's decoded feature, rendered from a view (as the
  paper's multi-reference figure).
"""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path

import numpy as np
import torch

from fpgs_flow.errors import UserInputError


def pca_colors(latents: torch.Tensor, weights: torch.Tensor | None = None, max_rows: int = 200_000,
               seed: int = 0) -> torch.Tensor:
    """(N, D) latents -> (N, 3) colours in [0, 1] from the top-3 weighted PCA axes
    (each axis stretched between its 1st and 99th percentile)."""
    x = latents.float()
    gen = torch.Generator().manual_seed(seed)
    idx = torch.randperm(x.shape[0], generator=gen)[:max_rows] if x.shape[0] > max_rows else torch.arange(x.shape[0])
    xs = x[idx]
    w = torch.ones(xs.shape[0]) if weights is None else weights.float()[idx].clamp_min(0)
    if float(w.sum()) <= 0:
        w = torch.ones_like(w)
    mean = (xs * w[:, None]).sum(0) / w.sum()
    xc = (xs - mean) * w.sqrt()[:, None]
    _, _, vh = torch.linalg.svd(xc, full_matrices=False)
    axes = vh[:3].T  # (D, 3)
    if axes.shape[1] < 3:
        axes = torch.cat([axes, torch.zeros(axes.shape[0], 3 - axes.shape[1])], dim=1)
    proj_s = (xs - mean) @ axes
    lo = torch.quantile(proj_s, 0.01, dim=0)
    hi = torch.quantile(proj_s, 0.99, dim=0)
    proj = (x - mean) @ axes
    return ((proj - lo) / (hi - lo).clamp_min(1e-8)).clamp(0, 1)


def _render_channels(gaussians, camera, values: torch.Tensor, backend: str = "auto") -> tuple[np.ndarray, np.ndarray]:
    from fpgs_flow.gaussians.render import render

    with torch.no_grad():
        res = render(gaussians.detach(), camera, features=values.to(gaussians.means.device), backend=backend)
    return res.features.cpu().numpy(), res.alpha.cpu().numpy()


def render_pca(gaussians, latents: torch.Tensor, camera, weights: torch.Tensor | None = None,
               backend: str = "auto") -> np.ndarray:
    """(H, W, 3) uint8 PCA picture of the latents from ``camera`` (black background)."""
    feats, _ = _render_channels(gaussians, camera, pca_colors(latents, weights), backend)
    return (np.clip(feats, 0, 1) * 255 + 0.5).astype(np.uint8)


def reference_patch_feature(fmap: np.ndarray, x: float, y: float, radius: int = 1) -> np.ndarray:
    """Mean feature of the (2r+1)^2 patch around fractional position (x, y) in [0, 1] of a feature map."""
    h, w, _ = fmap.shape
    if not (0 <= x <= 1 and 0 <= y <= 1):
        raise UserInputError(f"reference patch position ({x}, {y}) must be fractions in [0, 1]")
    cy, cx = min(h - 1, int(y * h)), min(w - 1, int(x * w))
    patch = fmap[max(0, cy - radius) : cy + radius + 1, max(0, cx - radius) : cx + radius + 1]
    return patch.reshape(-1, fmap.shape[2]).mean(0)


@torch.no_grad()
def gaussian_similarity(latents: torch.Tensor, decoder: Callable[[torch.Tensor], torch.Tensor], query: np.ndarray,
                        rows: int = 65536) -> torch.Tensor:
    """Cosine similarity (N,) between each Gaussian's decoded feature and ``query``."""
    q = torch.nn.functional.normalize(torch.as_tensor(query, dtype=torch.float32).flatten(), dim=0)
    out = []
    for s in range(0, latents.shape[0], rows):
        f = torch.nn.functional.normalize(decoder(latents[s : s + rows].float()), dim=-1)
        out.append(f @ q)
    return torch.cat(out) if out else torch.zeros(0)


def render_similarity(gaussians, similarity: torch.Tensor, camera, rgb: np.ndarray | None = None,
                      backend: str = "auto") -> np.ndarray:
    """(H, W, 3) uint8 heatmap (JET, similarity 0..1; negative clipped), blended
    50/50 over ``rgb`` when given, transparent where nothing is rendered."""
    import cv2

    feats, alpha = _render_channels(gaussians, camera, similarity.float()[:, None], backend)
    sim = np.where(alpha > 1e-6, feats[..., 0] / np.maximum(alpha, 1e-6), 0.0)
    heat = cv2.applyColorMap((np.clip(sim, 0, 1) * 255).astype(np.uint8), cv2.COLORMAP_JET)[..., ::-1]
    a = np.clip(alpha, 0, 1)[..., None]
    base = np.zeros_like(heat, dtype=np.float32) if rgb is None else rgb.astype(np.float32)
    mix = 0.5 if rgb is not None else 1.0
    out = base * (1 - mix * a) + heat.astype(np.float32) * mix * a
    return np.clip(out + 0.5, 0, 255).astype(np.uint8)


def render_rgb(gaussians, camera, backend: str = "auto") -> np.ndarray:
    from fpgs_flow.gaussians.render import render

    with torch.no_grad():
        res = render(gaussians.detach(), camera, backend=backend)
    return (np.clip(res.rgb.cpu().numpy(), 0, 1) * 255 + 0.5).astype(np.uint8)


def write_png(path: str | Path, rgb: np.ndarray) -> Path:
    import cv2

    p = Path(path)
    p.parent.mkdir(parents=True, exist_ok=True)
    if not cv2.imwrite(str(p), np.ascontiguousarray(rgb[..., ::-1])):
        raise OSError(f"{p}: could not write PNG")
    return p
