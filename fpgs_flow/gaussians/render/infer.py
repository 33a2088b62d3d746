"""Inference-only forward renderer: what ``render()`` runs on the numba
backend when no gradient is needed (``torch.no_grad()``, or no input that
requires grad), so renders, lifting, evaluation, viewer stills and frame
sequences all take it.

The autograd path (:mod:`.tiles_numba` behind torch's projection) computes
covariances, SH colours and the projection of all N Gaussians in torch
before the kernel, and keeps what the backward pass needs. Here everything
is numba kernels (:mod:`.infer_kernels`) and nothing is kept: a
conservative frustum cull over all N, the exact projection and colours of
the survivors only, one stable depth sort (a radix sort of the float32
depths), the survivors packed in that order, binned into tiles in parallel
slices, and blended tile by tile, the tiles dealt to the threads by their
pair counts. Images equal the autograd path's to float rounding
(tests/gaussians/test_render_infer.py).
"""

from __future__ import annotations

import time
from collections.abc import Mapping
from typing import Any

import numpy as np
import torch

from ..camera import Camera
from ..tensors import GaussianTensors

# a logit at or under this has opacity <= 1/255: no pixel can pass the alpha test
_LOGIT_MIN = float(np.log(1.0 / 254.0)) - 1e-3


class _Scratch:
    """The intermediates of a render, kept from view to view (used under the
    launch lock only): a freed temporary of a few MB was mapped and faulted
    in again page by page each view, and the faults cost a third of the
    render's CPU time. ``release_buffers()`` gives them back."""

    def __init__(self) -> None:
        self.buffers: dict[str, np.ndarray] = {}

    def take(self, name: str, shape: tuple[int, ...], dtype: Any) -> np.ndarray:
        size = int(np.prod(shape)) * np.dtype(dtype).itemsize
        buf = self.buffers.get(name)
        if buf is None or buf.nbytes < size:
            buf = np.empty(max(size, int(1.25 * (0 if buf is None else buf.nbytes))), np.uint8)
            self.buffers[name] = buf
        return buf[:size].view(dtype).reshape(shape)


_SCRATCH = _Scratch()


def release_buffers() -> None:
    """Free the buffers the inference renderer keeps between views."""
    _SCRATCH.buffers.clear()


def needs_grad(g: GaussianTensors, *tensors: Any) -> bool:
    """Whether a render of ``g`` (and ``tensors``: features, colours,
    background, instance matrices) must keep what backward needs."""
    if not torch.is_grad_enabled():
        return False
    cand = [g.means, g.quats, g.log_scales, g.opacity_logits, g.sh, *tensors]
    return any(isinstance(t, torch.Tensor) and t.requires_grad for t in cand)


def supports(g: GaussianTensors) -> bool:
    """CPU tensors of float32 or float64 (other dtypes take the autograd path)."""
    return g.means.device.type == "cpu" and g.means.dtype in (torch.float32, torch.float64)


def _np(x: torch.Tensor, dtype: Any = None) -> np.ndarray:
    a = x.detach().contiguous().numpy()
    return a if dtype is None else a.astype(dtype, copy=False)


def _instances(g: GaussianTensors, transforms: Mapping[int, Any] | None, dt: Any) -> tuple[np.ndarray, ...]:
    """slots (N,) int32: -1 static, -2 hidden (an instance without a pose),
    else the row of its instance in amat (S, 3, 4) (object to world, the
    inputs' dtype), ainv (S, 3, 3) (world directions back into the object)
    and anorm2 (S,) (squared Frobenius norm of the 3x3 part: bounds its
    stretch). Empty slots when nothing moves."""
    none = (np.empty(0, np.int32), np.zeros((1, 3, 4), dt), np.zeros((1, 3, 3)), np.ones(1))
    if transforms is None or g.instance_ids is None:
        return none
    keys = sorted(int(i) for i in transforms)
    mats = [np.asarray(m.detach().cpu().numpy() if isinstance(m, torch.Tensor) else m, np.float64).reshape(4, 4)
            for m in (transforms[i] for i in keys)]
    ids = _np(g.instance_ids).astype(np.int64, copy=False)
    slots = np.full(ids.shape[0], -2, np.int32)
    if keys:
        key_arr = np.asarray(keys, np.int64)
        pos = np.clip(np.searchsorted(key_arr, ids), 0, len(keys) - 1)
        found = key_arr[pos] == ids
        slots[found] = pos[found]
    slots[ids < 0] = -1
    if not keys:
        return slots, *none[1:]
    a = np.stack(mats)
    # only the poses of instances this scene holds are inverted: a box of the drive's annotations with
    # no Gaussians here (singular, or degenerate) must not stop the render, as it does not the autograd path
    ainv = np.broadcast_to(np.eye(3), (len(keys), 3, 3)).copy()
    used = np.zeros(len(keys), bool)
    used[slots[slots >= 0]] = True
    ainv[used] = np.linalg.inv(a[used, :3, :3])
    return (slots, np.ascontiguousarray(a[:, :3, :4]).astype(dt), ainv,
            (a[:, :3, :3] ** 2).sum((1, 2)) * (1.0 + 1e-6))


