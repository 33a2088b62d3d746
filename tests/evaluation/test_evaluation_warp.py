"""Warp error on a textured plane seen from known poses (exact depth)."""

from __future__ import annotations

import numpy as np
import pytest

from fpgs_flow.evaluation.warp import (
    Correspondence,
    baseline_pairs,
    consistency_errors,
    depth_correspondence,
    flow_correspondence,
    summarize,
    warp_error,
    warp_image,
    warp_image_reference,
)
from fpgs_flow.gaussians.camera import Camera


def texture(x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """Smooth procedural colour of the ground plane z = 0 (world metres)."""
    r = 0.5 + 0.25 * np.sin(1.7 * x + 0.4 * y) + 0.15 * np.sin(3.1 * y)
    g = 0.5 + 0.25 * np.sin(2.3 * y - 0.7 * x) + 0.15 * np.cos(2.9 * x)
    b = 0.5 + 0.3 * np.cos(1.3 * x + 1.9 * y)
    return np.clip(np.stack([r, g, b], -1), 0, 1)


def render_plane(cam: Camera) -> tuple[np.ndarray, np.ndarray]:
    """Ray-cast the plane: RGB (H,W,3) and camera z-depth (H,W)."""
    v, u = np.meshgrid(np.arange(cam.height) + 0.5, np.arange(cam.width) + 0.5, indexing="ij")
    d_cam = np.stack([(u - cam.cx) / cam.fx, (v - cam.cy) / cam.fy, np.ones_like(u)], -1)
    r, c = cam.cam_to_world[:3, :3], cam.cam_to_world[:3, 3]
    d = d_cam @ r.T
    t = -c[2] / d[..., 2]  # z-depth, because d_cam has unit z
    p = c + t[..., None] * d
    depth = np.where(t > 0, t, 0.0)
    return texture(p[..., 0], p[..., 1]).astype(np.float32), depth


def cameras() -> list[Camera]:
    out = []
    for k in range(6):
        eye = (0.35 * k, 0.1 * k, 6.0 + 0.1 * k)
        out.append(Camera.look_at(eye, (0.35 * k + 0.5, 0.1 * k + 0.3, 0.0), up=(0.0, 1.0, 0.0), width=64, height=48, fov_x_deg=70))
    return out


@pytest.fixture(scope="module")
def scene():
    cams = cameras()
    views = [render_plane(c) for c in cams]
    return cams, [v[0] for v in views], [v[1] for v in views]


def _corr(scene, t: int, s: int) -> Correspondence:
    cams, _, depths = scene
    return depth_correspondence(cams[t], depths[t], cams[s], depths[s])


def test_depth_warp_reproduces_target(scene):
    _, imgs, _ = scene
    for t, s in [(0, 1), (0, 3), (2, 5)]:
        corr = _corr(scene, t, s)
        assert corr.valid_fraction > 0.5
        assert warp_error(imgs[t], imgs[s], corr) < 0.01


def test_inconsistent_recolouring_is_worse_than_consistent(scene):
    _, imgs, _ = scene
    rng = np.random.default_rng(0)
    m = np.array([[0.8, 0.1, 0.0], [0.1, 0.7, 0.1], [0.0, 0.2, 0.9]])
    consistent = [np.clip(im @ m.T + 0.05, 0, 1) for im in imgs]
    jitter = [np.clip(im * rng.uniform(0.8, 1.2, 3) + rng.uniform(-0.08, 0.08, 3), 0, 1) for im in imgs]
    pairs = {p: _corr(scene, *p) for p in baseline_pairs(len(imgs), 1) + baseline_pairs(len(imgs), 3)}
    e_cons = summarize(consistency_errors(consistent, pairs))["rmse"]
    e_jit = summarize(consistency_errors(jitter, pairs))["rmse"]
    assert e_cons < 0.01
    assert e_jit > 5 * e_cons and e_jit > 0.03


def test_occlusion_masks_hidden_source_pixels(scene):
    cams, imgs, depths = scene
    ds = depths[1].copy()
    ds[10:30, 20:40] *= 0.5  # an occluder in front of the plane in the source view
    corr = depth_correspondence(cams[0], depths[0], cams[1], ds)
    free = depth_correspondence(cams[0], depths[0], cams[1], depths[1])
    ix = np.floor(free.grid[..., 0]).astype(int)
    iy = np.floor(free.grid[..., 1]).astype(int)
    hits_occluder = free.valid & (iy >= 10) & (iy < 30) & (ix >= 20) & (ix < 40)
    assert hits_occluder.sum() > 50
    assert not corr.valid[hits_occluder].any()
    assert (corr.valid == (free.valid & ~hits_occluder)).mean() > 0.99


def test_alpha_and_bounds_masks(scene):
    cams, _, depths = scene
    alpha_t = np.ones_like(depths[0])
    alpha_t[:, :16] = 0.0
    corr = depth_correspondence(cams[0], depths[0], cams[5], depths[5], alpha_t=alpha_t)
    assert not corr.valid[:, :16].any()
    inside = corr.grid[corr.valid]
    assert (inside[:, 0] >= 0).all() and (inside[:, 0] < 64).all() and (inside[:, 1] < 48).all()


def test_flow_correspondence_agrees_with_depth(scene):
    _, imgs, _ = scene
    corr_f = flow_correspondence(imgs[0], imgs[1])
    corr_d = _corr(scene, 0, 1)
    both = corr_f.valid & corr_d.valid
    assert both.mean() > 0.3
    assert np.median(np.linalg.norm(corr_f.grid[both] - corr_d.grid[both], axis=-1)) < 0.5
    rng = np.random.default_rng(1)
    jit = [np.clip(im * rng.uniform(0.75, 1.25, 3), 0, 1) for im in imgs[:2]]
    assert warp_error(jit[0], jit[1], corr_f) > 3 * warp_error(imgs[0], imgs[1], corr_f)


def test_warp_image_matches_numpy_reference():
    rng = np.random.default_rng(2)
    src = rng.random((9, 11, 3)).astype(np.float32)
    grid = np.stack([rng.uniform(0, 11, (7, 8)), rng.uniform(0, 9, (7, 8))], -1).astype(np.float32)
    valid = rng.random((7, 8)) > 0.2
    corr = Correspondence(grid, valid)
    np.testing.assert_allclose(warp_image(src, corr), warp_image_reference(src, corr), atol=1e-5)


def test_pairs_do_not_cross_groups():
    assert baseline_pairs(5, 1) == [(0, 1), (1, 2), (2, 3), (3, 4)]
    assert baseline_pairs(6, 1, groups=[0, 0, 0, 1, 1, 1]) == [(0, 1), (1, 2), (3, 4), (4, 5)]
    assert baseline_pairs(6, 3, groups=[0, 0, 0, 1, 1, 1]) == []


def test_shape_mismatch_is_a_clear_error(scene):
    cams, _, depths = scene
    with pytest.raises(ValueError, match="do not match camera sizes"):
        depth_correspondence(cams[0], depths[0][:10], cams[1], depths[1])
