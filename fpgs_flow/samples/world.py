"""Scene description of the synthetic worlds: an infinite ground plane
(z = 0, world +Z up) whose surface type comes from axis-aligned road /
sidewalk rectangles, oriented boxes (buildings, car bodies and cabins, tree
trunks) and spheres (tree canopies). Rendered by :mod:`.shading` through the
ray caster of :mod:`.raycast`."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from fpgs_flow.data import labels as L

# Box / sphere materials.
WALL, CAR_BODY, GLASS, TRUNK, CANOPY, POLE = 0, 1, 2, 3, 4, 5
# Ground surface types (derived from the layout, not stored per primitive).
G_ROAD, G_SIDEWALK, G_TERRAIN = 0, 1, 2


@dataclass
class World:
    """Geometry of a synthetic world (metres, world +Z up)."""

    #: Oriented boxes: centre (M,3), half extents (M,3), rotation local->world (M,3,3).
    box_center: np.ndarray
    box_half: np.ndarray
    box_rot: np.ndarray
    box_material: np.ndarray  # (M,) int
    box_label: np.ndarray  # (M,) int, KITTI-360 label id
    box_instance: np.ndarray  # (M,) int, -1 for static stuff
    box_color: np.ndarray  # (M,) int, index into the palette's colour list
    sphere_center: np.ndarray  # (S,3)
    sphere_radius: np.ndarray  # (S,)
    sphere_label: np.ndarray  # (S,)
    #: Ground layout rectangles (x0, y0, x1, y1); road rects along x have
    #: their lane marking along x (and likewise along y).
    road_rects: np.ndarray  # (R,4)
    sidewalk_rects: np.ndarray  # (K,4)
    seed: int = 0
    #: Sun direction (unit, pointing towards the sun), shared by all palettes
    #: so that a palette swap keeps the shadows.
    sun_dir: np.ndarray = field(default_factory=lambda: np.array([0.45, 0.3, 0.84]))

    @property
    def n_boxes(self) -> int:
        return len(self.box_center)

    def with_boxes(self, center, half, rot, material, label, instance, color) -> "World":
        """A copy with extra boxes appended (used for per-frame moving cars)."""
        return World(
            np.concatenate([self.box_center, np.asarray(center, float).reshape(-1, 3)]),
            np.concatenate([self.box_half, np.asarray(half, float).reshape(-1, 3)]),
            np.concatenate([self.box_rot, np.asarray(rot, float).reshape(-1, 3, 3)]),
            np.concatenate([self.box_material, np.asarray(material, int).reshape(-1)]),
            np.concatenate([self.box_label, np.asarray(label, int).reshape(-1)]),
            np.concatenate([self.box_instance, np.asarray(instance, int).reshape(-1)]),
            np.concatenate([self.box_color, np.asarray(color, int).reshape(-1)]),
            self.sphere_center,
            self.sphere_radius,
            self.sphere_label,
            self.road_rects,
            self.sidewalk_rects,
            self.seed,
            self.sun_dir,
        )


class WorldBuilder:
    """Accumulates primitives, then freezes them into a :class:`World`."""

    def __init__(self, seed: int) -> None:
        self.seed = seed
        self.boxes: list[tuple] = []
        self.spheres: list[tuple] = []
        self.roads: list[tuple] = []
        self.sidewalks: list[tuple] = []

    def box(self, center, half, yaw: float = 0.0, *, material: int, label: int, instance: int = -1, color: int = 0) -> None:
        self.boxes.append((np.asarray(center, float), np.asarray(half, float), yaw_matrix(yaw), material, label, instance, color))

    def sphere(self, center, radius: float, label: int = L.VEGETATION) -> None:
        self.spheres.append((np.asarray(center, float), float(radius), label))

    def tree(self, x: float, y: float, height: float, radius: float) -> None:
        self.box((x, y, height / 2), (0.15, 0.15, height / 2), material=TRUNK, label=L.VEGETATION)
        self.sphere((x, y, height + radius * 0.6), radius)

    def car(self, x: float, y: float, yaw: float, color: int, instance: int = -1) -> None:
        for c, h, m in car_parts(np.array([x, y, 0.0]), yaw):
            self.box(c, h, yaw, material=m, label=L.CAR, instance=instance, color=color)

    def build(self, sun_dir=None) -> World:
        b = self.boxes
        s = self.spheres
        world = World(
            box_center=np.array([x[0] for x in b]).reshape(-1, 3),
            box_half=np.array([x[1] for x in b]).reshape(-1, 3),
            box_rot=np.array([x[2] for x in b]).reshape(-1, 3, 3),
            box_material=np.array([x[3] for x in b], dtype=np.int64),
            box_label=np.array([x[4] for x in b], dtype=np.int64),
            box_instance=np.array([x[5] for x in b], dtype=np.int64),
            box_color=np.array([x[6] for x in b], dtype=np.int64),
            sphere_center=np.array([x[0] for x in s]).reshape(-1, 3),
            sphere_radius=np.array([x[1] for x in s], dtype=float),
            sphere_label=np.array([x[2] for x in s], dtype=np.int64),
            road_rects=np.array(self.roads, dtype=float).reshape(-1, 4),
            sidewalk_rects=np.array(self.sidewalks, dtype=float).reshape(-1, 4),
            seed=self.seed,
        )
        if sun_dir is not None:
            world.sun_dir = np.asarray(sun_dir, float) / np.linalg.norm(sun_dir)
        return world


#: Car dimensions (KITTI-style box: length along local +X, width Y, height Z).
CAR_LENGTH, CAR_WIDTH, CAR_HEIGHT = 4.2, 1.8, 1.5


def car_parts(base: np.ndarray, yaw: float) -> list[tuple[np.ndarray, np.ndarray, int]]:
    """Body and glass cabin boxes of a car standing at ``base`` (ground point)."""
    r = yaw_matrix(yaw)
    body_h = 0.95
    parts = [
        (np.array([0.0, 0.0, 0.25 + (body_h - 0.25) / 2]), np.array([CAR_LENGTH / 2, CAR_WIDTH / 2, (body_h - 0.25) / 2]), CAR_BODY),
        (np.array([-0.2, 0.0, body_h + (CAR_HEIGHT - body_h) / 2]), np.array([1.1, CAR_WIDTH / 2 - 0.1, (CAR_HEIGHT - body_h) / 2]), GLASS),
        # Wheels as dark boxes under the body, so the body floats on something.
        (np.array([0.0, 0.0, 0.13]), np.array([CAR_LENGTH / 2 - 0.5, CAR_WIDTH / 2 - 0.05, 0.13]), GLASS),
    ]
    return [(base + r @ c, h, m) for c, h, m in parts]


def yaw_matrix(yaw: float) -> np.ndarray:
    c, s = np.cos(yaw), np.sin(yaw)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
