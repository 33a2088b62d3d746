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

import json
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Protocol

import numpy as np
import torch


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
    seen = den > min_weight
    lat = torch.zeros_like(num)
    lat[seen] = num[seen] / den[seen, None]
    return LiftResult(latents=lat.float(), weight=torch.where(seen, den, torch.zeros_like(den)), method="average",
                      views_used=len(views))


#: what a lifting render reads of a view's Gaussians (no SH rest, no latents:
#: the probe features replace the colours)
LIFT_FIELDS = ("means", "quats", "log_scales", "opacity_logits", "sh_dc", "instance_id")


def _accumulate_store(store, views: LatentViews, a: int, b: int, backend: str,
                      progress: Callable[[float, str], None] | None) -> tuple[np.ndarray | None, np.ndarray, int]:
    """Sums over the views of render weight x latent (``num``, (b-a, D)) and
    of render weight (``den``) for store rows [a, b), each view reading only
    the Gaussians that can reach it; views reading none of those rows are not
    rendered. Returns (num or None when no view did, den, views used)."""
    from fpgs_flow.gaussians.render import render
    from fpgs_flow.gaussians.visible import read_view

    num: np.ndarray | None = None
    den = np.zeros(b - a, dtype=np.float64)
    used = 0
    for vi in range(len(views)):
        cam, zmap = views[vi]
        vg = read_view(store, cam, fields=LIFT_FIELDS)
        mine = (vg.rows >= a) & (vg.rows < b)
        if progress is not None:
            progress((vi + 1) / len(views), f"average: view {vi + 1}/{len(views)} ({vg.gaussians.n} Gaussians read)")
        if not mine.any():
            continue
        z = torch.as_tensor(np.ascontiguousarray(zmap), dtype=torch.float32)
        d = z.shape[-1]
        if num is None:
            num = np.zeros((b - a, d), dtype=np.float64)
        probe = torch.zeros(vg.gaussians.n, d + 1, dtype=torch.float32, requires_grad=True)
        res = render(vg.gaussians, cam, features=probe, backend=backend,
                     colors=torch.zeros(vg.gaussians.n, 3), **_render_kwargs(views, vi))
        target = torch.cat([z, torch.ones_like(z[..., :1])], dim=-1)
        if res.features.shape != target.shape:
            raise ValueError(f"view {vi}: rendered {tuple(res.features.shape)} but target map is {tuple(target.shape)}")
        (grad,) = torch.autograd.grad((res.features * target).sum(), probe)
        idx = vg.rows[mine] - a
        g = grad[torch.from_numpy(mine)].double().numpy()
        num[idx] += g[:, :d]  # a view's rows are distinct: plain fancy-index addition is exact
        den[idx] += g[:, d]
        used += 1
    return num, den, used


def _average(num: np.ndarray | None, den: np.ndarray, d: int, min_weight: float, used: int) -> LiftResult:
    n = len(den)
    num = np.zeros((n, d)) if num is None else num
    seen = den > min_weight
    lat = np.zeros_like(num)
    lat[seen] = num[seen] / den[seen, None]
    return LiftResult(latents=torch.from_numpy(lat).float(), weight=torch.from_numpy(np.where(seen, den, 0.0)),
                      method="average", views_used=used)


def lift_average_store(store, views: LatentViews, *, rows: tuple[int, int] | None = None, backend: str = "auto",
                       min_weight: float = 1e-8, progress: Callable[[float, str], None] | None = None) -> LiftResult:
    """:func:`lift_average` out of core: each view reads from a spatially
    indexed store only the Gaussians that can reach it
    (:func:`fpgs_flow.gaussians.visible.read_view`) and the latents of rows
    [start, stop) (all by default) are accumulated. A view that reads none of
    those rows is not rendered. Equals :func:`lift_average` on the same rows:
    the Gaussians left out of a view cannot reach its pixels."""
    a, b = rows if rows is not None else (0, store.n)
    num, den, used = _accumulate_store(store, views, a, b, backend, progress)
    d = num.shape[1] if num is not None else (int(views[0][1].shape[-1]) if len(views) else 0)
    return _average(num, den, d, min_weight, used)