def _camera_vector(camera: Camera, w2c: np.ndarray, near: float) -> np.ndarray:
    fx, fy, cx, cy, w, h = camera.fx, camera.fy, camera.cx, camera.cy, camera.width, camera.height
    lim_x = max((w - cx) / fx, cx / fx) + 0.3 * 0.5 * w / fx
    lim_y = max((h - cy) / fy, cy / fy) + 0.3 * 0.5 * h / fy
    rows = np.linalg.norm(w2c[:3, :3], axis=1)
    return np.array([fx, fy, cx, cy, w, h, near, lim_x, lim_y, *rows], np.float64)


def rasterize_inference(g: GaussianTensors, camera: Camera, sh_degree: int, features: torch.Tensor | None,
                        colors: torch.Tensor | None, background: torch.Tensor,
                        instance_transforms: Mapping[int, Any] | None, near: float,
                        timings: dict[str, float] | None = None) -> tuple[torch.Tensor, torch.Tensor, int]:
    """image (H, W, 4 + C: RGB | camera depth x alpha | features), alpha
    (H, W) and the number of Gaussians drawn, of ``g`` from ``camera``;
    ``background`` (4 + C,) as :class:`.backends.Splats` holds it.
    ``timings`` (benchmarks) receives the seconds of each phase: cull,
    project, sort, bin, blend."""
    import numba  # optional: render() imports this module without it

    from . import infer_kernels as k
    from .tiles_numba import _LAUNCH_LOCK, TILE

    tdt = g.means.dtype
    dt = np.float32 if tdt == torch.float32 else np.float64
    w, h = int(camera.width), int(camera.height)
    n_feat = 0 if features is None else int(features.shape[1])
    n_ch = 4 + n_feat
    means, quats, scales, logits = (_np(x) for x in (g.means, g.quats, g.log_scales, g.opacity_logits))
    sh = _np(g.sh)
    feats = _np(features, dt) if features is not None else np.zeros((0, 0), dt)
    cols = _np(colors, dt) if colors is not None else np.zeros((0, 3), dt)
    slots, amat, ainv, anorm2 = _instances(g, instance_transforms, means.dtype)
    w2c = np.asarray(camera.world_to_cam, np.float64)
    w2c_t = np.ascontiguousarray(w2c[:3]).astype(means.dtype)  # torch's depth: the inputs' dtype
    cam = _camera_vector(camera, w2c, float(near))
    center = np.asarray(camera.center, np.float64)
    bg = _np(background, np.float64)
    threads = numba.get_num_threads()
    tiles_x, tiles_y = -(-w // TILE), -(-h // TILE)
    out = np.empty((h, w, n_ch), dt)
    alpha = np.empty((h, w), dt)
    clock = [time.perf_counter()]

    def lap(name: str) -> None:
        if timings is not None:
            clock.append(time.perf_counter())
            timings[name] = timings.get(name, 0.0) + clock[-1] - clock[-2]

    take = _SCRATCH.take
    with _LAUNCH_LOCK:
        n = means.shape[0]
        keep, idx = take("keep", (n,), np.uint8), take("idx", (n,), np.int64)
        k.cull(means, scales, logits, slots, amat, anorm2, w2c, cam, _LOGIT_MIN, keep)
        m = k.compact(keep, threads, idx)
        idx = idx[:m]
        lap("cull")
        params, box = take("params", (m, 6), dt), take("box", (m, 4), np.int32)
        values, depth, valid = take("values", (m, n_ch), dt), take("depth", (m,), means.dtype), take("valid", (m,), np.bool_)
        k.project(idx, means, quats, scales, logits, sh, int(sh_degree), cols, feats, slots, amat, ainv, w2c, w2c_t, cam,
                  center, params, box, values, depth, valid)
        sel = take("sel", (m,), np.int64)
        n_vis = k.compact(valid, threads, sel)
        sel = sel[:n_vis]
        lap("project")
        if n_vis == 0:
            out[:] = bg.astype(dt)
            alpha[:] = 0
            return torch.from_numpy(out), torch.from_numpy(alpha), 0
        keys = depth[sel]
        if keys.dtype == np.float32 and near > 0:  # positive floats order as their bits
            rank = take("rank", (n_vis,), np.int64)
            k.radix_argsort(keys.view(np.uint32), threads, rank, take("rank_tmp", (n_vis,), np.int64),
                            take("key", (n_vis,), np.uint32), take("key_tmp", (n_vis,), np.uint32))
        else:
            rank = np.argsort(keys, kind="stable")
        order = sel[rank]
        lap("sort")
        params_s, box_s = take("params_s", (n_vis, 6), dt), take("box_s", (n_vis, 4), np.int32)
        values_s = take("values_s", (n_vis, n_ch), dt)
        k.gather_sorted(order, params, box, values, params_s, box_s, values_s)
        tile_start, fill = k.bin_count(box_s, tiles_x, tiles_x * tiles_y, TILE, threads)
        rec = take("records", (int(tile_start[-1]), 10 + n_ch), dt)
        k.bin_fill(params_s, box_s, values_s, tiles_x, TILE, fill, rec)
        schedule = np.argsort(-np.diff(tile_start), kind="stable")
        lap("bin")
        k.blend(rec, tile_start, schedule, threads, w, h, tiles_x, TILE, bg, out, alpha)
        lap("blend")
    return torch.from_numpy(out), torch.from_numpy(alpha), n_vis


__all__ = ["needs_grad", "rasterize_inference", "release_buffers", "supports"]
