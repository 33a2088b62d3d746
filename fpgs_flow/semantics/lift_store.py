"""Lifting out of core: an ``average`` lift that reads, per view, only what
the view can see of a spatially indexed Gaussian store, whole or in parts
of the views whose sums add up (:class:`LiftSums`). See :mod:`.lifting` for
the method."""

from __future__ import annotations

import json
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from fpgs_flow.errors import UserInputError

from .lifting import LatentViews, LiftResult, _render_kwargs, average_from_sums

#: what a lifting render reads of a view's Gaussians (no SH rest, no latents:
#: the probe features replace the colours)
LIFT_FIELDS = ("means", "quats", "log_scales", "opacity_logits", "sh_dc", "instance_id")


def _accumulate_store(store, views: LatentViews, a: int, b: int, backend: str,
                      progress: Callable[[float, str], None] | None,
                      latent_dim: int | None = None) -> tuple[np.ndarray, np.ndarray, int]:
    """Sums over the views of render weight x latent (``num``, (b-a, D)) and
    of render weight (``den``) for store rows [a, b), each view reading only
    the Gaussians that can reach it; views reading none of those rows are not
    rendered. Returns (num, den, views used); when no view reaches a row, num
    is zeros of width ``latent_dim`` (default: the first map's)."""
    from fpgs_flow.gaussians.render import render
    from fpgs_flow.gaussians.visible import ShardCache, read_view

    cache = ShardCache(store)  # consecutive views see mostly the same shards
    num: np.ndarray | None = None
    den = np.zeros(b - a, dtype=np.float64)
    used = 0
    for vi in range(len(views)):
        cam, zmap = views[vi]
        vg = read_view(store, cam, fields=LIFT_FIELDS, cache=cache)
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
    if num is None:
        width = latent_dim if latent_dim is not None else (int(views[0][1].shape[-1]) if len(views) else 0)
        num = np.zeros((b - a, width), dtype=np.float64)
    return num, den, used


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
    return average_from_sums(num, den, min_weight, used)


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
    num, den, used = _accumulate_store(store, views, 0, store.n, backend, progress, latent_dim)
    touched = np.flatnonzero(den > 0)
    # float32 latent sums halve what is kept and written (6e-8 relative, far
    # inside the 1e-4 the merged lift is held to); the weights stay float64
    return LiftSums(touched.astype(np.int64), num[touched].astype(np.float32), den[touched], store.n, used)


def lift_from_sums(parts: Sequence[LiftSums], rows: tuple[int, int], *, min_weight: float = 1e-8) -> LiftResult:
    """The ``average`` lift of store rows [a, b) from the sums of disjoint
    view sets (:func:`lift_sums_store`): equal to :func:`lift_average_store`
    over the union of the views."""
    if not parts:
        raise ValueError("lift_from_sums: no sums")
    sizes = {p.n_rows for p in parts}
    if len(sizes) != 1:
        raise UserInputError(f"lift_from_sums: the sums are of stores of {sorted(sizes)} rows; they must be of one store")
    d = {p.num.shape[1] for p in parts if len(p.rows)} or {parts[0].num.shape[1]}
    if len(d) != 1:
        raise UserInputError(f"lift_from_sums: latent widths {sorted(d)} differ")
    a, b = rows
    num = np.zeros((b - a, d.pop()), dtype=np.float64)
    den = np.zeros(b - a, dtype=np.float64)
    for p in parts:
        idx, pn, pd = p.in_range(a, b)
        num[idx] += pn
        den[idx] += pd
    return average_from_sums(num, den, min_weight, sum(p.views_used for p in parts))
