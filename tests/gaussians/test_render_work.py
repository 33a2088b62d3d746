"""Work counters of the tile rasterizer (issue 35 rooflines) on scenes whose
counts can be checked by hand: one round Gaussian, then a stack of opaque
ones that ends each pixel's list early."""

import math

import numpy as np
import torch

from fpgs_flow.gaussians.camera import Camera
from fpgs_flow.gaussians.render import render
from fpgs_flow.gaussians.render.projection import ALPHA_MAX, ALPHA_MIN, T_MIN, project
from fpgs_flow.gaussians.render.work import render_work
from fpgs_flow.gaussians.tensors import GaussianTensors


def _gaussians(means, log_scale, logit):
    n = len(means)
    return GaussianTensors(means=torch.tensor(means, dtype=torch.float64), quats=torch.tensor([[1.0, 0, 0, 0]] * n, dtype=torch.float64),
                           log_scales=torch.full((n, 3), log_scale, dtype=torch.float64),
                           opacity_logits=torch.full((n,), logit, dtype=torch.float64), sh=torch.zeros(n, 1, 3, dtype=torch.float64))


def test_one_round_gaussian():
    # 48x40 pixels, tiles of 16: 3x3 tiles, the Gaussian in 3x2 of them. One Gaussian on the optical axis at
    # depth 3, sigma 0.2 world = 0.2 * fx / 3 px; one behind the camera (culled).
    cam = Camera.look_at([0.0, 0.0, -3.0], [0, 0, 0], width=48, height=40, fov_x_deg=60)
    logit = 2.0
    g = _gaussians([[0.0, 0.0, 0.0], [0.0, 0.0, -4.0]], math.log(0.2), logit)
    work = render_work(g, cam)
    assert work.projected == 1 and work.pixels == 48 * 40
    # Hand count: pixel centres with o * exp(-d^2 / (2 var)) >= 1/255, var = sigma_px^2 + 0.3 (low-pass).
    o = 1 / (1 + math.exp(-logit))
    var = (0.2 * cam.fx / 3.0) ** 2 + 0.3
    r2 = 2 * var * math.log(255 * o)
    x, y = np.arange(48) + 0.5 - cam.cx, np.arange(40) + 0.5 - cam.cy
    inside = x[None, :] ** 2 + y[:, None] ** 2 <= r2
    assert work.blends == work.list_prefix == int(inside.sum()) > 200
    # The kernel tests every pixel of the tight box |dx|, |dy| <= r, in the tiles it spans.
    cols, rows = np.nonzero(x ** 2 <= r2)[0], np.nonzero(y ** 2 <= r2)[0]
    assert work.candidates == len(cols) * len(rows)
    assert work.pairs == len(np.unique(cols // 16)) * len(np.unique(rows // 16)) == 6  # columns 15..32, rows 11..28
    # Every covered pixel has alpha, no other does.
    alpha = render(g, cam, backend="numba").alpha.numpy()
    assert ((alpha > 0) == inside).all()


def test_opaque_stack_terminates():
    # Three coincident near-opaque Gaussians (sigma 1 world, about 9 px): where
    # each alpha exceeds 0.954 the third would take T below 1e-4, so the pixel
    # ends after two blends.
    cam = Camera.look_at([0.0, 0.0, -3.0], [0, 0, 0], width=32, height=32, fov_x_deg=60)
    g = _gaussians([[0.0, 0.0, 0.0], [0.0, 0.0, 0.01], [0.0, 0.0, 0.02]], 0.0, 12.0)
    work = render_work(g, cam)
    proj = project(g.means, g.log_scales.new_tensor(np.eye(3)).expand(3, 3, 3), torch.sigmoid(g.opacity_logits), cam)
    # Brute force: each pixel front to back under the renderer's rules.
    blends = tests = stopped = 0
    for py in range(32):
        for px in range(32):
            t = 1.0
            for i in range(3):  # already in depth order
                bx0, by0, bx1, by1 = proj.bbox[i].tolist()
                if not (bx0 <= px <= bx1 and by0 <= py <= by1):
                    continue
                tests += 1
                dx, dy = proj.means2d[i, 0].item() - px - 0.5, proj.means2d[i, 1].item() - py - 0.5
                a, b, c = proj.conics[i].tolist()
                power = -0.5 * (a * dx * dx + c * dy * dy) - b * dx * dy
                alpha = min(ALPHA_MAX, proj.opacities[i].item() * math.exp(power))
                if power > 0 or alpha < ALPHA_MIN:
                    continue
                if t * (1 - alpha) < T_MIN:
                    stopped += 1
                    break
                t *= 1 - alpha
                blends += 1
    assert work.projected == 3
    assert work.blends == blends < work.candidates == tests
    assert stopped > 10  # the centre pixels (alpha > 0.954) end at their third Gaussian


def _replay(g, cam, tile=16):
    """Brute force of every count, pixel by pixel front to back (float64 rows), and the pair count."""
    from fpgs_flow.gaussians.render import apply_instance_transforms

    means, covars, _ = apply_instance_transforms(g, None)
    opac = torch.sigmoid(g.opacity_logits)
    p = project(means, covars, opac, cam, near=0.01)
    idx = torch.nonzero(p.visible)[:, 0]
    m2, cn, op, bb = p.means2d[idx].double().numpy(), p.conics[idx].double().numpy(), opac[idx].double().numpy(), p.bbox[idx].numpy()
    order = np.argsort(p.depths[idx].numpy(), kind="stable")
    t0, t1 = bb[:, :2] // tile, bb[:, 2:] // tile
    pairs = int(((t1 - t0 + 1).prod(axis=1)).sum())
    tests = blends = prefix = 0
    for py in range(cam.height):
        for px in range(cam.width):
            ty, tx = py // tile, px // tile
            in_tile = order[(t0[order, 0] <= tx) & (tx <= t1[order, 0]) & (t0[order, 1] <= ty) & (ty <= t1[order, 1])]
            t, last = 1.0, 0
            for k, i in enumerate(in_tile):
                if not (bb[i, 0] <= px <= bb[i, 2] and bb[i, 1] <= py <= bb[i, 3]):
                    continue
                tests += 1
                dx, dy = m2[i, 0] - (px + 0.5), m2[i, 1] - (py + 0.5)
                power = -0.5 * (cn[i, 0] * dx * dx + cn[i, 2] * dy * dy) - cn[i, 1] * dx * dy
                alpha = 0.0 if power > 0 else min(ALPHA_MAX, op[i] * math.exp(power))
                if alpha < ALPHA_MIN:
                    continue
                if t * (1 - alpha) < T_MIN:
                    break
                t *= 1 - alpha
                blends += 1
                last = k + 1
            prefix += last
    return len(idx), pairs, tests, blends, prefix


def test_random_scene_counts_equal_a_replay():
    # work.py bins with the renderer's kernel (tiles_kernels.bin_records) in the renderer's depth order: float32
    # rows over 4096 take the radix sort; every count of a float64 scene against the per-pixel replay
    from fpgs_flow.gaussians.synthetic import random_gaussians

    cam = Camera.look_at([0.0, 0.3, -2.5], [0, 0, 0], width=40, height=28, fov_x_deg=60)
    g32 = random_gaussians(6000, sh_degree=0, seed=5, log_scale_range=(-3.5, -2.5))
    w32 = render_work(g32, cam)
    assert w32.projected > 4096 and (w32.projected, w32.pairs) == _replay(g32, cam)[:2]
    g64 = random_gaussians(1500, sh_degree=0, seed=6, log_scale_range=(-3.5, -2.5), dtype=torch.float64)
    w = render_work(g64, cam)
    assert (w.projected, w.pairs, w.candidates, w.blends, w.list_prefix) == _replay(g64, cam)
    assert w.blends > 1000 and w.candidates > w.blends
