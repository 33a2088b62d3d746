"""CUDA backend: gsplat's ``rasterization`` (imported lazily, only when the
Gaussians are on a CUDA device).

Colours (SH already evaluated, depth and extra features as channels) and
world-space covariances are computed by the shared torch code and handed to
gsplat, so the only thing that differs from the CPU backends is the
rasterizer itself (gsplat's footprint is 3.33 sigma per axis instead of the
tight opacity box; compare with a tolerance).
"""

from __future__ import annotations

import torch

from ..camera import Camera


def rasterize_gsplat(means: torch.Tensor, covars: torch.Tensor, opacities: torch.Tensor, colors: torch.Tensor,
                     camera: Camera, background: torch.Tensor,
                     near: float = 0.01) -> tuple[torch.Tensor, torch.Tensor, dict[str, torch.Tensor]]:
    """Returns image (H, W, C), alpha (H, W) and meta (means2d, radii,
    visible) for one camera. ``colors`` must already hold every channel."""
    try:
        from gsplat import rasterization
    except ImportError as exc:  # pragma: no cover - depends on the machine
        raise ImportError("the CUDA render backend needs gsplat: pip install 'fpgs-flow[cuda]'") from exc
    dev, dt = means.device, means.dtype
    viewmat = torch.as_tensor(camera.world_to_cam, dtype=dt, device=dev)[None]
    K = torch.as_tensor(camera.K, dtype=dt, device=dev)[None]
    img, alpha, meta = rasterization(
        means=means, quats=None, scales=None, covars=covars, opacities=opacities, colors=colors,
        viewmats=viewmat, Ks=K, width=camera.width, height=camera.height, near_plane=near,
        sh_degree=None, packed=False, backgrounds=background[None], render_mode="RGB", rasterize_mode="classic",
    )
    radii = meta["radii"][0]
    if radii.dim() == 2:  # gsplat >= 1.5 gives per-axis radii
        radii = radii.max(dim=-1).values
    info = {"means2d": meta["means2d"][0], "radii": radii.to(dt), "visible": radii > 0}
    return img[0], alpha[0, ..., 0], info
