"""CUDA backend: gsplat's ``rasterization`` (imported lazily, only when the
Gaussians are on a CUDA device).

Colours (SH already evaluated, depth and extra features as channels) and
world-space covariances are computed by the shared torch code in
:func:`..render` and handed to gsplat, so the only thing that differs from
the CPU backends is the rasterizer itself (gsplat's footprint is 3.33 sigma
per axis instead of the tight opacity box; compare with a tolerance).

The mapping to gsplat's arguments is one function, :func:`gsplat_arguments`,
and the call that rasterizes them is injectable: :func:`gsplat_rasterization`
(CUDA) by default; tests/gaussians/test_gsplat_reference.py hands the same arguments to
gsplat's pure-torch reference ``gsplat.rendering._rasterization`` on CPU.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import torch

from fpgs_flow.errors import UserInputError

from ..camera import Camera
from .projection import EPS2D

#: ``rasterizer(**gsplat_arguments(...)) -> (colors [1,H,W,D], alphas [1,H,W,1], meta)``
Rasterizer = Callable[..., tuple[torch.Tensor, torch.Tensor, dict[str, Any]]]


def gsplat_arguments(means: torch.Tensor, covars: torch.Tensor, opacities: torch.Tensor, colors: torch.Tensor,
                     camera: Camera, background: torch.Tensor, near: float = 0.01) -> dict[str, Any]:
    """Keyword arguments of ``gsplat.rasterization`` for one camera.

    The inputs are what :func:`..render` prepares for every backend: world
    means and covariances (instance transforms applied, hidden instances at
    the origin with opacity 0), activated opacities (sigmoid), and ``colors``
    (N, D) = SH colours (+0.5, clamped at 0) | camera depth | extra features,
    ``background`` (D,) padded with zeros past RGB. gsplat shares our
    conventions: OpenCV camera axes (viewmat = world-to-camera), pixel
    centres at +0.5, the same 0.3 px^2 low-pass and near-plane cull."""
    n = means.shape[0]
    if colors.dim() != 2 or colors.shape[0] != n:
        raise ValueError(f"colors must be (N={n}, D), got {tuple(colors.shape)}")
    if tuple(background.shape) != (colors.shape[1],):
        raise ValueError(f"background must have {colors.shape[1]} channels, got {tuple(background.shape)}")
    dev, dt = means.device, means.dtype
    return dict(
        means=means, quats=None, scales=None, covars=covars, opacities=opacities, colors=colors,
        viewmats=torch.as_tensor(camera.world_to_cam, dtype=dt, device=dev)[None],
        Ks=torch.as_tensor(camera.K, dtype=dt, device=dev)[None],
        width=camera.width, height=camera.height, near_plane=near, eps2d=EPS2D,
        # Colours are post-activation channels of any width, not SH: gsplat
        # composites them as they are ("RGB" mode means "no depth appended").
        sh_degree=None, packed=False, backgrounds=background[None], render_mode="RGB", rasterize_mode="classic",
    )


def gsplat_rasterization(**kwargs: Any) -> tuple[torch.Tensor, torch.Tensor, dict[str, Any]]:
    """``gsplat.rasterization`` itself. Refuses CPU tensors: gsplat has no
    CPU kernels, and on a machine with nvcc but CPU-only torch its first
    kernel call would try (and fail) to compile CUDA code."""
    means = kwargs["means"]
    if not means.is_cuda:
        raise UserInputError(f"render backend 'gsplat' needs CUDA tensors (got {means.device}); use backend='cpu'")
    try:
        from gsplat import rasterization
    except ImportError as exc:  # pragma: no cover - depends on the machine
        raise ImportError("the CUDA render backend needs gsplat: pip install 'fpgs-flow[cuda]'") from exc
    return rasterization(**kwargs)


def rasterize_gsplat(means: torch.Tensor, covars: torch.Tensor, opacities: torch.Tensor, colors: torch.Tensor,
                     camera: Camera, background: torch.Tensor, near: float = 0.01,
                     rasterizer: Rasterizer | None = None,
                     ) -> tuple[torch.Tensor, torch.Tensor, dict[str, torch.Tensor]]:
    """Returns image (H, W, C), alpha (H, W) and meta (means2d, radii,
    visible) for one camera. ``colors`` must already hold every channel.
    ``rasterizer`` defaults to :func:`gsplat_rasterization` (looked up at
    call time, so a test can swap it for the torch reference)."""
    call = rasterizer if rasterizer is not None else gsplat_rasterization
    img, alpha, meta = call(**gsplat_arguments(means, covars, opacities, colors, camera, background, near))
    radii = meta["radii"][0]
    if radii.dim() == 2:  # gsplat >= 1.5 gives per-axis radii
        radii = radii.max(dim=-1).values
    info = {"means2d": meta["means2d"][0], "radii": radii.to(means.dtype), "visible": radii > 0}
    return img[0], alpha[0, ..., 0], info


__all__ = ["Rasterizer", "gsplat_arguments", "gsplat_rasterization", "rasterize_gsplat"]
