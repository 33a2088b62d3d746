"""Multi-view consistency: the warp error of the paper (sec. VI-B, appendix A).

E_warp(I_t, I_s) = RMSE(I_t, W(I_s); B_st): the source view s is warped into
the target view t and the RMSE is taken over the valid pixels B. The
correspondences W and masks B come from the ORIGINAL scene's renders, never
from the stylised images, so every method is measured with the same warps:

* :func:`depth_correspondence` (default): each target pixel is back-projected
  with the original render's depth, moved into the source camera with the
  two poses and projected; it is valid when it lands inside the source image,
  in front of the camera, on covered pixels of both views (alpha) and passes a
  depth test against the source render's depth (relative tolerance: hidden
  surfaces in the source are masked as occluded). This is exact for a
  Lambertian scene, which the paper enforces by rendering with SH degree 0.
* :func:`flow_correspondence` (optional): OpenCV's DIS optical flow (stand-in
  for RAFT, which the paper uses) between the original renders, with a
  forward-backward consistency check for occlusions.

Sampling is bilinear (torch ``grid_sample``, :func:`warp_image`); a plain
numpy version (:func:`warp_image_reference`) is the reference for tests.
Pixel convention as :mod:`fpgs_flow.gaussians.camera`: the centre of pixel
(u, v) is at continuous coordinates (u + 0.5, v + 0.5).
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np

from .metrics import to_float_image


@dataclass
class Correspondence:
    """For each target pixel, where to read the source image."""

    grid: np.ndarray  # (H, W, 2) float32 continuous (x, y) source coordinates
    valid: np.ndarray  # (H, W) bool
    method: str = "depth"

    @property
    def valid_fraction(self) -> float:
        return float(self.valid.mean()) if self.valid.size else 0.0


def _pixel_centres(h: int, w: int) -> tuple[np.ndarray, np.ndarray]:
    v, u = np.meshgrid(np.arange(h, dtype=np.float64) + 0.5, np.arange(w, dtype=np.float64) + 0.5, indexing="ij")
    return u, v


def _intrinsics(cam) -> tuple[float, float, float, float]:
    return float(cam.fx), float(cam.fy), float(cam.cx), float(cam.cy)


def depth_correspondence(
    cam_t,
    depth_t: np.ndarray,
    cam_s,
    depth_s: np.ndarray,
    *,
    alpha_t: np.ndarray | None = None,
    alpha_s: np.ndarray | None = None,
    alpha_min: float = 0.5,
    rel_tol: float = 0.05,
    world_motion: Callable[[np.ndarray], tuple[np.ndarray, np.ndarray]] | None = None,
    method: str = "depth",
) -> Correspondence:
    """Correspondences target -> source from rendered z-depth and poses.

    ``world_motion`` maps the target pixels' world points (N, 3) to where
    they are at the source time and a validity mask (N,), for scenes where
    things move between the two views (4D); None means a static scene.

    ``cam_*`` have width, height, fx, fy, cx, cy and a 4x4 ``cam_to_world``
    (OpenCV axes; :class:`fpgs_flow.gaussians.camera.Camera`); ``depth_*``
    are (H, W) camera z-depths, 0 where nothing was rendered. A pixel is
    occluded in the source when its projected depth exceeds the source depth
    at that place by more than ``rel_tol`` of it."""
    dt, ds = np.asarray(depth_t, np.float64), np.asarray(depth_s, np.float64)
    h, w = dt.shape
    if (cam_t.height, cam_t.width) != (h, w) or (cam_s.height, cam_s.width) != ds.shape:
        raise ValueError(f"depth maps {dt.shape}/{ds.shape} do not match camera sizes "
                         f"{cam_t.height}x{cam_t.width}/{cam_s.height}x{cam_s.width}")
    fx, fy, cx, cy = _intrinsics(cam_t)
    u, v = _pixel_centres(h, w)
    pts = np.stack([(u - cx) / fx * dt, (v - cy) / fy * dt, dt], axis=-1).reshape(-1, 3)
    t2w = np.asarray(cam_t.cam_to_world, np.float64).reshape(4, 4)
    s2w = np.asarray(cam_s.cam_to_world, np.float64).reshape(4, 4)
    moved = np.ones(len(pts), bool)
    if world_motion is None:
        t2s = np.linalg.inv(s2w) @ t2w
        ps = pts @ t2s[:3, :3].T + t2s[:3, 3]
    else:
        pw, moved = world_motion(pts @ t2w[:3, :3].T + t2w[:3, 3])
        w2s = np.linalg.inv(s2w)
        ps = pw @ w2s[:3, :3].T + w2s[:3, 3]
    z = ps[:, 2]
    sfx, sfy, scx, scy = _intrinsics(cam_s)
    with np.errstate(divide="ignore", invalid="ignore"):
        xs = sfx * ps[:, 0] / z + scx
        ys = sfy * ps[:, 1] / z + scy
    hs, ws = ds.shape
    valid = moved & (dt.reshape(-1) > 0) & (z > 1e-6) & np.isfinite(xs) & np.isfinite(ys)
    valid &= (xs >= 0) & (xs < ws) & (ys >= 0) & (ys < hs)
    # depth test at the nearest source pixel (bilinear depth would blend
    # foreground and background across silhouettes)
    ix = np.clip(np.floor(np.nan_to_num(xs)).astype(np.int64), 0, ws - 1)
    iy = np.clip(np.floor(np.nan_to_num(ys)).astype(np.int64), 0, hs - 1)
    d_src = ds[iy, ix]
    valid &= (d_src > 0) & (np.abs(z - d_src) <= rel_tol * np.maximum(d_src, 1e-9))
    if alpha_t is not None:
        valid &= np.asarray(alpha_t).reshape(-1) >= alpha_min
    if alpha_s is not None:
        valid &= np.asarray(alpha_s)[iy, ix] >= alpha_min
    grid = np.stack([xs, ys], axis=-1).reshape(h, w, 2)
    grid = np.where(valid.reshape(h, w, 1), grid, -1.0).astype(np.float32)
    return Correspondence(grid=grid, valid=valid.reshape(h, w), method=method)


def _gray_u8(img: np.ndarray) -> np.ndarray:
    f = to_float_image(img)
    if f.shape[2] == 3:
        g = 0.299 * f[..., 0] + 0.587 * f[..., 1] + 0.114 * f[..., 2]
    else:
        g = f[..., 0]
    return np.round(g * 255.0).astype(np.uint8)


_DIS_PRESETS = {"ultrafast": 0, "fast": 1, "medium": 2}


def optical_flow(img_from: np.ndarray, img_to: np.ndarray, preset: str = "medium") -> np.ndarray:
    """Dense DIS flow (H, W, 2): pixel p of ``img_from`` moves to p + flow in ``img_to``."""
    import cv2

    if preset not in _DIS_PRESETS:
        raise ValueError(f"unknown DIS preset {preset!r}; choose one of {', '.join(_DIS_PRESETS)}")
    dis = cv2.DISOpticalFlow_create(_DIS_PRESETS[preset])
    a, b = _gray_u8(img_from), _gray_u8(img_to)
    if a.shape != b.shape:
        raise ValueError(f"flow needs images of the same size, got {a.shape} and {b.shape}")
    return dis.calc(a, b, None)


def flow_correspondence(
    img_t: np.ndarray,
    img_s: np.ndarray,
    *,
    alpha_t: np.ndarray | None = None,
    alpha_s: np.ndarray | None = None,
    alpha_min: float = 0.5,
    preset: str = "medium",
    fb_abs: float = 0.5,
    fb_rel: float = 0.05,
) -> Correspondence:
    """Correspondences target -> source from DIS optical flow between the
    original renders, with the forward-backward check of Sundaram et al.:
    valid where |f_ts(p) + f_st(p + f_ts(p))| <= fb_abs + fb_rel * (|f_ts| + |f_st|)."""
    f_ts = optical_flow(img_t, img_s, preset)
    f_st = optical_flow(img_s, img_t, preset)
    h, w = f_ts.shape[:2]
    u, v = _pixel_centres(h, w)
    xs, ys = u + f_ts[..., 0], v + f_ts[..., 1]
    grid = np.stack([xs, ys], axis=-1).astype(np.float32)
    back = warp_image(f_st, Correspondence(grid, np.ones((h, w), bool), "flow"))
    err = np.linalg.norm(f_ts + back, axis=-1)
    bound = fb_abs + fb_rel * (np.linalg.norm(f_ts, axis=-1) + np.linalg.norm(back, axis=-1))
    valid = (err <= bound) & (xs >= 0) & (xs < w) & (ys >= 0) & (ys < h)
    if alpha_t is not None:
        valid &= np.asarray(alpha_t) >= alpha_min
    if alpha_s is not None:
        a_s = warp_image(np.asarray(alpha_s, np.float32)[..., None], Correspondence(grid, valid, "flow"))[..., 0]
        valid &= a_s >= alpha_min
    return Correspondence(grid=np.where(valid[..., None], grid, -1.0).astype(np.float32), valid=valid, method="flow")


def warp_image(img_s: np.ndarray, corr: Correspondence) -> np.ndarray:
    """Bilinear sample of the source image (H_s, W_s, C) at the target grid:
    (H, W, C) float32 (invalid pixels are 0). Edge pixels are clamped."""
    import torch
    import torch.nn.functional as F

    src = np.asarray(img_s)
    src = src.astype(np.float32) / 255.0 if src.dtype == np.uint8 else src.astype(np.float32)
    if src.ndim == 2:
        src = src[..., None]
    hs, ws = src.shape[:2]
    g = torch.from_numpy(np.ascontiguousarray(corr.grid, dtype=np.float32)).clone()
    # continuous pixel coordinates -> [-1, 1] with align_corners=False
    g[..., 0] = g[..., 0] * (2.0 / ws) - 1.0
    g[..., 1] = g[..., 1] * (2.0 / hs) - 1.0
    x = torch.from_numpy(np.ascontiguousarray(src)).permute(2, 0, 1)[None]
    out = F.grid_sample(x, g[None], mode="bilinear", padding_mode="border", align_corners=False)[0]
    out = out.permute(1, 2, 0).numpy()
    return np.where(corr.valid[..., None], out, 0.0).astype(np.float32)


def warp_image_reference(img_s: np.ndarray, corr: Correspondence) -> np.ndarray:
    """Plain numpy bilinear sampling, the reference of :func:`warp_image`."""
    src = np.asarray(img_s, np.float64)
    if src.ndim == 2:
        src = src[..., None]
    hs, ws = src.shape[:2]
    h, w = corr.valid.shape
    out = np.zeros((h, w, src.shape[2]))
    for y in range(h):
        for x in range(w):
            if not corr.valid[y, x]:
                continue
            px, py = corr.grid[y, x, 0] - 0.5, corr.grid[y, x, 1] - 0.5  # to index space
            x0, y0 = int(np.floor(px)), int(np.floor(py))
            ax, ay = px - x0, py - y0
            acc = 0.0
            for dy, wy in ((0, 1 - ay), (1, ay)):
                for dx, wx in ((0, 1 - ax), (1, ax)):
                    yy, xx = min(max(y0 + dy, 0), hs - 1), min(max(x0 + dx, 0), ws - 1)
                    acc = acc + wy * wx * src[yy, xx]
            out[y, x] = acc
    return out.astype(np.float32)


def warp_error(img_t: np.ndarray, img_s: np.ndarray, corr: Correspondence) -> float:
    """RMSE over valid pixels (and channels) between the target image and
    the warped source image, colours in [0, 1]; NaN when nothing is valid."""
    t = to_float_image(img_t)
    if t.shape[:2] != corr.valid.shape:
        raise ValueError(f"target image {t.shape[:2]} does not match the correspondence {corr.valid.shape}")
    if not corr.valid.any():
        return float("nan")
    ws = warp_image(to_float_image(img_s), corr)
    d = (t.astype(np.float64) - ws)[corr.valid]
    return float(np.sqrt((d**2).mean()))


def baseline_pairs(n: int, offset: int, groups: Sequence[int] | None = None) -> list[tuple[int, int]]:
    """Pairs (i, i + offset) of a sequence of n views; with ``groups`` (one
    id per view, e.g. the trajectory run) pairs never cross groups."""
    pairs = []
    for i in range(n - offset):
        if groups is None or groups[i] == groups[i + offset]:
            pairs.append((i, i + offset))
    return pairs


@dataclass
class PairError:
    target: int
    source: int
    offset: int
    error: float
    valid_fraction: float


def consistency_errors(
    images: Sequence[np.ndarray], correspondences: dict[tuple[int, int], Correspondence]
) -> list[PairError]:
    """Warp error of every pair (t, s) with a correspondence (source warped into target)."""
    out = []
    for (t, s), corr in sorted(correspondences.items()):
        out.append(PairError(t, s, s - t, warp_error(images[t], images[s], corr), corr.valid_fraction))
    return out


def summarize(errors: Sequence[PairError]) -> dict[str, float | int]:
    """Mean warp error and pair count (NaN pairs without valid pixels dropped)."""
    vals = [e.error for e in errors if np.isfinite(e.error)]
    return {"rmse": float(np.mean(vals)) if vals else float("nan"), "pairs": len(vals),
            "valid_fraction": float(np.mean([e.valid_fraction for e in errors])) if errors else 0.0}
