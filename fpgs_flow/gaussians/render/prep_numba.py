"""The training render's per-Gaussian preprocessing in numba, forward and backward.

What :func:`.render` does in torch before the tile rasterizer (world
covariance from quaternion and log-scales, EWA projection with the rules of
:func:`.projection.project`, camera depth, SH colour along the view ray) is
one parallel loop over the Gaussians here, and its backward another, with the
chain rule written out (torch built hundreds of small tensors and batched 3x3
products per step: at 100k Gaussians more time than the blending). Arithmetic
is float64 whatever the inputs' dtype. Used by the numba backend for scenes
without instance transforms; tests/gaussians/test_render_backends.py checks
its gradients against autograd of the plain-torch reference.
"""

from __future__ import annotations

import math

import numpy as np
import torch
from numba import njit, prange

from ..camera import Camera
from ..tensors import GaussianTensors
from .infer_kernels import _rot_scale
from .projection import EPS2D
from .sh import SH_C0, SH_C1, SH_C2, SH_C3
from .tiles_numba import _LAUNCH_LOCK

_CHUNK = 256  # Gaussians per parallel task (its scratch arrays are allocated once)


@njit(cache=True, inline="always")
def _jacobian(px, py, pz, cam):
    """zs (the depth, 1 behind the near plane), the clamped ray tx, ty, whether
    each is inside its clamp, and J's entries j00, j02, j11, j12."""
    fx, fy, near = cam[0], cam[1], cam[6]
    zs = pz if pz > near else 1.0
    ux, uy = px / zs, py / zs
    in_x, in_y = -cam[8] <= ux <= cam[7], -cam[10] <= uy <= cam[9]
    tx = zs * min(max(ux, -cam[8]), cam[7])
    ty = zs * min(max(uy, -cam[10]), cam[9])
    return zs, tx, ty, in_x, in_y, fx / zs, -fx * tx / (zs * zs), fy / zs, -fy * ty / (zs * zs)


@njit(cache=True, inline="always")
def _basis(x, y, z, b):
    """The 16 SH basis values along the unit direction x, y, z into ``b``."""
    xx, yy, zz, xy, yz, xz = x * x, y * y, z * z, x * y, y * z, x * z
    b[0], b[1], b[2], b[3] = SH_C0, -SH_C1 * y, SH_C1 * z, -SH_C1 * x
    b[4], b[5], b[6] = SH_C2[0] * xy, SH_C2[1] * yz, SH_C2[2] * (2 * zz - xx - yy)
    b[7], b[8] = SH_C2[3] * xz, SH_C2[4] * (xx - yy)
    b[9], b[10], b[11] = SH_C3[0] * y * (3 * xx - yy), SH_C3[1] * xy * z, SH_C3[2] * y * (4 * zz - xx - yy)
    b[12], b[13] = SH_C3[3] * z * (2 * zz - 3 * xx - 3 * yy), SH_C3[4] * x * (4 * zz - xx - yy)
    b[14], b[15] = SH_C3[5] * z * (xx - yy), SH_C3[6] * x * (xx - 3 * yy)


