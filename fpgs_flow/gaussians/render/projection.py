"""EWA projection of 3D Gaussians to screen-space ellipses (pure torch,
differentiable, shared by every CPU rasterizer).

Rules follow INRIA 3DGS / gsplat "classic": camera-space Jacobian with the
view ray clamped to 1.3x the field of view, a 0.3 px^2 low-pass added to the
2D covariance, Gaussians closer than ``near`` culled. Unlike INRIA's 3-sigma
square, the footprint is the tight axis-aligned box where
``opacity * G >= 1/255`` (no pixel outside it can pass the alpha threshold).
"""

from __future__ import annotations

from dataclasses import dataclass

import torch

from ..camera import Camera

ALPHA_MIN = 1.0 / 255.0
ALPHA_MAX = 0.99
T_MIN = 1e-4
EPS2D = 0.3


def quat_to_rotmat(quats: torch.Tensor) -> torch.Tensor:
    """(N, 4) wxyz (any norm) -> (N, 3, 3) rotation matrices."""
    q = quats / quats.norm(dim=-1, keepdim=True).clamp_min(1e-12)
    w, x, y, z = q.unbind(-1)
    return torch.stack(
        [
            1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y),
            2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x),
            2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y),
        ],
        dim=-1,
    ).reshape(-1, 3, 3)


def covariance_3d(quats: torch.Tensor, log_scales: torch.Tensor) -> torch.Tensor:
    """Sigma = R S S^T R^T as (N, 3, 3)."""
    m = quat_to_rotmat(quats) * torch.exp(log_scales)[:, None, :]
    return m @ m.transpose(1, 2)


@dataclass
class Projected:
    """Screen-space Gaussians (all N rows; use ``visible`` to select)."""

    means2d: torch.Tensor  # (N, 2) pixels
    conics: torch.Tensor  # (N, 3) a, b, c of the inverse 2D covariance
    depths: torch.Tensor  # (N,) camera z
    opacities: torch.Tensor  # (N,)
    bbox: torch.Tensor  # (N, 4) int64 inclusive pixel box x0, y0, x1, y1
    visible: torch.Tensor  # (N,) bool
    radii: torch.Tensor  # (N,) float, max half extent of the box in pixels


def project(
    means: torch.Tensor,
    covars: torch.Tensor,
    opacities: torch.Tensor,
    camera: Camera,
    near: float = 0.01,
) -> Projected:
    """Project world-space Gaussians (means (N,3), covariances (N,3,3),
    activated opacities (N,)) into ``camera``."""
    dt, dev = means.dtype, means.device
    w2c = torch.as_tensor(camera.world_to_cam, dtype=dt, device=dev)
    r, t = w2c[:3, :3], w2c[:3, 3]
    p = means @ r.T + t
    z = p[:, 2]
    in_front = z > near
    zs = torch.where(in_front, z, torch.ones_like(z))  # keeps culled rows finite
    fx, fy, cx, cy, w, h = camera.fx, camera.fy, camera.cx, camera.cy, camera.width, camera.height
    tan_x, tan_y = 0.5 * w / fx, 0.5 * h / fy
    # Clamp the ray used for the Jacobian (as gsplat: relative to the principal point).
    lim_xp, lim_xn = (w - cx) / fx + 0.3 * tan_x, cx / fx + 0.3 * tan_x
    lim_yp, lim_yn = (h - cy) / fy + 0.3 * tan_y, cy / fy + 0.3 * tan_y
    tx = zs * torch.clamp(p[:, 0] / zs, -lim_xn, lim_xp)
    ty = zs * torch.clamp(p[:, 1] / zs, -lim_yn, lim_yp)
    zero = torch.zeros_like(zs)
    jac = torch.stack([fx / zs, zero, -fx * tx / (zs * zs), zero, fy / zs, -fy * ty / (zs * zs)], dim=-1).reshape(-1, 2, 3)
    t_mat = jac @ r  # (N, 2, 3): J W
    cov2d = t_mat @ covars @ t_mat.transpose(1, 2)
    a = cov2d[:, 0, 0] + EPS2D
    b = cov2d[:, 0, 1]
    c = cov2d[:, 1, 1] + EPS2D
    det = a * c - b * b
    ok_det = det > 1e-12
    det_s = torch.where(ok_det, det, torch.ones_like(det))
    conics = torch.stack([c / det_s, -b / det_s, a / det_s], dim=-1)
    means2d = torch.stack([fx * p[:, 0] / zs + cx, fy * p[:, 1] / zs + cy], dim=-1)

    with torch.no_grad():
        # Tight box of the ellipse {d : o * exp(-d^T conic d / 2) >= 1/255}.
        o = opacities.detach()
        level = 2.0 * torch.log(torch.clamp(o * 255.0, min=1e-30))
        ok_o = level > 0
        level = torch.clamp(level, min=0.0) * (1.0 + 1e-6) + 1e-9  # tiny margin: thresholds decide, not the box
        ex = torch.sqrt(level * a.detach().clamp_min(0))
        ey = torch.sqrt(level * c.detach().clamp_min(0))
        mx, my = means2d[:, 0].detach(), means2d[:, 1].detach()
        big = float(max(w, h) * 4 + 16)
        x0 = torch.ceil(torch.clamp(mx - ex - 0.5, -big, big))
        x1 = torch.floor(torch.clamp(mx + ex - 0.5, -big, big))
        y0 = torch.ceil(torch.clamp(my - ey - 0.5, -big, big))
        y1 = torch.floor(torch.clamp(my + ey - 0.5, -big, big))
        x0, y0 = x0.clamp(min=0), y0.clamp(min=0)
        x1, y1 = x1.clamp(max=w - 1), y1.clamp(max=h - 1)
        finite = torch.isfinite(means2d.detach()).all(-1) & torch.isfinite(conics.detach()).all(-1)
        visible = in_front & ok_det & ok_o & finite & (x0 <= x1) & (y0 <= y1)
        bbox = torch.stack([x0, y0, x1, y1], -1).to(torch.int64)
        radii = torch.where(visible, torch.maximum(ex, ey), torch.zeros_like(ex))
    return Projected(means2d, conics, z, opacities, bbox, visible, radii)


__all__ = ["ALPHA_MAX", "ALPHA_MIN", "EPS2D", "T_MIN", "Projected", "covariance_3d", "project", "quat_to_rotmat"]
