"""fpgs-flow cameras <-> viser's.

Both use OpenCV axes for a camera (+X right, +Y down, +Z forward): viser's
``wxyz``/``position`` are the rotation and centre of camera-to-world, as a
:class:`fpgs_flow.gaussians.camera.Camera`'s ``cam_to_world``. viser's
``fov`` is vertical and its principal point is the image centre; its
client camera orbits around a look-at point with an up direction, so
moving the client to a camera sets those three.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from fpgs_flow.gaussians.camera import Camera
from fpgs_flow.gaussians.importers import rotation_to_quat


def rotation_of(wxyz) -> np.ndarray:
    from scipy.spatial.transform import Rotation

    w, x, y, z = np.asarray(wxyz, np.float64)
    return Rotation.from_quat([x, y, z, w]).as_matrix()


@dataclass(frozen=True)
class ViewerPose:
    """A camera as viser takes it."""

    wxyz: np.ndarray
    position: np.ndarray
    fov: float  # vertical, radians
    aspect: float  # width / height

    @classmethod
    def of(cls, camera: Camera) -> ViewerPose:
        c2w = camera.cam_to_world
        fov = 2.0 * math.atan(0.5 * camera.height / camera.fy)
        return cls(rotation_to_quat(c2w[:3, :3]), c2w[:3, 3].copy(), fov, camera.width / camera.height)

    def camera(self, width: int, height: int) -> Camera:
        """The pinhole camera viser renders at ``width`` x ``height``: this
        pose, the vertical fov, square pixels, the centre as principal point."""
        f = 0.5 * height / math.tan(0.5 * self.fov)
        c2w = np.eye(4)
        c2w[:3, :3], c2w[:3, 3] = rotation_of(self.wxyz), self.position
        return Camera(width, height, f, f, width / 2.0, height / 2.0, c2w)


def move_client(client, pose: ViewerPose, look_distance: float = 1.0) -> None:
    """Put a connected viser client's camera at ``pose`` (the bookmark action)."""
    r = rotation_of(pose.wxyz)
    with client.atomic():
        client.camera.position = pose.position
        client.camera.look_at = pose.position + r[:, 2] * look_distance
        client.camera.up_direction = -r[:, 1]
        client.camera.fov = pose.fov


def client_pose(client) -> ViewerPose:
    """Where a client's camera is now."""
    cam = client.camera
    return ViewerPose(np.asarray(cam.wxyz, np.float64), np.asarray(cam.position, np.float64), float(cam.fov),
                      float(cam.aspect))


def block_boxes(layout) -> list:
    """(block, centre, wxyz, dimensions) of each block's core, in world
    space (outer sides, unbounded in the layout, end at the expanded region)."""
    from fpgs_flow.gaussians.importers import rotation_to_quat

    if layout is None:
        return []
    f = layout.frame
    rot = np.stack([f.u, f.v, f.up], axis=1)  # ground axes as columns
    out = []
    for b in layout.blocks:
        lo = np.where(np.isfinite(b.core_min), b.core_min, b.expanded_min)
        hi = np.where(np.isfinite(b.core_max), b.core_max, b.expanded_max)
        h0, h1 = b.height_range
        mid = np.array([(lo[0] + hi[0]) / 2, (lo[1] + hi[1]) / 2, (h0 + h1) / 2])
        dims = (float(hi[0] - lo[0]), float(hi[1] - lo[1]), float(max(h1 - h0, 1e-3)))
        out.append((b, f.origin + rot @ mid, rotation_to_quat(rot), dims))
    return out