@njit(cache=True, inline="always")
def _basis_grad(x, y, z, w):
    """sum_k w[k] * d basis_k / d(x, y, z) (w: 16 weights, zero past the degree)."""
    xx, yy, zz, xy, yz, xz = x * x, y * y, z * z, x * y, y * z, x * z
    gx = -SH_C1 * w[3] + SH_C2[0] * y * w[4] - 2 * SH_C2[2] * x * w[6] + SH_C2[3] * z * w[7] + 2 * SH_C2[4] * x * w[8]
    gy = -SH_C1 * w[1] + SH_C2[0] * x * w[4] + SH_C2[1] * z * w[5] - 2 * SH_C2[2] * y * w[6] - 2 * SH_C2[4] * y * w[8]
    gz = SH_C1 * w[2] + SH_C2[1] * y * w[5] + 4 * SH_C2[2] * z * w[6] + SH_C2[3] * x * w[7]
    gx += (6 * SH_C3[0] * xy * w[9] + SH_C3[1] * yz * w[10] - 2 * SH_C3[2] * xy * w[11] - 6 * SH_C3[3] * xz * w[12]
           + SH_C3[4] * (4 * zz - 3 * xx - yy) * w[13] + 2 * SH_C3[5] * xz * w[14] + 3 * SH_C3[6] * (xx - yy) * w[15])
    gy += (3 * SH_C3[0] * (xx - yy) * w[9] + SH_C3[1] * xz * w[10] + SH_C3[2] * (4 * zz - xx - 3 * yy) * w[11]
           - 6 * SH_C3[3] * yz * w[12] - 2 * SH_C3[4] * xy * w[13] - 2 * SH_C3[5] * yz * w[14] - 6 * SH_C3[6] * xy * w[15])
    gz += (SH_C3[1] * xy * w[10] + 8 * SH_C3[2] * yz * w[11] + SH_C3[3] * (6 * zz - 3 * xx - 3 * yy) * w[12]
           + 8 * SH_C3[4] * xz * w[13] + SH_C3[5] * (xx - yy) * w[14])
    return gx, gy, gz


@njit(cache=True, inline="always")
def _view_dir(means, i, center):
    dx, dy, dz = means[i, 0] - center[0], means[i, 1] - center[1], means[i, 2] - center[2]
    nrm = max(math.sqrt(dx * dx + dy * dy + dz * dz), 1e-12)
    return dx / nrm, dy / nrm, dz / nrm, nrm


