"""Synthetic city: a procedural town written as a real COLMAP dataset.

Folder layout written by :func:`generate_city` (documented in docs/datasets.md):

    <out>/images/view_0000.png ...        RGB captures (day palette)
    <out>/sparse/0/{cameras,images,points3D,rigs,frames}.bin   COLMAP model
                                           (``.txt`` with model_format="txt")
    <out>/semantics/view_0000.png         uint8 KITTI-360 label ids
    <out>/depths/view_0000.npy            float32 camera z-depth (m), 0 = sky
    <out>/styles/<style>/images/ref_00.png        style reference renders
    <out>/styles/<style>/semantics/ref_00.png     their label maps
    <out>/styles/<style>/test_views/view_0008.png palette-swapped test views
    <out>/scene.json                      generator facts: true cameras, split,
                                          bounds, styles, label ids

World frame: metres, +Z up, ground plane z = 0, town centred on the origin,
so a 2 x 2 block partition on x/y splits it along its two main roads.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

import numpy as np

from fpgs_flow.data import labels as L
from .files import sample_tracks, start_dataset, write_colmap_model, write_view
from .palettes import DAY, STYLE_NAMES, get_palette
from .views import TrueCamera, look_at, pinhole, render_view
from .world import WALL, World, WorldBuilder

SCENE_FORMAT_VERSION = 1
TEST_EVERY = 8


@dataclass(frozen=True)
class CitySize:
    name: str
    half_extent: float  # town spans [-h, h]^2
    road_positions: tuple[float, ...]  # road centre lines (same on both axes)
    width: int
    height: int
    n_orbit: int  # elevated views on a circle
    n_street: int  # street-level views per road arm
    orbit_radius: float
    orbit_height: float
    max_building_height: float
    supersample: int
    points_per_image: int
    n_references: int
    #: orbit rings per axis (an n x n grid of rings of radius orbit_radius);
    #: 0: one ring, or one per quadrant (radius orbit_radius / 2.2) with several roads
    ring_grid: int = 0

    @property
    def area(self) -> float:
        """Ground area of the town in m^2 (its square of side 2 * half_extent)."""
        return (2.0 * self.half_extent) ** 2


SIZES: dict[str, CitySize] = {
    "tiny": CitySize("tiny", 22.0, (0.0,), 80, 60, 8, 2, 34.0, 20.0, 12.0, 1, 150, 1),
    "small": CitySize("small", 26.0, (0.0,), 192, 144, 24, 10, 38.0, 22.0, 16.0, 2, 400, 3),
    "medium": CitySize("medium", 60.0, (-34.0, 0.0, 34.0), 384, 288, 96, 16, 80.0, 40.0, 28.0, 1, 4000, 4),
    # 248 m square (4.3x medium), 7 roads per axis; 3 x 3 orbit rings of 32 views
    # + 28 street traversals (7 roads x 2 axes x 2 directions) of 12 views = 624 views
    "large": CitySize("large", 124.0, (-102.0, -68.0, -34.0, 0.0, 34.0, 68.0, 102.0), 384, 288, 288, 12,
                      44.0, 42.0, 28.0, 1, 2000, 4, ring_grid=3),
}

ROAD_HALF = 3.5
SIDEWALK = 2.5
HFOV_DEG = 70.0
STREET_CAMERA_OFFSET = 0.9  # metres from the road centre line


@dataclass
class CityResult:
    """What :func:`generate_city` wrote, with the true cameras."""

    root: Path
    size: str
    seed: int
    cameras: list[TrueCamera]
    test_names: list[str]
    points_xyz: np.ndarray  # (P,3) sparse points in the COLMAP model
    points_rgb: np.ndarray  # (P,3) uint8
    track_lengths: np.ndarray  # (P,)
    styles: dict[str, dict[str, list[str]]] = field(default_factory=dict)
    bounds: tuple[float, float, float, float] = (0.0, 0.0, 0.0, 0.0)


# --------------------------------------------------------------------------
# World layout.

def build_city_world(size: CitySize, seed: int) -> World:
    rng = np.random.default_rng(seed)
    b = WorldBuilder(seed)
    h = size.half_extent
    band = ROAD_HALF + SIDEWALK
    for r in size.road_positions:
        b.roads.append((-h - 12, r - ROAD_HALF, h + 12, r + ROAD_HALF))  # along x
        b.roads.append((r - ROAD_HALF, -h - 12, r + ROAD_HALF, h + 12))  # along y
        b.sidewalks.append((-h - 12, r - band, h + 12, r + band))
        b.sidewalks.append((r - band, -h - 12, r + band, h + 12))

    # Cells between road bands, each filled with lots.
    edges = [-h] + [e for r in size.road_positions for e in (r - band, r + band)] + [h]
    spans = [(edges[i], edges[i + 1]) for i in range(0, len(edges), 2)]
    n_colors = 5
    for x0, x1 in spans:
        for y0, y1 in spans:
            _fill_cell(b, rng, x0 + 1.0, x1 - 1.0, y0 + 1.0, y1 - 1.0, size.max_building_height, n_colors)

    # Trees along the sidewalks and parked cars along the curbs, away from crossings.
    for r in size.road_positions:
        for axis in (0, 1):
            for side in (-1.0, 1.0):
                s = -h + 2.0
                while s < h - 2.0:
                    if all(abs(s - q) > band + 2.0 for q in size.road_positions):
                        off = r + side * (ROAD_HALF + SIDEWALK * 0.6)
                        x, y = (s, off) if axis == 0 else (off, s)
                        b.tree(x, y, float(rng.uniform(2.6, 3.6)), float(rng.uniform(1.3, 1.9)))
                    s += float(rng.uniform(7.0, 10.0))
                s = -h + 3.0
                while s < h - 3.0:
                    if all(abs(s - q) > band + 3.0 for q in size.road_positions) and rng.random() < 0.55:
                        off = r + side * (ROAD_HALF - 1.1)
                        x, y = (s, off) if axis == 0 else (off, s)
                        yaw = (0.0 if side > 0 else np.pi) if axis == 0 else (np.pi / 2 if side < 0 else -np.pi / 2)
                        b.car(x, y, yaw, int(rng.integers(0, 5)))
                    s += float(rng.uniform(6.0, 9.0))

    # Buildings closing the road ends, so street views end on facades.
    for r in size.road_positions:
        for end in (-1.0, 1.0):
            hgt = float(rng.uniform(8.0, size.max_building_height))
            c = end * (h + 5.0)
            b.box((c, r, hgt / 2), (3.5, band + 3.0, hgt / 2), material=WALL, label=L.BUILDING, color=int(rng.integers(0, n_colors)))
            b.box((r, c, hgt / 2), (band + 3.0, 3.5, hgt / 2), material=WALL, label=L.BUILDING, color=int(rng.integers(0, n_colors)))
    return b.build()


def _fill_cell(b: WorldBuilder, rng, x0, x1, y0, y1, max_h, n_colors) -> None:
    nx = max(1, int((x1 - x0) // 9.0))
    ny = max(1, int((y1 - y0) // 9.0))
    lx, ly = (x1 - x0) / nx, (y1 - y0) / ny
    for i in range(nx):
        for j in range(ny):
            cx0, cy0 = x0 + i * lx, y0 + j * ly
            if rng.random() < 0.15:  # a small park
                for _ in range(2):
                    b.tree(float(rng.uniform(cx0 + 1.5, cx0 + lx - 1.5)), float(rng.uniform(cy0 + 1.5, cy0 + ly - 1.5)), float(rng.uniform(2.8, 4.0)), float(rng.uniform(1.5, 2.2)))
                continue
            mx, my = rng.uniform(0.3, 1.2, size=2)
            hgt = float(rng.uniform(6.0, max_h))
            hx, hy = (lx - 2 * mx) / 2, (ly - 2 * my) / 2
            b.box((cx0 + lx / 2, cy0 + ly / 2, hgt / 2), (hx, hy, hgt / 2), material=WALL, label=L.BUILDING, color=int(rng.integers(0, n_colors)))


# --------------------------------------------------------------------------
# Cameras.

def city_cameras(size: CitySize, seed: int) -> list[TrueCamera]:
    """Elevated orbit plus street-level runs along every road arm, ordered by
    trajectory so that every TEST_EVERY-th view lies between training views."""
    rng = np.random.default_rng(seed + 1000)
    fx, fy, cx, cy = pinhole(size.width, size.height, HFOV_DEG)
    poses: list[np.ndarray] = []
    centres, radius = orbit_rings(size)
    per_ring = size.n_orbit // len(centres)
    for ox, oy in centres:
        phase = float(rng.uniform(0, 2 * np.pi))
        for k in range(per_ring):
            a = phase + 2 * np.pi * k / per_ring
            hgt = size.orbit_height * (1.0 + 0.15 * np.sin(3 * a))
            eye = (ox + radius * np.cos(a), oy + radius * np.sin(a), hgt)
            poses.append(look_at(eye, (ox, oy, 2.0)))
    h = size.half_extent
    for r in size.road_positions:
        for axis in (0, 1):
            for direction in (1.0, -1.0):
                # Drive outwards from the crossing, looking ahead and swinging
                # the view left and right to see the facades.
                start = direction * 2.0
                for k in range(size.n_street):
                    s = start + direction * (h - 6.0) * k / max(1, size.n_street - 1)
                    # Just right of the centre line: clear of the cars parked at the curb.
                    lane = r - direction * STREET_CAMERA_OFFSET if axis == 0 else r + direction * STREET_CAMERA_OFFSET
                    eye = np.array([s, lane, 2.2]) if axis == 0 else np.array([lane, s, 2.2])
                    fwd = np.array([direction, 0.0, 0.0]) if axis == 0 else np.array([0.0, direction, 0.0])
                    lat = np.array([-fwd[1], fwd[0], 0.0])
                    swing = 0.6 * np.sin(np.pi * k / 3.0)
                    target = eye + 10.0 * fwd + 10.0 * swing * lat + np.array([0.0, 0.0, 0.6])
                    poses.append(look_at(eye, target))
    return [
        TrueCamera(f"view_{i:04d}.png", size.width, size.height, fx, fy, cx, cy, m, frame_index=i)
        for i, m in enumerate(poses)
    ]


def orbit_rings(size: CitySize) -> tuple[list[tuple[float, float]], float]:
    """Centres (x, y) of the elevated orbit rings and their radius: one ring
    for a one-road town, one per quadrant for the medium town, an n x n grid
    of rings over the town for ``ring_grid`` n."""
    h = size.half_extent
    if size.ring_grid:
        c = [-h + h * (2 * i + 1) / size.ring_grid for i in range(size.ring_grid)]
        return [(x, y) for x in c for y in c], size.orbit_radius
    if len(size.road_positions) == 1:
        return [(0.0, 0.0)], size.orbit_radius
    return [(x, y) for x in (-h / 2, h / 2) for y in (-h / 2, h / 2)], size.orbit_radius / 2.2


def reference_cameras(size: CitySize, seed: int) -> list[TrueCamera]:
    """Novel viewpoints for style references (not among the captures)."""
    rng = np.random.default_rng(seed + 2000)
    fx, fy, cx, cy = pinhole(size.width, size.height, HFOV_DEG)
    cams = []
    for k in range(size.n_references):
        a = float(rng.uniform(0, 2 * np.pi))
        if k % 3 == 2:  # a street-level reference
            eye = (size.road_positions[0] + 1.5, -size.half_extent * 0.6, 2.0)
            m = look_at(eye, (eye[0] + 6.0 * np.sin(a), eye[1] + 10.0, 3.0))
        else:
            rad = size.orbit_radius * float(rng.uniform(0.7, 1.1))
            eye = (rad * np.cos(a), rad * np.sin(a), size.orbit_height * float(rng.uniform(0.6, 1.3)))
            m = look_at(eye, (0.0, 0.0, 3.0))
        cams.append(TrueCamera(f"ref_{k:02d}.png", size.width, size.height, fx, fy, cx, cy, m, frame_index=k))
    return cams


def generate_city(
    out_dir: str | Path,
    size: str = "tiny",
    seed: int = 0,
    *,
    model_format: str = "bin",
    styles: tuple[str, ...] = STYLE_NAMES,
    progress: Callable[[float, str], None] | None = None,
) -> CityResult:
    """Render the synthetic town and write it as a COLMAP dataset into
    ``out_dir`` (see the module docstring for the layout). Deterministic in
    (size, seed)."""
    spec, root, report = start_dataset(out_dir, size, SIZES, "city", progress)
    world = build_city_world(spec, seed)
    cameras = city_cameras(spec, seed)
    refs = reference_cameras(spec, seed)
    n_total = len(cameras) + len(styles) * (len(refs) + len(cameras[::TEST_EVERY]))
    done = 0

    images, labels_, depths = [], [], []
    for cam in cameras:
        view = render_view(world, DAY, cam, ss=spec.supersample)
        stem = Path(cam.name).stem
        write_view(root, f"images/{cam.name}", f"semantics/{stem}.png", view, f"depths/{stem}.npy")
        images.append(view.rgb)
        labels_.append(view.label)
        depths.append(view.depth)
        done += 1
        report(done / n_total, f"rendered {cam.name}")

    tracks = sample_tracks(cameras, depths, images, labels_, spec.points_per_image, seed)
    write_colmap_model(root / "sparse" / "0", cameras, tracks, model_format)
    report(len(cameras) / n_total, f"wrote COLMAP model with {len(tracks.xyz)} points")

    test_cams = cameras[::TEST_EVERY]
    style_files: dict[str, dict[str, list[str]]] = {}
    for style in styles:
        pal = get_palette(style)
        files = {"references": [], "reference_semantics": [], "test_views": []}
        for cam in refs:
            view = render_view(world, pal, cam, ss=spec.supersample)
            rel_i, rel_s = f"styles/{style}/images/{cam.name}", f"styles/{style}/semantics/{cam.name}"
            write_view(root, rel_i, rel_s, view)
            files["references"].append(rel_i)
            files["reference_semantics"].append(rel_s)
            done += 1
            report(done / n_total, f"{style} reference {cam.name}")
        for cam in test_cams:
            view = render_view(world, pal, cam, ss=spec.supersample)
            rel = f"styles/{style}/test_views/{cam.name}"
            write_view(root, rel, None, view)
            files["test_views"].append(rel)
            done += 1
            report(done / n_total, f"{style} test view {cam.name}")
        style_files[style] = files

    h = spec.half_extent
    bounds = (-h, -h, h, h)
    scene = {
        "generator": "fpgs_flow.samples.city",
        "format_version": SCENE_FORMAT_VERSION,
        "kind": "city",
        "size": size,
        "seed": seed,
        "world_up": [0.0, 0.0, 1.0],
        "bounds_xy": list(bounds),
        "test_every": TEST_EVERY,
        "test_images": [c.name for c in test_cams],
        "palette": DAY.name,
        "sky_label": L.SKY,
        "sky_color_horizon": list(DAY.sky_horizon),
        "sky_color_zenith": list(DAY.sky_zenith),
        "depth_format": "npy float32, camera z-depth in metres, 0 where sky",
        "semantic_format": "png uint8, KITTI-360 label ids",
        "n_points3D": int(len(tracks.xyz)),
        "cameras": [c.to_dict() for c in cameras],
        "reference_cameras": [c.to_dict() for c in refs],
        "styles": style_files,
    }
    (root / "scene.json").write_text(json.dumps(scene, indent=1))
    return CityResult(
        root=root,
        size=size,
        seed=seed,
        cameras=cameras,
        test_names=[c.name for c in test_cams],
        points_xyz=tracks.xyz,
        points_rgb=tracks.rgb,
        track_lengths=tracks.lengths,
        styles=style_files,
        bounds=bounds,
    )
