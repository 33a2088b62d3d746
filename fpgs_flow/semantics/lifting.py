"""Giving every Gaussian a semantic latent from per-view latent maps.

Two methods, both with the geometry frozen:

- ``average`` (training-free; not in the paper): a Gaussian's latent is the
  average of the latent pixels it contributes to, weighted by its render
  weight alpha_i * T_i at each pixel, over all views. The weights come from
  autograd: for zero features f rendered as F = sum_i w_i f_i, the gradient of
  sum_p <F_p, z_p> with respect to f_i is sum_p w_ip z_p, so one forward and
  backward pass per view gives both the weighted sum (target z) and the total
  weight (an extra channel of ones).
- ``distill`` (the paper's way): optimise per-Gaussian latents so the
  rendered latent maps match the targets under an L1 loss (Adam, lr 0.0025;
  ``init="randn"`` as the official code or ``"zeros"``, which the lift stage
  uses because the autoencoder's latents are small). Unlike the official
  code the geometry is frozen and the semantic loss is the only loss.

Gaussians that no view sees keep a zero latent (``weight`` = 0 tells them apart).
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any, Protocol

import numpy as np
import torch

from fpgs_flow.recon.sparse_adam import SparseAdam


class LatentViews(Protocol):
    """Random access to (camera at the map's resolution, (h, w, D) target latent map)."""

    def __len__(self) -> int: ...

    def __getitem__(self, i: int) -> tuple[Any, np.ndarray]: ...


@dataclass
class ListViews:
    """In-memory views, for tests and small scenes."""

    cameras: list
    maps: list[np.ndarray]

    def __len__(self) -> int:
        return len(self.cameras)

    def __getitem__(self, i: int) -> tuple[Any, np.ndarray]:
        return self.cameras[i], self.maps[i]


@dataclass
class LiftResult:
    latents: torch.Tensor  # (N, D) float32
    weight: torch.Tensor  # (N,) float64 total render weight over all views
    method: str
    views_used: int
    iterations: int = 0
    final_loss: float | None = None

    @property
    def seen(self) -> torch.Tensor:
        return self.weight > 0


def _frozen(gaussians):
    return gaussians.detach() if hasattr(gaussians, "detach") else gaussians


def _render_kwargs(views: LatentViews, i: int) -> dict:
    """Extra render() arguments of a view (e.g. ``instance_transforms`` of a 4D scene at that frame)."""
    fn = getattr(views, "render_kwargs", None)
    return dict(fn(i)) if fn is not None else {}


def lift_average(gaussians, views: LatentViews, *, backend: str = "auto", min_weight: float = 1e-8,
                 progress: Callable[[float, str], None] | None = None) -> LiftResult:
    """Render-weight-weighted average of the target latents, one pass per view."""
    from fpgs_flow.gaussians.render import render

    g = _frozen(gaussians)
    n = g.n
    num: torch.Tensor | None = None
    den = torch.zeros(n, dtype=torch.float64)
    for vi in range(len(views)):
        cam, zmap = views[vi]
        z = torch.as_tensor(np.ascontiguousarray(zmap), dtype=torch.float32, device=g.means.device)
        d = z.shape[-1]
        if num is None:
            num = torch.zeros(n, d, dtype=torch.float64)
        probe = torch.zeros(n, d + 1, dtype=torch.float32, device=g.means.device, requires_grad=True)
        res = render(g, cam, features=probe, backend=backend, **_render_kwargs(views, vi))
        target = torch.cat([z, torch.ones_like(z[..., :1])], dim=-1)
        if res.features.shape != target.shape:
            raise ValueError(f"view {vi}: rendered {tuple(res.features.shape)} but target map is {tuple(target.shape)}")
        (grad,) = torch.autograd.grad((res.features * target).sum(), probe)
        num += grad[:, :d].double().cpu()
        den += grad[:, d].double().cpu()
        if progress is not None:
            progress((vi + 1) / len(views), f"average: view {vi + 1}/{len(views)}")
    if num is None:
        raise ValueError("lift_average: no views")
    return average_from_sums(num.numpy(), den.numpy(), min_weight, len(views))


def average_from_sums(num: np.ndarray, den: np.ndarray, min_weight: float, views_used: int) -> LiftResult:
    """The ``average`` lift from per-row sums of weight x latent (``num``) and
    weight (``den``): rows weighed at most ``min_weight`` keep a zero latent."""
    seen = den > min_weight
    lat = np.zeros_like(num)
    lat[seen] = num[seen] / den[seen, None]
    return LiftResult(latents=torch.from_numpy(lat).float(), weight=torch.from_numpy(np.where(seen, den, 0.0)),
                      method="average", views_used=views_used)


def render_weight(gaussians, views: LatentViews, *, backend: str = "auto") -> torch.Tensor:
    """Total render weight per Gaussian over the views (visibility), (N,) float64."""
    from fpgs_flow.gaussians.render import render

    g = _frozen(gaussians)
    den = torch.zeros(g.n, dtype=torch.float64)
    for vi in range(len(views)):
        cam, zmap = views[vi]
        probe = torch.zeros(g.n, 1, device=g.means.device, requires_grad=True)
        res = render(g, cam, features=probe, backend=backend, **_render_kwargs(views, vi))
        (grad,) = torch.autograd.grad(res.features.sum(), probe)
        den += grad[:, 0].double().cpu()
    return den


def lift_distill(gaussians, views: LatentViews, *, iterations: int = 3000, lr: float = 0.0025,
                 init: str = "randn", seed: int = 0, backend: str = "auto", optimizer: str = "adam",
                 lr_final: float | None = None,
                 progress: Callable[[float, str], None] | None = None,
                 callback: Callable[[int, torch.Tensor], bool | None] | None = None) -> LiftResult:
    """Optimise per-Gaussian latents through the rasterizer with an L1 loss.

    Views are visited in seeded random order (a fresh permutation per pass).
    The defaults are the official ones (Adam, lr 0.0025, randn init).
    ``optimizer="sparse_adam"`` updates only the Gaussians this view reaches
    (see :class:`SparseAdam`); ``lr_final`` decays the learning rate
    log-linearly from ``lr`` to ``lr_final`` over the iterations (as 3DGS does
    for positions). ``callback(iteration, latents)`` is called after each step
    (for curves); if it returns True the optimisation stops there."""
    from fpgs_flow.gaussians.render import render
    from fpgs_flow.recon.trainer import log_linear_lr

    if len(views) == 0:
        raise ValueError("lift_distill: no views")
    if optimizer not in ("adam", "sparse_adam"):
        raise ValueError(f"lift_distill: optimizer must be 'adam' or 'sparse_adam', got {optimizer!r}")
    if lr <= 0 or (lr_final is not None and lr_final <= 0):
        raise ValueError(f"lift_distill: learning rates must be positive, got lr={lr} lr_final={lr_final}")
    g = _frozen(gaussians)
    _, z0 = views[0]
    d = int(np.asarray(z0).shape[-1])
    gen = torch.Generator().manual_seed(seed)
    if init == "randn":
        lat0 = torch.randn(g.n, d, generator=gen)
    elif init == "zeros":
        lat0 = torch.zeros(g.n, d)
    else:
        raise ValueError(f"lift_distill: init must be 'randn' or 'zeros', got {init!r}")
    latents = lat0.to(g.means.device).requires_grad_(True)
    opt = SparseAdam(latents, lr=lr) if optimizer == "sparse_adam" else torch.optim.Adam([latents], lr=lr)
    order: list[int] = []
    loss_val = None
    done = 0
    for it in range(iterations):
        if lr_final is not None:
            for group in opt.param_groups:
                group["lr"] = log_linear_lr(it, lr, lr_final, iterations - 1)
        if not order:
            order = torch.randperm(len(views), generator=gen).tolist()
        vi = order.pop()
        cam, zmap = views[vi]
        z = torch.as_tensor(np.ascontiguousarray(zmap), dtype=torch.float32, device=g.means.device)
        res = render(g, cam, features=latents, backend=backend, **_render_kwargs(views, vi))
        loss = (res.features - z).abs().mean()
        opt.zero_grad()
        loss.backward()
        opt.step()
        loss_val = float(loss.detach())
        done = it + 1
        if progress is not None and (it % 10 == 0 or it == iterations - 1):
            progress((it + 1) / iterations, f"distill: iteration {it + 1}/{iterations} L1 {loss_val:.4f}")
        if callback is not None and callback(it + 1, latents.detach()):
            break
    return LiftResult(latents=latents.detach().float().cpu(), weight=torch.ones(g.n, dtype=torch.float64),
                      method="distill", views_used=len(views), iterations=done, final_loss=loss_val)


@torch.no_grad()
def decode_latents(decoder: Callable[[torch.Tensor], torch.Tensor], latents: torch.Tensor,
                   rows: int = 65536) -> torch.Tensor:
    """Decode (N, D) latents to (N, C) features in row chunks."""
    return torch.cat([decoder(latents[s : s + rows]) for s in range(0, latents.shape[0], rows)]) if latents.shape[0] else latents


@torch.no_grad()
def classify(features: torch.Tensor, keys: torch.Tensor, rows: int = 65536) -> torch.Tensor:
    """Index of the most cosine-similar key for each row of ``features``."""
    kn = torch.nn.functional.normalize(keys.float(), dim=-1)
    out = []
    for s in range(0, features.shape[0], rows):
        f = torch.nn.functional.normalize(features[s : s + rows].float(), dim=-1)
        out.append((f @ kn.T).argmax(-1))
    return torch.cat(out) if out else torch.zeros(0, dtype=torch.long)


def class_accuracy(predicted: torch.Tensor | np.ndarray, truth: torch.Tensor | np.ndarray,
                   weights: torch.Tensor | np.ndarray | None = None) -> float:
    """(Weighted) fraction of rows where predicted == truth."""
    p, t = np.asarray(predicted), np.asarray(truth)
    ok = (p == t).astype(np.float64)
    if weights is None:
        return float(ok.mean()) if ok.size else float("nan")
    w = np.asarray(weights, dtype=np.float64)
    return float((ok * w).sum() / w.sum()) if w.sum() > 0 else float("nan")


def lift(method: str, gaussians, views: LatentViews, **kwargs) -> LiftResult:
    """One entry for both methods: ``method`` is "average" or "distill"."""
    if method == "average":
        return lift_average(gaussians, views, **kwargs)
    if method == "distill":
        return lift_distill(gaussians, views, **kwargs)
    raise ValueError(f"unknown lifting method {method!r}; expected 'average' or 'distill'")


def views_subset(views: LatentViews, indices: Sequence[int]) -> ListViews:
    return ListViews([views[i][0] for i in indices], [views[i][1] for i in indices])

