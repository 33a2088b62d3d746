"""Pinhole cameras of the synthetic worlds and rendering of one view."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from fpgs_flow.gaussians.camera import rigid_inverse

from .palettes import Palette
from .shading import shade
from .world import World


@dataclass
class TrueCamera:
    """The generator's ground-truth camera (OpenCV axes: +X right, +Y down,
    +Z forward; pixel centres at +0.5 as in COLMAP)."""

    name: str
    width: int
    height: int
    fx: float
    fy: float
    cx: float
    cy: float
    cam_to_world: np.ndarray  # (4,4) float64
    frame_index: int = 0

    @property
    def K(self) -> np.ndarray:
        return np.array([[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]])

    @property
    def world_to_cam(self) -> np.ndarray:
        return rigid_inverse(self.cam_to_world)

    def to_dict(self) -> dict:
        return {
            "name": self.name,
            "width": self.width,
            "height": self.height,
            "fx": self.fx,
            "fy": self.fy,
            "cx": self.cx,
            "cy": self.cy,
            "cam_to_world": self.cam_to_world.reshape(-1).tolist(),
            "frame_index": self.frame_index,
        }


def look_at(eye, target, up=(0.0, 0.0, 1.0)) -> np.ndarray:
    """Camera-to-world (OpenCV axes) of a camera at ``eye`` looking at ``target``."""
    eye = np.asarray(eye, float)
    z = np.asarray(target, float) - eye
    z /= np.linalg.norm(z)
    x = np.cross(z, np.asarray(up, float))
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    m = np.eye(4)
    m[:3, 0], m[:3, 1], m[:3, 2], m[:3, 3] = x, y, z, eye
    return m


def pinhole(width: int, height: int, hfov_deg: float) -> tuple[float, float, float, float]:
    fx = width / (2.0 * np.tan(np.radians(hfov_deg) / 2.0))
    return fx, fx, width / 2.0, height / 2.0


def camera_rays(cam: TrueCamera, ss: int = 1) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """World rays of an ``ss`` x ``ss`` supersampled grid, row-major over
    (H*ss, W*ss). Returns origins, unit directions and, per ray, the factor
    that turns a distance along the ray into camera z-depth."""
    offs = (np.arange(ss) + 0.5) / ss
    u = (np.arange(cam.width)[:, None] + offs[None]).reshape(-1)
    v = (np.arange(cam.height)[:, None] + offs[None]).reshape(-1)
    uu, vv = np.meshgrid(u, v)
    dc = np.stack([(uu - cam.cx) / cam.fx, (vv - cam.cy) / cam.fy, np.ones_like(uu)], axis=-1).reshape(-1, 3)
    norm = np.linalg.norm(dc, axis=1)
    dc = dc / norm[:, None]
    r = cam.cam_to_world[:3, :3]
    d = dc @ r.T
    o = np.broadcast_to(cam.cam_to_world[:3, 3], d.shape).copy()
    return o, d, dc[:, 2]


@dataclass
class RenderedView:
    rgb: np.ndarray  # (H,W,3) uint8
    label: np.ndarray  # (H,W) uint8, KITTI-360 label ids
    depth: np.ndarray  # (H,W) float32 camera z-depth in metres, 0 = sky
    instance: np.ndarray  # (H,W) int32, -1 = static


def render_view(world: World, palette: Palette, cam: TrueCamera, ss: int = 2) -> RenderedView:
    """Colour by ``ss``^2 supersampling (anti-aliased edges); labels, depth and
    instances from the pixel-centre ray."""
    h, w = cam.height, cam.width
    if ss == 1:
        o, d, zf = camera_rays(cam, 1)
        rgb, surf, hits = shade(world, palette, o, d)
        rgb_img = rgb.reshape(h, w, 3)
    else:
        o, d, _ = camera_rays(cam, ss)
        rgb, _, _ = shade(world, palette, o, d)
        rgb_img = rgb.reshape(h, ss, w, ss, 3).mean(axis=(1, 3))
        o, d, zf = camera_rays(cam, 1)
        from .raycast import intersect
        from .shading import surface

        hits = intersect(world, o, d)
        surf = surface(world, palette, o, d, hits)
    depth = np.where(np.isfinite(hits.t), hits.t * zf, 0.0).reshape(h, w).astype(np.float32)
    return RenderedView(
        rgb=np.round(rgb_img * 255.0).astype(np.uint8),
        label=surf.label.reshape(h, w).astype(np.uint8),
        depth=depth,
        instance=surf.instance.reshape(h, w).astype(np.int32),
    )
