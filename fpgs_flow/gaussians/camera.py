"""Pinhole camera in OpenCV axes (+X right, +Y down, +Z forward).

Pixel convention (as COLMAP and gsplat): the centre of pixel (u, v) is at
image coordinates (u + 0.5, v + 0.5), and a camera-space point projects to
(fx * x / z + cx, fy * y / z + cy).
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field, replace
from typing import Any

import numpy as np

from fpgs_flow.errors import UserInputError


def rigid_inverse(m: np.ndarray) -> np.ndarray:
    """The inverse of a 4x4 rigid transform (rotation transposed, no general inverse)."""
    out = np.eye(4)
    r = m[:3, :3]
    out[:3, :3] = r.T
    out[:3, 3] = -r.T @ m[:3, 3]
    return out


@dataclass
class Camera:
    width: int
    height: int
    fx: float
    fy: float
    cx: float
    cy: float
    #: 4x4 camera-to-world, float64, OpenCV axes.
    cam_to_world: np.ndarray = field(default_factory=lambda: np.eye(4))
    frame_index: int | None = None
    timestamp: float | None = None
    frame_id: str | None = None

    def __post_init__(self) -> None:
        m = np.asarray(self.cam_to_world, dtype=np.float64)
        if m.shape == (16,):
            m = m.reshape(4, 4)
        if m.shape != (4, 4):
            raise UserInputError(f"cam_to_world must be 4x4 (or 16 values), got shape {m.shape}")
        if not np.all(np.isfinite(m)):
            raise UserInputError("cam_to_world has non-finite values")
        self.cam_to_world = m
        self.width, self.height = int(self.width), int(self.height)
        if self.width <= 0 or self.height <= 0:
            raise UserInputError(f"camera size must be positive, got {self.width}x{self.height}")

    @classmethod
    def from_row(cls, row: Mapping[str, Any]) -> Camera:
        """Build from one frames.parquet row (a dict of its columns)."""
        missing = [k for k in ("width", "height", "fx", "fy", "cx", "cy", "cam_to_world") if row.get(k) is None]
        if missing:
            raise UserInputError(f"frame {row.get('frame_id', '?')}: missing camera field(s) {', '.join(missing)}")
        c2w = np.asarray(list(row["cam_to_world"]), dtype=np.float64)
        if c2w.size != 16:
            raise UserInputError(f"frame {row.get('frame_id', '?')}: cam_to_world has {c2w.size} values, expected 16")
        fi = row.get("frame_index")
        ts = row.get("timestamp")
        return cls(
            width=int(row["width"]), height=int(row["height"]),
            fx=float(row["fx"]), fy=float(row["fy"]), cx=float(row["cx"]), cy=float(row["cy"]),
            cam_to_world=c2w.reshape(4, 4),
            frame_index=None if fi is None else int(fi),
            timestamp=None if ts is None or (isinstance(ts, float) and np.isnan(ts)) else float(ts),
            frame_id=None if row.get("frame_id") is None else str(row["frame_id"]),
        )

    @property
    def world_to_cam(self) -> np.ndarray:
        """4x4 world-to-camera (rigid inverse of cam_to_world)."""
        return rigid_inverse(self.cam_to_world)

    @property
    def K(self) -> np.ndarray:
        return np.array([[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]])

    @property
    def center(self) -> np.ndarray:
        return self.cam_to_world[:3, 3].copy()

    def scaled(self, factor: float) -> Camera:
        """The same camera at ``factor`` times the resolution (e.g. 0.5)."""
        w = max(1, int(round(self.width * factor)))
        h = max(1, int(round(self.height * factor)))
        sx, sy = w / self.width, h / self.height
        return replace(self, width=w, height=h, fx=self.fx * sx, fy=self.fy * sy, cx=self.cx * sx, cy=self.cy * sy,
                       cam_to_world=self.cam_to_world.copy())

    @classmethod
    def look_at(cls, eye: Sequence[float], target: Sequence[float], up: Sequence[float] = (0.0, -1.0, 0.0),
                width: int = 64, height: int = 48, fov_x_deg: float = 60.0) -> Camera:
        """A camera at ``eye`` looking at ``target`` (``up`` is world -Y by
        default, matching OpenCV's +Y down). Handy for tests and previews."""
        eye_a, tgt = np.asarray(eye, float), np.asarray(target, float)
        z = tgt - eye_a
        z /= np.linalg.norm(z)
        x = np.cross(-np.asarray(up, float), z)
        if np.linalg.norm(x) < 1e-9:
            raise ValueError("look_at: up is parallel to the viewing direction")
        x /= np.linalg.norm(x)
        y = np.cross(z, x)
        c2w = np.eye(4)
        c2w[:3, 0], c2w[:3, 1], c2w[:3, 2], c2w[:3, 3] = x, y, z, eye_a
        fx = 0.5 * width / np.tan(np.deg2rad(fov_x_deg) / 2)
        return cls(width, height, fx, fx, width / 2, height / 2, c2w)
