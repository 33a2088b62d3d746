"""Fit a placed surfel scene to its town's training views.

Placed discs are resampled views: each surface cell shows what one training
view saw, blurred by the disc footprint, so a held-out view of the large
town stays near 22 dB whatever the count (docs/benchmarks.md, City scale).
A GPU-trained scene is fitted to all its training views at once; this does
the same on the CPU for a few epochs: photometric descent (the 3DGS loss,
L1 + D-SSIM) on every Gaussian parameter, without densification or pruning,
so the count stays the planner's.

Each step renders one training view from the Gaussians whose footprint
meets its frustum (:func:`visible_rows`) and updates only those rows
(:class:`~fpgs_flow.recon.sparse_adam.SparseAdam`: plain Adam would keep
moving every Gaussian a view does not see). Memory: the parameters and two
moments (~170 bytes a Gaussian), one view's subset and its render; images
are read one view at a time.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

Progress = Callable[[float, str], None]

#: Parameters fitted, in the order of :class:`SurfelFit`'s learning rates.
FITTED = ("sh", "opacity_logits", "means", "log_scales", "quats")


@dataclass(frozen=True)
class SurfelFit:
    """How long and how fast to fit (learning rates per step of Adam, as 3DGS's
    but for positions in metres: a disc moves by millimetres, not by a share of
    the town)."""

    epochs: int = 0  # passes over the training views (0: no fit)
    lr_sh: float = 0.0025
    lr_opacity: float = 0.05
    lr_means: float = 0.001  # m
    lr_scales: float = 0.005
    lr_quats: float = 0.001
    #: every rate times this: a fit of ~10 epochs, against 3DGS's ~100, may
    #: need larger steps for what few views see (choose it on held-out
    #: training views: benchmarks/bench_surfels.py --validate --lr-scale)
    lr_scale: float = 1.0
    lambda_dssim: float = 0.2
    seed: int = 0  # view order
    backend: str = "cpu"

    def lr(self, name: str) -> float:
        return self.lr_scale * {"sh": self.lr_sh, "opacity_logits": self.lr_opacity, "means": self.lr_means,
                                "log_scales": self.lr_scales, "quats": self.lr_quats}[name]


@dataclass
class FitView:
    """A training view: its camera and a reader of its RGB image (H, W, 3) float32 in [0, 1]."""

    camera: Any  # fpgs_flow.gaussians.camera.Camera
    image: Callable[[], np.ndarray]
    name: str = ""


def dataset_fit_views(root: str | Path) -> list[FitView]:
    """The training views of a synthetic city (``fpgs-flow synth city``)."""
    from fpgs_flow.gaussians.camera import Camera

    from .surfels import _read_rgb, dataset_cameras

    root = Path(root)
    out = []
    for c in dataset_cameras(root, "train"):
        cam = Camera(c["width"], c["height"], c["fx"], c["fy"], c["cx"], c["cy"], np.asarray(c["cam_to_world"]))
        out.append(FitView(cam, lambda name=c["name"]: _read_rgb(root / "images" / name), c["name"]))
    return out


def visible_rows(means, log_scales, camera, near: float = 0.01):
    """Rows that may reach the image of ``camera``: the only ones a render of
    it can draw. The rule of the store's reads (:func:`~fpgs_flow.gaussians.visible.read_view`):
    each Gaussian's box (:func:`~fpgs_flow.gaussians.spatial.gaussian_extent`)
    against the widened frustum (:func:`~fpgs_flow.gaussians.spatial.frustum_planes`),
    here on the tensors themselves (in float32 torch: 5x faster than that
    float64 numpy path at 3M rows, and a fit step culls every row)."""
    import torch

    from fpgs_flow.gaussians.spatial import SIGMAS, frustum_planes

    planes = torch.as_tensor(frustum_planes(camera, near), dtype=means.dtype, device=means.device)
    radius = SIGMAS * log_scales.max(-1, keepdim=True).values.exp()
    # the corner of a cube of half-size ``radius`` furthest along each plane's normal
    reach = means @ planes[:, :3].T + radius * planes[:, :3].abs().sum(-1) + planes[:, 3]
    return torch.nonzero((reach >= 0).all(-1), as_tuple=False)[:, 0]


def fit_surfels(g, views: Sequence[FitView], fit: SurfelFit, progress: Progress | None = None):
    """``g`` (GaussianTensors, not changed) fitted to ``views`` for
    ``fit.epochs`` epochs. Returns (fitted GaussianTensors, facts: iterations,
    seconds, mean training PSNR of each epoch's renders before their step)."""
    import torch

    from fpgs_flow.errors import UserInputError
    from fpgs_flow.gaussians.render import render
    from fpgs_flow.gaussians.tensors import GaussianTensors
    from fpgs_flow.recon.losses import photometric_loss, psnr
    from fpgs_flow.recon.sparse_adam import SparseAdam

    report = progress or (lambda f, m: None)
    if fit.epochs < 0:
        raise UserInputError(f"surfel fit epochs {fit.epochs}: give 0 or more")
    if not fit.lr_scale > 0:
        raise UserInputError(f"surfel fit lr_scale {fit.lr_scale}: give a positive factor")
    if not views and fit.epochs:
        raise UserInputError("no training views to fit the surfels to")
    params = {"means": g.means, "quats": g.quats, "log_scales": g.log_scales,
              "opacity_logits": g.opacity_logits[:, None], "sh": g.sh}
    params = {k: v.detach().clone().float().contiguous() for k, v in params.items()}
    opts = {k: SparseAdam(params[k], fit.lr(k)) for k in FITTED}
    gen = torch.Generator().manual_seed(fit.seed)
    t0, steps, per_epoch = time.perf_counter(), fit.epochs * len(views), []
    for epoch in range(fit.epochs):
        scores = []
        for j, i in enumerate(torch.randperm(len(views), generator=gen).tolist()):
            view = views[i]
            rows = visible_rows(params["means"], params["log_scales"], view.camera)
            sub = {k: params[k][rows].requires_grad_(True) for k in FITTED}
            part = GaussianTensors(means=sub["means"], quats=sub["quats"], log_scales=sub["log_scales"],
                                   opacity_logits=sub["opacity_logits"][:, 0], sh=sub["sh"])
            target = torch.from_numpy(view.image())
            out = render(part, view.camera, backend=fit.backend)
            photometric_loss(out.rgb, target, fit.lambda_dssim).backward()
            scores.append(psnr(out.rgb.detach(), target))
            for k in FITTED:
                grad = sub[k].grad
                hit = (grad.reshape(len(rows), -1) != 0).any(-1)
                opts[k].step_rows(rows[hit], grad[hit])
            done = epoch * len(views) + j + 1
            report(done / steps, f"fitting surfels: epoch {epoch + 1}/{fit.epochs}, view {j + 1}/{len(views)}, "
                                 f"{len(rows)} visible, {np.mean(scores):.2f} dB")
        per_epoch.append(round(float(np.mean(scores)), 3))
    with torch.no_grad():
        q = params["quats"]
        q /= q.norm(dim=-1, keepdim=True).clamp_min(1e-12)
    fitted = GaussianTensors(means=params["means"], quats=params["quats"], log_scales=params["log_scales"],
                             opacity_logits=params["opacity_logits"][:, 0], sh=params["sh"])
    return fitted, {"epochs": fit.epochs, "iterations": steps, "seconds": round(time.perf_counter() - t0, 2),
                    "train_psnr_per_epoch": per_epoch}
