"""Which pixels of a training view show a block's own region.

A block is trained on every camera that sees it, but those images also show
the rest of the scene. Asked to explain that foreign content, the block's
Gaussians near its edges turn into floaters in front of their own surfaces,
and the merged scene shows seams in views that look across block
boundaries. The scene's initial points tell, for every pixel they cover,
which surface is nearest to the camera: :func:`foreign_pixel_mask` splats
them into a depth buffer and marks the pixels whose nearest point lies
outside the block's expanded region. The block's loss ignores those pixels.
Pixels no point covers (sky, gaps in a sparse map) stay in the loss.
"""

from __future__ import annotations

import numpy as np

from ..gaussians.camera import Camera


def point_spacing(xyz: np.ndarray, sample: int = 4000, seed: int = 0) -> float:
    """Median distance of a point to its nearest neighbour (a random sample
    of at most ``sample`` points is queried against all of them)."""
    from scipy.spatial import cKDTree

    xyz = np.asarray(xyz, np.float64)
    if len(xyz) < 2:
        return 0.0
    rng = np.random.default_rng(seed)
    q = xyz if len(xyz) <= sample else xyz[rng.choice(len(xyz), sample, replace=False)]
    d, _ = cKDTree(xyz).query(q, k=2)
    return float(np.median(d[:, 1]))


def foreign_pixel_mask(camera: Camera, xyz: np.ndarray, own: np.ndarray, radius: float,
                       max_radius_px: int = 6, close_px: int = 2) -> np.ndarray:
    """(H, W) bool: pixels whose nearest point (each point a square splat of
    world half-size ``radius``, 1..``max_radius_px`` pixels) is not ``own``,
    then closed morphologically over ``close_px`` pixels (distant foreign
    surfaces are sampled more sparsely than the splats cover).
    ``xyz`` (N, 3) world points, ``own`` (N,) bool: the point belongs to the
    block's expanded region."""
    h, w = camera.height, camera.width
    c2w = np.asarray(camera.cam_to_world, np.float64)
    p = (np.asarray(xyz, np.float64) - c2w[:3, 3]) @ c2w[:3, :3]  # world -> camera (OpenCV)
    z = p[:, 2]
    front = z > 1e-6
    p, z, own = p[front], z[front], np.asarray(own, bool)[front]
    u = camera.fx * p[:, 0] / z + camera.cx
    v = camera.fy * p[:, 1] / z + camera.cy
    r_px = np.clip(np.rint(camera.fx * radius / z), 1, max_radius_px).astype(np.int64)
    pix, depth, owner = [], [], []
    for r in np.unique(r_px):
        sel = r_px == r
        ui, vi = np.floor(u[sel]).astype(np.int64), np.floor(v[sel]).astype(np.int64)
        for dy in range(-r, r + 1):
            for dx in range(-r, r + 1):
                uu, vv = ui + dx, vi + dy
                ok = (uu >= 0) & (uu < w) & (vv >= 0) & (vv < h)
                pix.append(vv[ok] * w + uu[ok])
                depth.append(z[sel][ok])
                owner.append(own[sel][ok])
    foreign = np.zeros(h * w, bool)
    if pix:
        pix_a, depth_a, owner_a = np.concatenate(pix), np.concatenate(depth), np.concatenate(owner)
        order = np.lexsort((depth_a, pix_a))  # by pixel, nearest first
        first = np.unique(pix_a[order], return_index=True)[1]
        nearest = order[first]
        foreign[pix_a[nearest]] = ~owner_a[nearest]
    foreign = foreign.reshape(h, w)
    if close_px > 0:
        import cv2

        k = np.ones((2 * close_px + 1, 2 * close_px + 1), np.uint8)
        foreign = cv2.morphologyEx(foreign.astype(np.uint8), cv2.MORPH_CLOSE, k) > 0
    return foreign
