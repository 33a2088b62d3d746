"""What this machine does per operation, measured in the benchmark's own run
(issue 35): the limits a kernel's achieved rate is set against.

- :func:`projection_rate`: Gaussians/s of a numba kernel doing projection's
  per-Gaussian arithmetic (camera transform, clamped Jacobian, 2D covariance
  J W Sigma W^T J^T + low-pass, conic, screen mean, tight box), reading and
  writing contiguous arrays.
- :func:`sort_rate`: keys/s of ``np.argsort`` on packed (tile, depth) int64 keys.
- :func:`blend_rate`: pixel-Gaussian blends/s of a numba loop that, per
  pixel, evaluates the Gaussian (power, exp, alpha tests) and composites 4
  channels front to back over a short list held in cache: no gather, no
  pixel lookups, the arithmetic alone.
- :func:`linear_chain_gflops`: GFLOP/s of float32 matmuls (MKL, or oneDNN's
  linear) over a chain of layer shapes at a given row count (the stylise
  kernel's shapes).

The numba kernels (compiled in each run, not cached) run on as many threads as the renderer's (numba's thread
count); each rate is the best of ``reps`` timed runs after a warm-up.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable, Sequence

import numba
import numpy as np
import torch
from numba import njit, prange

ALPHA_MIN, ALPHA_MAX, T_MIN, EPS2D = 1.0 / 255.0, 0.99, 1e-4, 0.3


def _best(fn: Callable[[], object], reps: int) -> float:
    fn()  # compile / warm caches
    best = math.inf
    for _ in range(reps):
        t = time.perf_counter()
        fn()
        best = min(best, time.perf_counter() - t)
    return best


@njit(parallel=True, error_model="numpy")  # no cache: this file is also loaded as a script
def _project(means, cov6, opac, rot, trans, fx, fy, cx, cy, w, h, out_m, out_c, out_z, out_box):
    lim_x, lim_y = 1.3 * 0.5 * w / fx, 1.3 * 0.5 * h / fy
    for i in prange(means.shape[0]):
        x, y, z = means[i, 0], means[i, 1], means[i, 2]
        px = rot[0, 0] * x + rot[0, 1] * y + rot[0, 2] * z + trans[0]
        py = rot[1, 0] * x + rot[1, 1] * y + rot[1, 2] * z + trans[1]
        pz = rot[2, 0] * x + rot[2, 1] * y + rot[2, 2] * z + trans[2]
        zs = pz if pz > 0.01 else 1.0
        tx = zs * min(lim_x, max(-lim_x, px / zs))
        ty = zs * min(lim_y, max(-lim_y, py / zs))
        j00, j02 = fx / zs, -fx * tx / (zs * zs)
        j11, j12 = fy / zs, -fy * ty / (zs * zs)
        # T = J R (2x3), in scalars (no per-item allocation)
        a0, a1, a2 = j00 * rot[0, 0] + j02 * rot[2, 0], j00 * rot[0, 1] + j02 * rot[2, 1], j00 * rot[0, 2] + j02 * rot[2, 2]
        b0, b1, b2 = j11 * rot[1, 0] + j12 * rot[2, 0], j11 * rot[1, 1] + j12 * rot[2, 1], j11 * rot[1, 2] + j12 * rot[2, 2]
        s00, s01, s02, s11, s12, s22 = cov6[i, 0], cov6[i, 1], cov6[i, 2], cov6[i, 3], cov6[i, 4], cov6[i, 5]
        u0, u1, u2 = s00 * a0 + s01 * a1 + s02 * a2, s01 * a0 + s11 * a1 + s12 * a2, s02 * a0 + s12 * a1 + s22 * a2
        v0, v1, v2 = s00 * b0 + s01 * b1 + s02 * b2, s01 * b0 + s11 * b1 + s12 * b2, s02 * b0 + s12 * b1 + s22 * b2
        a = a0 * u0 + a1 * u1 + a2 * u2 + EPS2D
        b = b0 * u0 + b1 * u1 + b2 * u2
        c = b0 * v0 + b1 * v1 + b2 * v2 + EPS2D
        det = a * c - b * b
        det = det if det > 1e-12 else 1.0
        out_c[i, 0], out_c[i, 1], out_c[i, 2] = c / det, -b / det, a / det
        mx, my = fx * px / zs + cx, fy * py / zs + cy
        out_m[i, 0], out_m[i, 1], out_z[i] = mx, my, pz
        level = 2.0 * math.log(max(opac[i] * 255.0, 1e-30))
        level = max(level, 0.0) * (1.0 + 1e-6) + 1e-9
        ex, ey = math.sqrt(level * max(a, 0.0)), math.sqrt(level * max(c, 0.0))
        out_box[i, 0] = max(0, math.ceil(mx - ex - 0.5))
        out_box[i, 1] = max(0, math.ceil(my - ey - 0.5))
        out_box[i, 2] = min(w - 1, math.floor(mx + ex - 0.5))
        out_box[i, 3] = min(h - 1, math.floor(my + ey - 0.5))


def projection_rate(n: int, reps: int = 3, seed: int = 0) -> float:
    """Gaussians projected per second (float32 inputs, as the renderer's)."""
    rng = np.random.default_rng(seed)
    means = rng.uniform(-1, 1, (n, 3)).astype(np.float32)
    m = rng.normal(0, 0.02, (n, 3, 3)).astype(np.float32)
    cov = m @ m.transpose(0, 2, 1)
    cov6 = np.ascontiguousarray(cov[:, [0, 0, 0, 1, 1, 2], [0, 1, 2, 1, 2, 2]])
    opac = rng.uniform(0.05, 1, n).astype(np.float32)
    rot, trans = np.eye(3, dtype=np.float32), np.array([0, 0, 2.5], np.float32)
    out_m, out_c = np.empty((n, 2), np.float32), np.empty((n, 3), np.float32)
    out_z, out_box = np.empty(n, np.float32), np.empty((n, 4), np.int64)
    t = _best(lambda: _project(means, cov6, opac, rot, trans, 332.0, 332.0, 192.0, 144.0, 384, 288,
                               out_m, out_c, out_z, out_box), reps)
    return n / t


def sort_rate(n: int, n_tiles: int = 432, reps: int = 3, seed: int = 0) -> float:
    """(tile, depth) keys argsorted per second: tile id in the high 32 bits,
    the float32 depth's bits (positive, so ordered as integers) in the low."""
    rng = np.random.default_rng(seed)
    tiles = rng.integers(0, n_tiles, n).astype(np.int64)
    depth = rng.uniform(0.5, 5.0, n).astype(np.float32).view(np.int32).astype(np.int64)
    keys = (tiles << 32) | depth
    return n / _best(lambda: np.argsort(keys), reps)


@njit(parallel=True, error_model="numpy")  # no cache: this file is also loaded as a script
def _blend(params, colors, n_px, tile, out, counts):
    n_g, n_ch = params.shape[0], colors.shape[1]
    for p in prange(n_px):
        qx, qy = (p % tile) + 0.5, ((p // tile) % tile) + 0.5
        trans = 1.0
        acc = np.zeros(n_ch)
        n = 0
        for g in range(n_g):
            dx, dy = params[g, 0] - qx, params[g, 1] - qy
            power = -0.5 * (params[g, 2] * dx * dx + params[g, 4] * dy * dy) - params[g, 3] * dx * dy
            if power > 0.0:
                continue
            alpha = min(ALPHA_MAX, params[g, 5] * math.exp(power))
            if alpha < ALPHA_MIN:
                continue
            test_t = trans * (1.0 - alpha)
            if test_t < T_MIN:
                break
            w = alpha * trans
            for c in range(n_ch):
                acc[c] += colors[g, c] * w
            trans = test_t
            n += 1
        for c in range(n_ch):
            out[p, c] = acc[c] + trans
        counts[p] = n


def blend_rate(n_px: int = 1 << 16, n_gauss: int = 64, reps: int = 3, seed: int = 0) -> float:
    """Pixel-Gaussian blends per second: every pixel of a 16x16 tile pattern
    composites ``n_gauss`` wide, faint Gaussians (all pass the alpha test,
    none terminates: T stays above 1e-4), 4 channels (RGB + depth)."""
    rng = np.random.default_rng(seed)
    params = np.empty((n_gauss, 6), np.float32)
    params[:, :2] = rng.uniform(0, 16, (n_gauss, 2))
    params[:, 2], params[:, 3], params[:, 4] = 0.005, 0.0, 0.005
    params[:, 5] = rng.uniform(0.02, 0.05, n_gauss)
    colors = rng.uniform(0, 1, (n_gauss, 4)).astype(np.float32)
    out, counts = np.empty((n_px, 4), np.float32), np.zeros(n_px, np.int64)
    t = _best(lambda: _blend(params, colors, n_px, 16, out, counts), reps)
    if int(counts.sum()) != n_px * n_gauss:  # the rate is per blend: every pair must blend
        raise RuntimeError(f"blend microbenchmark: {int(counts.sum())} of {n_px * n_gauss} pairs blended")
    return n_px * n_gauss / t


def linear_chain_gflops(shapes: Sequence[tuple[int, int]], rows: int, reps: int = 50, seed: int = 0,
                        warm_s: float = 2.0, backend: str = "mkl") -> float:
    """GFLOP/s of float32 matmuls for each (in, out) of ``shapes`` in turn on
    ``rows`` rows (no bias): total FLOPs over the sum of each layer's best
    time, after ``warm_s`` seconds of the same matmuls (on this shared
    machine the first seconds of small matmuls ran 10-100x slower).
    ``backend``: ``mkl`` is ``torch.mm`` (MKL's sgemm, what ``F.linear``
    calls), ``onednn`` oneDNN's linear primitive (what the stylise kernel
    calls where torch has it)."""
    g = torch.Generator().manual_seed(seed)
    layers = [(torch.randn(rows, i, generator=g), torch.randn(o, i, generator=g), torch.empty(rows, o)) for i, o in shapes]
    if backend == "onednn":
        op = torch.ops.mkldnn._linear_pointwise
        run = lambda x, w, out: op(x, w, None, "none", [], "")  # noqa: E731
    elif backend == "mkl":
        run = lambda x, w, out: torch.mm(x, w.T, out=out)  # noqa: E731
    else:
        raise ValueError(f"unknown backend {backend!r} (mkl or onednn)")
    # run them for a while first: measured cold, small matmuls came out 10-100x slower
    t0 = time.perf_counter()
    while time.perf_counter() - t0 < warm_s:
        for x, w, out in layers:
            run(x, w, out)
    total_s = 0.0
    for x, w, out in layers:  # each layer's best time: noise in one does not spoil the others
        total_s += _best(lambda x=x, w=w, out=out: run(x, w, out), reps)
    return 2.0 * rows * sum(i * o for i, o in shapes) / total_s / 1e9


def machine_rates(n_project: int, n_sort: int) -> dict[str, float]:
    """The three render limits, with the thread count they ran on."""
    return {"project_per_s": projection_rate(max(n_project, 1 << 14)), "sort_keys_per_s": sort_rate(max(n_sort, 1 << 14)),
            "blend_per_s": blend_rate(), "numba_threads": numba.get_num_threads()}


__all__ = ["blend_rate", "linear_chain_gflops", "machine_rates", "projection_rate", "sort_rate"]