@dataclass
class LiftSums:
    """One set of views' share of an ``average`` lift: for every store row
    some view reaches, the sum over those views of render weight x latent
    (``num``) and of render weight (``den``). Sums of disjoint view sets add
    up to the sums of their union, so views can be lifted in parallel parts
    (each rendered once) and any row range reduced from the parts after
    (:func:`lift_from_sums`)."""

    rows: np.ndarray  # (M,) int64 ascending store rows
    num: np.ndarray  # (M, D) float32
    den: np.ndarray  # (M,) float64
    n_rows: int  # rows of the store
    views_used: int

    FILES = ("rows.npy", "num.npy", "den.npy")

    def save(self, folder: str | Path) -> None:
        folder = Path(folder)
        folder.mkdir(parents=True, exist_ok=True)
        for name, arr in zip(self.FILES, (self.rows, self.num, self.den)):
            np.save(folder / name, arr)
        (folder / "sums.json").write_text(json.dumps({"n_rows": int(self.n_rows), "views_used": int(self.views_used),
                                                      "latent_dim": int(self.num.shape[1]), "touched": len(self.rows)}))

    @classmethod
    def open(cls, folder: str | Path) -> LiftSums:
        """The sums saved in ``folder``, memory-mapped (a row range reads only its part)."""
        folder = Path(folder)
        meta = json.loads((folder / "sums.json").read_text())
        rows, num, den = (np.load(folder / f, mmap_mode="r") for f in cls.FILES)
        return cls(rows, num, den, int(meta["n_rows"]), int(meta["views_used"]))

    def in_range(self, a: int, b: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(rows - a, num, den) of the touched rows in [a, b)."""
        i, j = np.searchsorted(self.rows, [a, b])
        return np.asarray(self.rows[i:j]) - a, np.asarray(self.num[i:j]), np.asarray(self.den[i:j])


def lift_sums_store(store, views: LatentViews, *, backend: str = "auto", latent_dim: int | None = None,
                    progress: Callable[[float, str], None] | None = None) -> LiftSums:
    """The :class:`LiftSums` of ``views`` over a spatially indexed store, each
    view rendered once from what it can see. Memory: dense sums over the
    store's rows (8 * (D + 1) bytes each) plus one view. ``latent_dim``: the
    width of sums that no view reaches (default: that of the first map)."""
    num, den, used = _accumulate_store(store, views, 0, store.n, backend, progress)
    d = num.shape[1] if num is not None else (latent_dim if latent_dim is not None else
                                              (int(views[0][1].shape[-1]) if len(views) else 0))
    touched = np.flatnonzero(den > 0)
    # float32 latent sums halve what is kept and written (6e-8 relative, far
    # inside the 1e-4 the merged lift is held to); the weights stay float64
    part = num[touched].astype(np.float32) if num is not None else np.zeros((0, d), np.float32)
    return LiftSums(touched.astype(np.int64), part, den[touched], store.n, used)


def lift_from_sums(parts: Sequence[LiftSums], rows: tuple[int, int], *, min_weight: float = 1e-8) -> LiftResult:
    """The ``average`` lift of store rows [a, b) from the sums of disjoint
    view sets (:func:`lift_sums_store`): equal to :func:`lift_average_store`
    over the union of the views."""
    if not parts:
        raise ValueError("lift_from_sums: no sums")
    sizes = {p.n_rows for p in parts}
    if len(sizes) != 1:
        raise ValueError(f"lift_from_sums: the sums are of stores of {sorted(sizes)} rows; they must be of one store")
    d = {p.num.shape[1] for p in parts if len(p.rows)} or {parts[0].num.shape[1]}
    if len(d) != 1:
        raise ValueError(f"lift_from_sums: latent widths {sorted(d)} differ")
    a, b = rows
    num = np.zeros((b - a, d.pop()), dtype=np.float64)
    den = np.zeros(b - a, dtype=np.float64)
    for p in parts:
        idx, pn, pd = p.in_range(a, b)
        num[idx] += pn
        den[idx] += pd
    return _average(num, den, num.shape[1], min_weight, sum(p.views_used for p in parts))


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


class SparseAdam:
    """Adam that updates only the rows with a non-zero gradient in this step,
    with per-row step counts for the bias correction (as gsplat's
    ``SelectiveAdam`` / 3DGS's sparse Adam for Gaussians outside the view).

    Plain Adam keeps moving a row for ~1/(1-beta1) = 10 steps after its last
    non-zero gradient (the first moment decays, the second barely does), so a
    Gaussian that one view in fifty sees moves ~10 x lr per visit in the
    direction of that visit, whatever the other views say."""

    def __init__(self, param: torch.Tensor, lr: float, betas: tuple[float, float] = (0.9, 0.999),
                 eps: float = 1e-8) -> None:
        self.param, self.betas, self.eps = param, betas, eps
        self.param_groups = [{"lr": lr}]  # as torch optimizers, for learning-rate schedules
        self.m = torch.zeros_like(param)
        self.v = torch.zeros_like(param)
        self.t = torch.zeros(param.shape[0], dtype=torch.float64, device=param.device)

    @torch.no_grad()
    def step(self) -> int:
        """One step; returns the number of rows updated."""
        grad = self.param.grad
        if grad is None:
            return 0
        rows = torch.nonzero((grad != 0).any(-1), as_tuple=False)[:, 0]
        if rows.numel() == 0:
            return 0
        b1, b2 = self.betas
        gr = grad[rows]
        self.t[rows] += 1
        t = self.t[rows, None]
        m = self.m[rows].mul_(b1).add_(gr, alpha=1 - b1)
        v = self.v[rows].mul_(b2).addcmul_(gr, gr, value=1 - b2)
        self.m[rows], self.v[rows] = m, v
        mhat = m / (1 - b1 ** t).to(m.dtype)
        vhat = v / (1 - b2 ** t).to(v.dtype)
        self.param[rows] -= self.param_groups[0]["lr"] * mhat / (vhat.sqrt() + self.eps)
        return int(rows.numel())

    def zero_grad(self) -> None:
        self.param.grad = None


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
