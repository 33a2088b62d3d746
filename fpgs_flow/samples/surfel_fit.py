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
    #: the last ``anneal_epochs`` of the ``epochs`` take every rate times
    #: ``anneal_lr_scale`` instead, with Adam's moments restarted: a descent at
    #: a constant rate ends in its own step noise, and smaller last steps
    #: settle it (3DGS decays its rates over 30k steps; a fit of tens of
    #: epochs does it in one step, chosen on held-out training views as
    #: ``lr_scale`` is)
    anneal_epochs: int = 0
    anneal_lr_scale: float = 1.0
    lambda_dssim: float = 0.2
    seed: int = 0  # view order
    backend: str = "cpu"

    def phases(self) -> list[tuple[int, int, float]]:
        """(first epoch, epochs, rate factor) of each run of constant rates."""
        main = self.epochs - self.anneal_epochs
        return [(a, n, k) for a, n, k in ((0, main, self.lr_scale), (main, self.anneal_epochs, self.anneal_lr_scale))
                if n > 0]

    def lr(self, name: str, scale: float | None = None) -> float:
        """Parameter ``name``'s rate times ``scale`` (default: ``lr_scale``)."""
        base = {"sh": self.lr_sh, "opacity_logits": self.lr_opacity, "means": self.lr_means,
                "log_scales": self.lr_scales, "quats": self.lr_quats}[name]
        return (self.lr_scale if scale is None else scale) * base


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


def check_fit(fit: SurfelFit, start_epoch: int = 0) -> None:
    """A one-line error for a fit that cannot run (or resume at ``start_epoch``)."""
    from fpgs_flow.errors import UserInputError

    if fit.epochs < 0:
        raise UserInputError(f"surfel fit epochs {fit.epochs}: give 0 or more")
    for name in ("lr_scale", "anneal_lr_scale"):
        if not getattr(fit, name) > 0:
            raise UserInputError(f"surfel fit {name} {getattr(fit, name)}: give a positive factor")
    if not 0 <= fit.anneal_epochs <= fit.epochs:
        raise UserInputError(f"surfel fit anneal epochs {fit.anneal_epochs}: give 0 to the fit's {fit.epochs} epochs")
    starts = [a for a, _, _ in fit.phases()] or [0]
    if start_epoch not in starts:
        raise UserInputError(f"a surfel fit resumes at epoch {start_epoch}: only at {' or '.join(map(str, starts))} "
                             "(where Adam's moments restart; they are not kept in the .ply)")


def fit_surfels(g, views: Sequence[FitView], fit: SurfelFit, progress: Progress | None = None,
                start_epoch: int = 0):
    """``g`` (GaussianTensors, not changed) fitted to ``views`` for
    ``fit.epochs`` epochs, or, with ``start_epoch``, for those after it:
    ``g`` is then this fit's result of its first ``start_epoch`` epochs (the
    start of a phase, :func:`check_fit`), and the steps taken are those of
    the whole fit (the view order of the epochs before is drawn and skipped).
    Returns (fitted GaussianTensors, facts: iterations, seconds, mean
    training PSNR of each epoch's renders before their step)."""
    import torch

    from fpgs_flow.errors import UserInputError
    from fpgs_flow.gaussians.tensors import GaussianTensors
    from fpgs_flow.recon.sparse_adam import SparseAdam

    report = progress or (lambda f, m: None)
    check_fit(fit, start_epoch)
    if not views and fit.epochs > start_epoch:
        raise UserInputError("no training views to fit the surfels to")
    params = {"means": g.means, "quats": g.quats, "log_scales": g.log_scales,
              "opacity_logits": g.opacity_logits[:, None], "sh": g.sh}
    params = {k: v.detach().clone().float().contiguous() for k, v in params.items()}
    gen = torch.Generator().manual_seed(fit.seed)
    for _ in range(start_epoch):
        torch.randperm(len(views), generator=gen)
    t0, steps, per_epoch = time.perf_counter(), (fit.epochs - start_epoch) * len(views), []
    for first, count, scale in fit.phases():
        if first < start_epoch:
            continue
        opts = {k: SparseAdam(params[k], fit.lr(k, scale)) for k in FITTED}
        for epoch in range(first, first + count):
            scores = []
            for j, i in enumerate(torch.randperm(len(views), generator=gen).tolist()):
                score, visible = _step(params, opts, views[i], fit)
                scores.append(score)
                done = (epoch - start_epoch) * len(views) + j + 1
                report(done / steps, f"fitting surfels: epoch {epoch + 1}/{fit.epochs}, view {j + 1}/{len(views)}, "
                                     f"{visible} visible, {np.mean(scores):.2f} dB")
            per_epoch.append(round(float(np.mean(scores)), 3))
        with torch.no_grad():  # unit quaternions at each phase's end, as in the .ply a fit resumes from
            q = params["quats"]
            q /= q.norm(dim=-1, keepdim=True).clamp_min(1e-12)
    fitted = GaussianTensors(means=params["means"], quats=params["quats"], log_scales=params["log_scales"],
                             opacity_logits=params["opacity_logits"][:, 0], sh=params["sh"])
    return fitted, {"epochs": fit.epochs, "anneal_epochs": fit.anneal_epochs, "start_epoch": start_epoch,
                    "iterations": steps, "seconds": round(time.perf_counter() - t0, 2),
                    "train_psnr_per_epoch": per_epoch}


def _step(params: dict, opts: dict, view: FitView, fit: SurfelFit) -> tuple[float, int]:
    """One descent step on ``view``: render the rows that may reach it, and
    update those the loss reaches. Returns the render's PSNR before the step
    and the rows rendered."""
    import torch

    from fpgs_flow.gaussians.render import render
    from fpgs_flow.gaussians.tensors import GaussianTensors
    from fpgs_flow.recon.losses import photometric_loss, psnr

    rows = visible_rows(params["means"], params["log_scales"], view.camera)
    sub = {k: params[k][rows].requires_grad_(True) for k in FITTED}
    part = GaussianTensors(means=sub["means"], quats=sub["quats"], log_scales=sub["log_scales"],
                           opacity_logits=sub["opacity_logits"][:, 0], sh=sub["sh"])
    target = torch.from_numpy(view.image())
    out = render(part, view.camera, backend=fit.backend)
    photometric_loss(out.rgb, target, fit.lambda_dssim).backward()
    for k in FITTED:
        grad = sub[k].grad
        hit = (grad.reshape(len(rows), -1) != 0).any(-1)
        opts[k].step_rows(rows[hit], grad[hit])
    return psnr(out.rgb.detach(), target), len(rows)
