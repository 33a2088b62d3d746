"""One differentiable render function for every caller.

``render(gaussians, camera)`` returns RGB, expected depth, alpha and optional
extra feature channels. The pipeline is the same on every backend: rigid
per-instance transforms (4D) -> world covariances -> SH colours -> raster.
Backends (``backend=``) are registered in :mod:`.backends`:

- ``"auto"``: the best available backend for the tensors' device:
  ``"gsplat"`` on CUDA, else as ``"cpu"``.
- ``"cpu"``: ``"numba"``, fused numba tile kernels (:mod:`.tiles_numba`),
  falling back to ``"torch"`` when numba is not installed. When no gradient
  is needed it runs the inference-only renderer (:mod:`.infer`) instead.
- ``"torch"``: plain-torch sparse pixel/Gaussian pairs (:mod:`.pairs`).
- ``"dense"``: brute-force reference (:mod:`.dense`), tiny scenes only.
- ``"gsplat"``: gsplat's CUDA ``rasterization``, imported lazily.
- a plugin's (``@render_backend``; docs/gaussians.md, "Adding a render backend").
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import torch

from ..camera import Camera
from ..far import check_far, far_hidden
from ..tensors import GaussianTensors
from . import infer
from .backends import (
    RenderBackend,
    Splats,
    backend_names,
    check_backend_name,
    rasterize,
    render_backend,
    resolve_backend,
)
from .projection import covariance_3d
from .sh import eval_sh


@dataclass
class RenderResult:
    rgb: torch.Tensor  # (H, W, 3)
    depth: torch.Tensor  # (H, W) expected depth (sum w z / alpha), 0 where empty
    alpha: torch.Tensor  # (H, W)
    features: torch.Tensor | None = None  # (H, W, C)
    #: means2d (N, 2) screen positions (retain_grad() works on it), radii
    #: (N,) footprint in pixels, visible (N,) bool; used by densification.
    meta: dict[str, Any] = field(default_factory=dict)


def apply_instance_transforms(gaussians: GaussianTensors, transforms: Mapping[int, Any] | None,
                              ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor | None]:
    """World means (N,3), covariances (N,3,3) and, for moved Gaussians, the
    matrices A^-1 (N,3,3) that map world view directions back into the
    object frame (for SH). ``transforms`` maps instance id -> 4x4
    object-to-world at this time (scale may be baked into the 3x3 part, as
    KITTI-360 boxes do; a torch tensor keeps its autograd graph); rows of
    instances missing from it are hidden, all of them when it is empty (a
    frame no box is annotated at); None leaves every row where it is."""
    means = gaussians.means
    covars = covariance_3d(gaussians.quats, gaussians.log_scales)
    if transforms is None or gaussians.instance_ids is None:
        return means, covars, None
    dt, dev = means.dtype, means.device
    ids = gaussians.instance_ids
    eye = torch.eye(4, dtype=dt, device=dev)
    n = means.shape[0]
    mats = eye.expand(n, 4, 4).clone()
    hidden = (ids >= 0).clone()
    for inst, m in transforms.items():
        sel = ids == int(inst)
        if bool(sel.any()):
            if isinstance(m, torch.Tensor):  # may carry gradients (learnable box corrections)
                mats[sel] = m.reshape(4, 4).to(dtype=dt, device=dev)
            else:
                mats[sel] = torch.as_tensor(np.asarray(m, dtype=np.float64).reshape(4, 4), dtype=dt, device=dev)
            hidden &= ~sel
    a, t = mats[:, :3, :3], mats[:, :3, 3]
    means = (a @ means[:, :, None])[:, :, 0] + t
    covars = a @ covars @ a.transpose(1, 2)
    # Instances without a pose at this time are pushed behind every camera.
    means = torch.where(hidden[:, None], torch.full_like(means, float("nan")), means)
    return means, covars, torch.linalg.inv(a)


def render(
    gaussians: GaussianTensors,
    camera: Camera,
    *,
    sh_degree: int | None = None,
    features: torch.Tensor | None = None,
    background: torch.Tensor | tuple[float, float, float] | None = None,
    backend: str = "auto",
    instance_transforms: Mapping[int, Any] | None = None,
    colors: torch.Tensor | None = None,
    near: float = 0.01,
    inference: bool | None = None,
    far: float | None = None,
) -> RenderResult:
    """Render one view; differentiable w.r.t. every Gaussian tensor and
    ``features`` (N, C). ``colors`` (N, 3) replaces the SH colours (e.g.
    decoded style colours). ``sh_degree`` caps the SH degree used.
    On the numba backend, when no gradient is needed (``torch.no_grad()`` or
    no input requiring grad) and ``inference`` is not False, the
    inference-only renderer draws the same image; its ``meta`` then holds
    only ``drawn`` (the Gaussians composited), no densification statistics.
    ``far`` (metres of camera depth, None: no limit) hides the Gaussians
    wholly beyond it, instances where ``instance_transforms`` place them
    (:func:`~fpgs_flow.gaussians.far.far_hidden`: zero opacity, on every
    backend alike)."""
    g = gaussians
    far = check_far(far, near)
    if far is not None:
        g = far_hidden(g, camera, far, instance_transforms)
    n = g.n
    dt, dev = g.means.dtype, g.means.device
    if features is not None and (features.dim() != 2 or features.shape[0] != n):
        raise ValueError(f"features must be (N={n}, C), got {tuple(features.shape)}")
    if colors is not None and tuple(colors.shape) != (n, 3):
        raise ValueError(f"colors must be (N={n}, 3), got {tuple(colors.shape)}")
    be = resolve_backend(backend, dev)
    deg = g.sh_degree if sh_degree is None else max(0, min(int(sh_degree), g.sh_degree))
    if background is None:
        bg = torch.zeros(3, dtype=dt, device=dev)
    else:
        bg = torch.as_tensor(background, dtype=dt, device=dev).reshape(3)
    n_feat = 0 if features is None else int(features.shape[1])
    bg_all = torch.cat([bg, torch.zeros(1 + n_feat, dtype=dt, device=dev)])
    moved = list((instance_transforms or {}).values())
    if be == "numba" and inference is not False and infer.supports(g) and not infer.needs_grad(g, features, colors, bg, *moved):
        image, alpha, drawn = infer.rasterize_inference(g, camera, deg, features, colors, bg_all, instance_transforms, near)
        return _result(image, alpha, features is not None, {"drawn": drawn})
    if be == "numba" and (instance_transforms is None or g.instance_ids is None) and infer.supports(g):
        # covariances, projection and SH colours in numba too
        from .prep_numba import rasterize_training

        image, alpha, meta = rasterize_training(g, camera, deg, features, colors, bg_all, near)
        return _result(image, alpha, features is not None, meta)

    means, covars, inv_a = apply_instance_transforms(g, instance_transforms)
    hidden = torch.isnan(means).any(-1)
    opacities = torch.where(hidden, torch.zeros_like(g.opacity_logits), torch.sigmoid(g.opacity_logits))
    means = torch.nan_to_num(means, nan=0.0)
    if colors is None:
        cam_pos = torch.as_tensor(camera.center, dtype=dt, device=dev)
        dirs = means - cam_pos
        if inv_a is not None:
            dirs = (inv_a @ dirs[:, :, None])[:, :, 0]
        dirs = dirs / dirs.norm(dim=-1, keepdim=True).clamp_min(1e-12)
        dirs = torch.nan_to_num(dirs)
        colors = torch.clamp_min(eval_sh(g.sh, dirs, deg) + 0.5, 0.0)
    w2c = torch.as_tensor(camera.world_to_cam, dtype=dt, device=dev)
    depth_cam = (means @ w2c[:3, :3].T + w2c[:3, 3])[:, 2:3]
    channels = [colors, depth_cam] + ([features.to(dt)] if features is not None else [])
    values = torch.cat(channels, dim=1)
    image, alpha, meta = rasterize(be, Splats(means, covars, opacities, values, bg_all, camera, near))
    return _result(image, alpha, features is not None, meta)


def _result(image: torch.Tensor, alpha: torch.Tensor, with_features: bool, meta: dict[str, Any]) -> RenderResult:
    """The channels of a rasterized stack (RGB | depth x alpha | features) as a RenderResult."""
    acc_depth = image[..., 3]
    depth = torch.where(alpha > 1e-6, acc_depth / alpha.clamp_min(1e-6), torch.zeros_like(acc_depth))
    feats = image[..., 4:] if with_features else None
    return RenderResult(rgb=image[..., :3], depth=depth, alpha=alpha, features=feats, meta=meta)


__all__ = ["RenderBackend", "RenderResult", "Splats", "apply_instance_transforms", "backend_names", "check_backend_name",
           "render", "render_backend", "resolve_backend"]