@njit(parallel=True, cache=True, error_model="numpy")
def _prep_forward(means, quats, log_scales, opac, sh, n_basis, w2c, cam, center,
                  means2d, conics, depth, colors, bbox, visible, radii):
    """``cam``: fx, fy, cx, cy, width, height, near, lim_xp, lim_xn, lim_yp, lim_yn.
    n_basis: SH coefficients used ((degree + 1)^2), 0 to skip the colours."""
    fx, fy, cx, cy, w, h = cam[0], cam[1], cam[2], cam[3], cam[4], cam[5]
    big = max(w, h) * 4.0 + 16.0
    n = means.shape[0]
    for ci in prange((n + _CHUNK - 1) // _CHUNK):
        basis = np.empty(16, np.float64)
        for i in range(ci * _CHUNK, min(n, (ci + 1) * _CHUNK)):
            x, y, z = np.float64(means[i, 0]), np.float64(means[i, 1]), np.float64(means[i, 2])
            px = w2c[0, 0] * x + w2c[0, 1] * y + w2c[0, 2] * z + w2c[0, 3]
            py = w2c[1, 0] * x + w2c[1, 1] * y + w2c[1, 2] * z + w2c[1, 3]
            pz = w2c[2, 0] * x + w2c[2, 1] * y + w2c[2, 2] * z + w2c[2, 3]
            zs, _, _, _, _, j00, j02, j11, j12 = _jacobian(px, py, pz, cam)
            m = _rot_scale(quats, log_scales, i)
            a = b = c = 0.0
            for k in range(3):  # U = T M (T = J W), cov2d = U U^T
                r0, r1, r2 = m[k], m[3 + k], m[6 + k]
                u = j00 * (w2c[0, 0] * r0 + w2c[0, 1] * r1 + w2c[0, 2] * r2) + j02 * (w2c[2, 0] * r0 + w2c[2, 1] * r1 + w2c[2, 2] * r2)
                v = j11 * (w2c[1, 0] * r0 + w2c[1, 1] * r1 + w2c[1, 2] * r2) + j12 * (w2c[2, 0] * r0 + w2c[2, 1] * r1 + w2c[2, 2] * r2)
                a += u * u
                b += u * v
                c += v * v
            a += EPS2D
            c += EPS2D
            det = a * c - b * b
            ok = pz > cam[6] and det > 1e-12
            det = det if det > 1e-12 else 1.0
            mx, my = fx * px / zs + cx, fy * py / zs + cy
            means2d[i, 0], means2d[i, 1] = mx, my
            conics[i, 0], conics[i, 1], conics[i, 2] = c / det, -b / det, a / det
            depth[i] = pz
            # tight box of {o * G >= 1/255}, as projection.project
            level = 2.0 * math.log(max(opac[i] * 255.0, 1e-30))
            ok = ok and level > 0.0
            level = max(level, 0.0) * (1.0 + 1e-6) + 1e-9
            ex, ey = math.sqrt(level * max(a, 0.0)), math.sqrt(level * max(c, 0.0))
            x0 = max(math.ceil(min(max(mx - ex - 0.5, -big), big)), 0.0)
            x1 = min(math.floor(min(max(mx + ex - 0.5, -big), big)), w - 1.0)
            y0 = max(math.ceil(min(max(my - ey - 0.5, -big), big)), 0.0)
            y1 = min(math.floor(min(max(my + ey - 0.5, -big), big)), h - 1.0)
            ok = ok and math.isfinite(mx) and math.isfinite(my) and math.isfinite(a + b + c) and x0 <= x1 and y0 <= y1
            visible[i] = ok
            radii[i] = max(ex, ey) if ok else 0.0
            if ok:
                bbox[i, 0], bbox[i, 1], bbox[i, 2], bbox[i, 3] = int(x0), int(y0), int(x1), int(y1)
            else:
                bbox[i, 0], bbox[i, 1], bbox[i, 2], bbox[i, 3] = 0, 0, -1, -1
            if n_basis > 0:
                dx, dy, dz, _ = _view_dir(means, i, center)
                _basis(dx, dy, dz, basis)
                for ch in range(3):
                    val = 0.0
                    for k in range(n_basis):
                        val += basis[k] * sh[i, k, ch]
                    colors[i, ch] = max(val + 0.5, 0.0)


@njit(parallel=True, cache=True, error_model="numpy")
def _prep_backward(means, quats, log_scales, sh, n_basis, w2c, cam, center, colors,
                   g_m2d, g_conic, g_depth, g_color, d_means, d_quats, d_scales, d_sh):
    fx, fy = cam[0], cam[1]
    n = means.shape[0]
    for ci in prange((n + _CHUNK - 1) // _CHUNK):
        basis, wts, dm, g9 = np.empty(16), np.empty(16), np.empty(9), np.empty(9)
        t, u, du = np.empty((2, 3)), np.empty((2, 3)), np.empty((2, 3))
        for i in range(ci * _CHUNK, min(n, (ci + 1) * _CHUNK)):
            gm0, gm1 = np.float64(g_m2d[i, 0]), np.float64(g_m2d[i, 1])
            gA, gB, gC = np.float64(g_conic[i, 0]), np.float64(g_conic[i, 1]), np.float64(g_conic[i, 2])
            gz = np.float64(g_depth[i])
            dmx = dmy = dmz = 0.0
            if n_basis > 0:
                dx, dy, dz, nrm = _view_dir(means, i, center)
                _basis(dx, dy, dz, basis)
                wts[:] = 0.0
                for ch in range(3):
                    dv = np.float64(g_color[i, ch]) if colors[i, ch] > 0.0 else 0.0  # clamp_min(0) passes x >= 0
                    for k in range(n_basis):
                        d_sh[i, k, ch] = basis[k] * dv
                        wts[k] += dv * sh[i, k, ch]
                    for k in range(n_basis, d_sh.shape[1]):  # coefficients past the degree
                        d_sh[i, k, ch] = 0.0
                ddx, ddy, ddz = _basis_grad(dx, dy, dz, wts)
                dot = ddx * dx + ddy * dy + ddz * dz
                dmx, dmy, dmz = (ddx - dx * dot) / nrm, (ddy - dy * dot) / nrm, (ddz - dz * dot) / nrm
            if gm0 == 0.0 and gm1 == 0.0 and gA == 0.0 and gB == 0.0 and gC == 0.0 and gz == 0.0:
                d_means[i, 0], d_means[i, 1], d_means[i, 2] = dmx, dmy, dmz  # not drawn: colour only
                continue
            x, y, z = np.float64(means[i, 0]), np.float64(means[i, 1]), np.float64(means[i, 2])
            px = w2c[0, 0] * x + w2c[0, 1] * y + w2c[0, 2] * z + w2c[0, 3]
            py = w2c[1, 0] * x + w2c[1, 1] * y + w2c[1, 2] * z + w2c[1, 3]
            pz = w2c[2, 0] * x + w2c[2, 1] * y + w2c[2, 2] * z + w2c[2, 3]
            zs, tx, ty, in_x, in_y, j00, j02, j11, j12 = _jacobian(px, py, pz, cam)
            m = _rot_scale(quats, log_scales, i)
            for k in range(3):
                t[0, k] = j00 * w2c[0, k] + j02 * w2c[2, k]
                t[1, k] = j11 * w2c[1, k] + j12 * w2c[2, k]
            # U = T M
            for r in range(2):
                for k in range(3):
                    u[r, k] = t[r, 0] * m[k] + t[r, 1] * m[3 + k] + t[r, 2] * m[6 + k]
            a = u[0, 0] * u[0, 0] + u[0, 1] * u[0, 1] + u[0, 2] * u[0, 2] + EPS2D
            b = u[0, 0] * u[1, 0] + u[0, 1] * u[1, 1] + u[0, 2] * u[1, 2]
            c = u[1, 0] * u[1, 0] + u[1, 1] * u[1, 1] + u[1, 2] * u[1, 2] + EPS2D
            det = a * c - b * b
            ga = gb = gc = 0.0
            if det > 1e-12:  # conic = (c, -b, a) / det
                i2 = 1.0 / (det * det)
                ga = -gA * c * c * i2 + gB * b * c * i2 + gC * (1.0 / det - a * c * i2)
                gb = 2.0 * gA * b * c * i2 - gB * (1.0 / det + 2.0 * b * b * i2) + 2.0 * gC * a * b * i2
                gc = gA * (1.0 / det - a * c * i2) + gB * a * b * i2 - gC * a * a * i2
            else:  # det replaced by 1
                ga, gb, gc = gC, -gB, gA
            # torch reads cov2d[0, 1] only: dL/dcov2d = [[ga, gb], [0, gc]], symmetrised Vs = V + V^T
            v00, v01, v11 = 2.0 * ga, gb, 2.0 * gc
            for k in range(3):
                du[0, k] = v00 * u[0, k] + v01 * u[1, k]
                du[1, k] = v01 * u[0, k] + v11 * u[1, k]
            # dT = dU M^T, dM = T^T dU
            dj00 = dj02 = dj11 = dj12 = 0.0
            for k in range(3):
                dt0 = du[0, 0] * m[3 * k] + du[0, 1] * m[3 * k + 1] + du[0, 2] * m[3 * k + 2]
                dt1 = du[1, 0] * m[3 * k] + du[1, 1] * m[3 * k + 1] + du[1, 2] * m[3 * k + 2]
                dj00 += dt0 * w2c[0, k]
                dj02 += dt0 * w2c[2, k]
                dj11 += dt1 * w2c[1, k]
                dj12 += dt1 * w2c[2, k]
            for r in range(3):
                for k in range(3):
                    dm[3 * r + k] = t[0, r] * du[0, k] + t[1, r] * du[1, k]
            zs2 = zs * zs
            dzs = -fx / zs2 * dj00 + 2.0 * fx * tx / (zs2 * zs) * dj02 - fy / zs2 * dj11 + 2.0 * fy * ty / (zs2 * zs) * dj12
            dtx, dty = -fx / zs2 * dj02, -fy / zs2 * dj12
            dpx, dpy = fx / zs * gm0, fy / zs * gm1
            dzs += -fx * px / zs2 * gm0 - fy * py / zs2 * gm1
            if in_x:  # tx = zs * (px / zs)
                dzs += dtx * (px / zs) - dtx * zs * px / zs2
                dpx += dtx
            else:
                dzs += dtx * tx / zs
            if in_y:
                dzs += dty * (py / zs) - dty * zs * py / zs2
                dpy += dty
            else:
                dzs += dty * ty / zs
            dpz = gz + (dzs if pz > cam[6] else 0.0)
            d_means[i, 0] = dmx + w2c[0, 0] * dpx + w2c[1, 0] * dpy + w2c[2, 0] * dpz
            d_means[i, 1] = dmy + w2c[0, 1] * dpx + w2c[1, 1] * dpy + w2c[2, 1] * dpz
            d_means[i, 2] = dmz + w2c[0, 2] * dpx + w2c[1, 2] * dpy + w2c[2, 2] * dpz
            _rot_scale_backward(quats, log_scales, i, m, dm, g9, d_quats, d_scales)


@njit(cache=True, inline="always")
def _rot_scale_backward(quats, log_scales, i, m, dm, g, d_quats, d_scales):
    """From dL/dM (M = R S, row-major) to the quaternion and log-scales (g: scratch of 9)."""
    qw, qx, qy, qz = np.float64(quats[i, 0]), np.float64(quats[i, 1]), np.float64(quats[i, 2]), np.float64(quats[i, 3])
    qn = max(math.sqrt(qw * qw + qx * qx + qy * qy + qz * qz), 1e-12)
    w, x, y, z = qw / qn, qx / qn, qy / qn, qz / qn
    for k in range(3):
        s = math.exp(np.float64(log_scales[i, k]))
        r0, r1, r2 = m[k] / s, m[3 + k] / s, m[6 + k] / s
        g[k], g[3 + k], g[6 + k] = dm[k] * s, dm[3 + k] * s, dm[6 + k] * s
        d_scales[i, k] = (dm[k] * r0 + dm[3 + k] * r1 + dm[6 + k] * r2) * s
    dw = 2 * (-z * g[1] + y * g[2] + z * g[3] - x * g[5] - y * g[6] + x * g[7])
    dx = 2 * (y * g[1] + z * g[2] + y * g[3] - 2 * x * g[4] - w * g[5] + z * g[6] + w * g[7] - 2 * x * g[8])
    dy = 2 * (-2 * y * g[0] + x * g[1] + w * g[2] + x * g[3] + z * g[5] - w * g[6] + z * g[7] - 2 * y * g[8])
    dz = 2 * (-2 * z * g[0] - w * g[1] + x * g[2] + w * g[3] - 2 * z * g[4] + y * g[5] + x * g[6] + y * g[7])
    dot = dw * w + dx * x + dy * y + dz * z
    d_quats[i, 0], d_quats[i, 1] = (dw - w * dot) / qn, (dx - x * dot) / qn
    d_quats[i, 2], d_quats[i, 3] = (dy - y * dot) / qn, (dz - z * dot) / qn


def _camera(camera: Camera, near: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    fx, fy, cx, cy, w, h = camera.fx, camera.fy, camera.cx, camera.cy, camera.width, camera.height
    tan_x, tan_y = 0.5 * w / fx, 0.5 * h / fy
    cam = np.array([fx, fy, cx, cy, w, h, near, (w - cx) / fx + 0.3 * tan_x, cx / fx + 0.3 * tan_x,
                    (h - cy) / fy + 0.3 * tan_y, cy / fy + 0.3 * tan_y], np.float64)
    w2c = np.ascontiguousarray(np.asarray(camera.world_to_cam, np.float64)[:3])
    return cam, w2c, np.asarray(camera.center, np.float64)


def _np(x: torch.Tensor) -> np.ndarray:
    return x.detach().contiguous().numpy()


class _Prep(torch.autograd.Function):
    @staticmethod
    def forward(ctx, means, quats, log_scales, sh, opac, n_basis, camera, near):
        cam, w2c, center = _camera(camera, near)
        n, dt = means.shape[0], _np(means).dtype
        m2, cn = np.empty((n, 2), dt), np.empty((n, 3), dt)
        depth, col = np.empty(n, dt), np.empty((n, 3), dt)
        bbox, vis, radii = np.empty((n, 4), np.int64), np.empty(n, np.bool_), np.empty(n, dt)
        arrs = [_np(t) for t in (means, quats, log_scales, opac, sh)]
        with _LAUNCH_LOCK:  # numba's workqueue takes one parallel launch at a time
            _prep_forward(*arrs, n_basis, w2c, cam, center, m2, cn, depth, col, bbox, vis, radii)
        ctx.extra = (arrs, n_basis, w2c, cam, center, col)
        fixed = (torch.from_numpy(bbox), torch.from_numpy(vis), torch.from_numpy(radii))
        ctx.mark_non_differentiable(*fixed)
        return (torch.from_numpy(m2), torch.from_numpy(cn), torch.from_numpy(depth), torch.from_numpy(col), *fixed)

    @staticmethod
    def backward(ctx, g_m2d, g_conic, g_depth, g_color, *_):
        (means, quats, scales, _, sh), n_basis, w2c, cam, center, col = ctx.extra
        n, dt = means.shape[0], means.dtype
        zeros = lambda t, *shape: np.zeros(shape, dt) if t is None else _np(t).astype(dt, copy=False)
        gm, gcn, gd, gcol = zeros(g_m2d, n, 2), zeros(g_conic, n, 3), zeros(g_depth, n), zeros(g_color, n, 3)
        d_means, d_quats, d_scales = np.empty((n, 3), dt), np.zeros((n, 4), dt), np.zeros((n, 3), dt)
        d_sh = np.empty(sh.shape, dt) if n_basis > 0 else np.zeros((0, 0, 3), dt)  # every row written
        with _LAUNCH_LOCK:
            _prep_backward(means, quats, scales, sh, n_basis, w2c, cam, center, col, gm, gcn, gd, gcol,
                           d_means, d_quats, d_scales, d_sh)
        t = torch.from_numpy
        return t(d_means), t(d_quats), t(d_scales), (t(d_sh) if n_basis > 0 else None), None, None, None, None


def rasterize_training(g: GaussianTensors, camera: Camera, sh_degree: int, features: torch.Tensor | None,
                       colors: torch.Tensor | None, background: torch.Tensor,
                       near: float) -> tuple[torch.Tensor, torch.Tensor, dict[str, torch.Tensor]]:
    """image (H, W, 4 + C), alpha (H, W) and the densification meta of the
    numba backend, as :func:`.backends.rasterize` returns them for the same
    Gaussians (``colors`` (N, 3) replaces the SH colours)."""
    from .tiles_numba import rasterize_tiles

    opac = torch.sigmoid(g.opacity_logits)
    n_basis = 0 if colors is not None else (sh_degree + 1) ** 2
    sh = g.sh if colors is None else g.sh.detach()[:, :1]
    means2d, conics, depth, cols, bbox, visible, radii = _Prep.apply(
        g.means, g.quats, g.log_scales, sh, opac.detach(), n_basis, camera, float(near))
    if colors is not None:
        cols = colors.to(g.means.dtype)
    channels = [cols, depth[:, None]] + ([features.to(g.means.dtype)] if features is not None else [])
    values = torch.cat(channels, dim=1)
    idx = torch.nonzero(visible, as_tuple=False)[:, 0]
    image, alpha = rasterize_tiles(means2d[idx], conics[idx], opac[idx], values[idx], depth[idx], bbox[idx],
                                   camera.width, camera.height, background)
    return image, alpha, {"means2d": means2d, "radii": radii, "visible": visible}


__all__ = ["rasterize_training"]
