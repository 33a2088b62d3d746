"""Synthetic 4D drive written in the official KITTI-360 layout.

A forward-moving stereo rig (rectified cameras 00 and 01) drives along a
straight street (world +X, +Z up) lined with buildings, trees and parked
cars, while moving cars (one ahead in the ego lane, drifting across lanes,
one oncoming, more for larger sizes) are annotated per frame in
``data_3d_bboxes``. Layout written by :func:`generate_drive`:

    calibration/perspective.txt          P_rect_0x, R_rect_0x, S_rect_0x (+ K/D/R/T/S)
    calibration/calib_cam_to_pose.txt    image_00..image_03 (3x4, camera -> IMU)
    data_poses/<seq>/poses.txt           frame + 12 (IMU -> world, 3x4)
    data_poses/<seq>/cam0_to_world.txt   frame + 16 (rectified camera 0 -> world)
    data_2d_raw/<seq>/image_0{0,1}/data_rect/%010d.png (+ timestamps.txt, 10 Hz)
    data_2d_semantics/train/<seq>/image_0{0,1}/semantic/%010d.png   uint8 label ids
    data_2d_semantics/train/<seq>/image_0{0,1}/instance/%010d.png   uint16 id*1000+inst
    data_3d_bboxes/train/<seq>.xml, data_3d_bboxes/train_full/<seq>.xml
    data_3d_semantics/train/<seq>/static/<start>_<end>.ply   static points (x y z red green blue semantic instance visible)
    data_3d_semantics/train/<seq>/dynamic/<start>_<end>.ply  moving-car points (the same + timestamp), training frames only
    depths/<seq>/image_0{0,1}/%010d.npy  float32 z-depth (m), 0 = sky (evaluation only)
    styles/<style>/images/ref_00.png, semantics/ref_00.png   style references
    styles/<style>/test_views/image_0x/%010d.png   palette-swapped test frames
    drive.json                           generator facts: true cameras, boxes, frames

Sizes with a ``route`` (``long``, ``long_tiny``) drive a curved route of
:mod:`.drive_route` instead: legs joined by arcs, a four-lane road and cars
that overtake, come towards and pull away from the ego car.

The first ``unposed`` frames have images but no pose (as in the real data,
where poses start later than images); readers skip and count them.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

import numpy as np

from fpgs_flow.data import labels as L
from .files import start_dataset, write_png
from .drive_route import ROUTES, Route, build_route_static, ego_imu_poses, route_cars, turn_total_deg
from .kitti360_files import (collect_dynamic_points, collect_static_points, fmt_floats, write_bbox_xml,
                             write_calibration, write_point_map)
from .palettes import DAY, STYLE_NAMES, get_palette
from .world import CAR_HEIGHT, CAR_LENGTH, CAR_WIDTH, WALL, World, WorldBuilder, car_parts, yaw_matrix
from .views import TrueCamera, render_view

SEQUENCE = "2013_05_28_drive_0000_sync"
FORMAT_VERSION = 2
#: Full-size KITTI-360 perspective intrinsics (1408 x 376), scaled per size.
KITTI_W, KITTI_H, KITTI_F, KITTI_CX, KITTI_CY = 1408, 376, 552.554261, 682.049453, 238.769549
BASELINE = 0.6
ROAD_HALF = 5.0  # two 3.5 m lanes plus a parking strip on each side
LANE = 1.75  # lane centres at y = -LANE (ego direction) and +LANE
SIDEWALK = 2.5


@dataclass(frozen=True)
class DriveSize:
    name: str
    width: int
    height: int
    n_frames: int  # posed frames
    unposed: int  # leading frames with images but no pose
    speed: float  # metres per frame
    n_moving: int
    supersample: int
    static_points_per_frame: int
    n_references: int = 2
    route: str = ""  # a drive_route.ROUTES name: a curved route instead of the straight street


SIZES: dict[str, DriveSize] = {
    "tiny": DriveSize("tiny", 176, 48, 6, 2, 1.2, 2, 1, 300, 1),
    "small": DriveSize("small", 352, 94, 40, 4, 1.0, 2, 2, 1500),
    "medium": DriveSize("medium", 704, 188, 120, 4, 0.9, 4, 2, 4000),
    "long": DriveSize("long", 704, 188, 1000, 4, 1.25, sum(ROUTES["long"].cars), 1, 2000, route="long"),
    "long_tiny": DriveSize("long_tiny", 176, 48, 40, 2, 1.5, sum(ROUTES["long_tiny"].cars), 1, 300, 1, route="long_tiny"),
}


@dataclass
class DriveResult:
    root: Path
    sequence: str
    frames: list[int]  # posed frame indices
    unposed_frames: list[int]
    cameras: dict[str, list[TrueCamera]]  # "00"/"01" -> per posed frame
    imu_poses: np.ndarray  # (F,4,4) IMU -> world
    cam_to_pose: dict[str, np.ndarray]  # "00".."03" -> 4x4
    r_rect: dict[str, np.ndarray]  # "00"/"01" -> 3x3
    boxes: list[dict] = field(default_factory=list)  # per object and frame
    test_frames: list[int] = field(default_factory=list)
    styles: dict[str, dict[str, list[str]]] = field(default_factory=dict)


def _rx(a: float) -> np.ndarray:
    c, s = np.cos(a), np.sin(a)
    return np.array([[1.0, 0, 0], [0, c, -s], [0, s, c]])


def _ry(a: float) -> np.ndarray:
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, 0, s], [0, 1.0, 0], [-s, 0, c]])


def _h(r: np.ndarray | None = None, t=(0.0, 0.0, 0.0)) -> np.ndarray:
    m = np.eye(4)
    if r is not None:
        m[:3, :3] = r
    m[:3, 3] = t
    return m


def capture_timestamp(frame: int) -> str:
    """timestamps.txt line of a frame: 10 Hz from 08:46:02, minutes carried (a drive runs past a minute)."""
    s = 8 * 3600 + 46 * 60 + 2 + frame // 10
    return f"2013-05-28 {s // 3600:02d}:{s // 60 % 60:02d}:{s % 60:02d}.{(frame % 10) * 100000000:09d}"


def rig_calibration(seed: int) -> tuple[dict[str, np.ndarray], dict[str, np.ndarray], np.ndarray]:
    """(cam_to_pose for image_00..03, R_rect for 00/01, rectified cam0 -> IMU).

    The rectified cameras look forward (IMU +X) with a slight downward
    pitch; cam_to_pose = rect_to_pose @ R_rect so that the devkit's
    pose @ cam_to_pose @ inv(R_rect) gives back the rectified camera."""
    rng = np.random.default_rng(seed + 77)
    # Camera axes (x right, y down, z forward) expressed in IMU axes (x fwd, y left, z up).
    base = np.array([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])
    rect0_to_pose = _h(base @ _rx(-np.radians(4.0)), (1.0, 0.25, 0.7))
    rect1_to_pose = rect0_to_pose @ _h(None, (BASELINE, 0.0, 0.0))
    r_rect = {k: _rx(a) @ _ry(b) for k, (a, b) in zip(("00", "01"), rng.uniform(-0.01, 0.01, size=(2, 2)))}
    c2p = {}
    for k, rect in (("00", rect0_to_pose), ("01", rect1_to_pose)):
        c2p[k] = rect @ _h(r_rect[k])
    # Fisheye side cameras (not rendered; the file format lists all four).
    c2p["02"] = _h(base @ _ry(np.pi / 2), (0.8, 1.0, 0.8))
    c2p["03"] = _h(base @ _ry(-np.pi / 2), (0.8, -1.0, 0.8))
    return c2p, r_rect, rect0_to_pose


def build_drive_static(size: DriveSize, seed: int, length: float) -> tuple[World, list[dict]]:
    """The static street and its parked cars (returned as static objects)."""
    rng = np.random.default_rng(seed)
    b = WorldBuilder(seed)
    x0, x1 = -40.0, length + 60.0
    band = ROAD_HALF + SIDEWALK
    b.roads.append((x0 - 200, -ROAD_HALF, x1 + 200, ROAD_HALF))
    b.sidewalks.append((x0 - 200, -band, x1 + 200, band))
    # A cross street half way, so the view opens up once.
    cross = length * 0.55
    b.roads.append((cross - ROAD_HALF, -200, cross + ROAD_HALF, 200))
    b.sidewalks.append((cross - band, -200, cross + band, 200))
    for side in (-1.0, 1.0):
        x = x0
        while x < x1:
            w = float(rng.uniform(8.0, 14.0))
            if abs(x + w / 2 - cross) > band + w / 2 + 1.0:
                depth = float(rng.uniform(8.0, 12.0))
                hgt = float(rng.uniform(7.0, 18.0))
                setback = band + 1.0 + float(rng.uniform(0.0, 1.5))
                b.box((x + w / 2, side * (setback + depth / 2), hgt / 2), (w / 2 - 0.3, depth / 2, hgt / 2), material=WALL, label=L.BUILDING, color=int(rng.integers(0, 5)))
            x += w
        x = x0 + float(rng.uniform(0, 5))
        while x < x1:
            if abs(x - cross) > band + 2.0:
                b.tree(x, side * (ROAD_HALF + SIDEWALK * 0.55), float(rng.uniform(2.6, 3.6)), float(rng.uniform(1.2, 1.8)))
            x += float(rng.uniform(8.0, 12.0))
    # Parked cars on the curbs: static objects of the XML.
    static_objects = []
    inst = 1
    for side in (-1.0, 1.0):
        x = x0 + 8.0
        while x < x1:
            if abs(x - cross) > band + 4.0 and rng.random() < 0.45:
                y = side * (ROAD_HALF - 1.0)
                yaw = 0.0 if side < 0 else np.pi
                color = int(rng.integers(0, 5))
                b.car(x, y, yaw, color, instance=L.CAR * 1000 + inst)
                static_objects.append({"instance": inst, "center": (x, y, CAR_HEIGHT / 2), "yaw": yaw})
                inst += 1
            x += float(rng.uniform(7.0, 11.0))
    return b.build(sun_dir=(0.35, -0.45, 0.82)), static_objects


def moving_cars(size: DriveSize, seed: int, frames: np.ndarray, first_instance: int, ego_x: np.ndarray) -> list[dict]:
    """Per-frame box centre / yaw of every moving car."""
    rng = np.random.default_rng(seed + 5)
    cars = []
    for k in range(size.n_moving):
        if k % 2 == 0:  # ahead in the ego lane, a bit faster, drifting towards the centre line
            start = ego_x[0] + 9.0 + 6.0 * k + float(rng.uniform(0, 3))
            v = size.speed * float(rng.uniform(1.05, 1.25))
            xs = start + v * (frames - frames[0])
            drift = 0.9 * np.sin(np.linspace(0, np.pi, len(frames)))
            ys = -LANE + drift
            yaws = np.arctan2(np.gradient(ys), np.gradient(xs))
        else:  # oncoming in the other lane, passing the ego car
            start = ego_x[-1] + 10.0 + 6.0 * k
            v = size.speed * float(rng.uniform(0.8, 1.1))
            xs = start - v * (frames - frames[0])
            ys = np.full(len(frames), LANE)
            yaws = np.full(len(frames), np.pi)
        cars.append({"instance": first_instance + k, "color": int(rng.integers(0, 5)), "x": xs, "y": ys, "yaw": yaws})
    return cars


def _box_transform(center, yaw: float) -> np.ndarray:
    """KITTI-360 box transform: rotation with the box scale baked in."""
    m = np.eye(4)
    m[:3, :3] = yaw_matrix(yaw) @ np.diag([CAR_LENGTH, CAR_WIDTH, CAR_HEIGHT])
    m[:3, 3] = center
    return m


def generate_drive(
    out_dir: str | Path,
    size: str = "tiny",
    seed: int = 0,
    *,
    styles: tuple[str, ...] = STYLE_NAMES,
    test_every: int = 8,
    progress: Callable[[float, str], None] | None = None,
) -> DriveResult:
    """Render the synthetic drive and write it in the KITTI-360 layout.
    ``test_every`` must match the ingest's split rule for the stylisation
    ground truth (``styles/<style>/test_views``) to cover the test frames."""
    spec, root, report = start_dataset(out_dir, size, SIZES, "drive", progress)
    seq = SEQUENCE
    n_refs = spec.n_references
    rng = np.random.default_rng(seed + 9)

    first = spec.unposed
    frames = np.arange(first, first + spec.n_frames)
    all_frames = np.arange(0, first + spec.n_frames)
    if spec.route:
        route = Route(ROUTES[spec.route])
        ego_s, pos, yaw, pitch = ego_imu_poses(route, spec.speed, len(all_frames), rng)
        world, parked = build_route_static(route, seed, float(ego_s[-1]))
    else:
        length = spec.speed * (len(all_frames) - 1)
        world, parked = build_drive_static(spec, seed, length)
        # Ego IMU poses: forward along +X in the right lane, gentle weave and bumps.
        ego_x = spec.speed * all_frames.astype(float)
        ego_y = -LANE + 0.25 * np.sin(all_frames / 7.0)
        yaw = np.arctan2(np.gradient(ego_y), np.gradient(ego_x))
        pitch = 0.004 * np.sin(all_frames * 1.3 + float(rng.uniform(0, 6)))
        pos = np.column_stack([ego_x, ego_y, np.full(len(all_frames), 0.9)])
    imu = np.stack([_h(yaw_matrix(float(a)) @ _ry(float(p)), tuple(q)) for a, p, q in zip(yaw, pitch, pos)])

    c2p, r_rect, _ = rig_calibration(seed)
    sx, sy = spec.width / KITTI_W, spec.height / KITTI_H
    k = np.array([[KITTI_F * sx, 0.0, KITTI_CX * sx], [0.0, KITTI_F * sy, KITTI_CY * sy], [0.0, 0.0, 1.0]])
    write_calibration(root, c2p, r_rect, k, spec.width, spec.height, BASELINE)

    def cam_to_world(frame: int, cam: str) -> np.ndarray:
        rr = _h(r_rect[cam])
        return imu[frame] @ c2p[cam] @ np.linalg.inv(rr)

    poses_dir = root / "data_poses" / seq
    poses_dir.mkdir(parents=True, exist_ok=True)
    (poses_dir / "poses.txt").write_text("".join(f"{f} {fmt_floats(imu[f][:3])}\n" for f in frames))
    (poses_dir / "cam0_to_world.txt").write_text("".join(f"{f} {fmt_floats(cam_to_world(f, '00'))}\n" for f in frames))

    cars = (route_cars(route, spec.speed, seed, ego_s, len(parked) + 1) if spec.route
            else moving_cars(spec, seed, all_frames.astype(float), len(parked) + 1, ego_x))
    boxes: list[dict] = []
    for o in parked:
        boxes.append({"label": "car", "instance": o["instance"], "timestamp": -1, "start_frame": int(frames[0]), "end_frame": int(frames[-1]), "transform": _box_transform(o["center"], o["yaw"])})
    for c in cars:
        for f in frames:
            boxes.append({"label": "car", "instance": c["instance"], "timestamp": int(f), "start_frame": int(frames[0]), "end_frame": int(frames[-1]), "transform": _box_transform((c["x"][f], c["y"][f], CAR_HEIGHT / 2), float(c["yaw"][f]))})
    for split in ("train", "train_full"):
        write_bbox_xml(root / "data_3d_bboxes" / split / f"{seq}.xml", boxes)

    # 10 Hz capture timestamps, one line per image frame (as in data_2d_raw).
    for cam in ("00", "01"):
        ts = root / "data_2d_raw" / seq / f"image_{cam}" / "timestamps.txt"
        ts.parent.mkdir(parents=True, exist_ok=True)
        ts.write_text("".join(capture_timestamp(int(f)) + "\n" for f in all_frames))
    cams: dict[str, list[TrueCamera]] = {"00": [], "01": []}
    pts_xyz, pts_rgb, pts_sem, pts_inst = [], [], [], []
    # moving-car points (the dynamic map) from a stream of their own, so the
    # static map is the same as without them
    dyn: dict[str, list] = {"xyz": [], "rgb": [], "sem": [], "inst": [], "ts": []}
    dyn_rng = np.random.default_rng(seed + 91)
    done = 0
    def frame_world(f: int) -> World:
        """The static street plus the moving cars at frame ``f``."""
        extra = [part for c in cars for part in car_parts(np.array([c["x"][f], c["y"][f], 0.0]), float(c["yaw"][f]))]
        inst_ids = [L.CAR * 1000 + c["instance"] for c in cars for _ in range(3)]
        colors = [c["color"] for c in cars for _ in range(3)]
        yaws = [float(c["yaw"][f]) for c in cars for _ in range(3)]
        return world.with_boxes(
            [p[0] for p in extra], [p[1] for p in extra], [yaw_matrix(a) for a in yaws], [p[2] for p in extra], [L.CAR] * len(extra), inst_ids, colors
        )

    test_frames = [int(f) for f in frames[::test_every]] if test_every > 0 else []
    test_set = set(test_frames)
    n_total = len(all_frames) * 2 + len(styles) * (n_refs + 2 * len(test_frames))
    for f in all_frames:
        wf = frame_world(int(f))
        for cam in ("00", "01"):
            c2w = cam_to_world(int(f), cam)
            tc = TrueCamera(f"image_{cam}/{int(f):010d}.png", spec.width, spec.height, k[0, 0], k[1, 1], k[0, 2], k[1, 2], c2w, frame_index=int(f))
            view = render_view(wf, DAY, tc, ss=spec.supersample)
            name = f"{int(f):010d}.png"
            write_png(root / "data_2d_raw" / seq / f"image_{cam}" / "data_rect" / name, view.rgb)
            sem_dir = root / "data_2d_semantics" / "train" / seq / f"image_{cam}"
            write_png(sem_dir / "semantic" / name, view.label)
            inst_map = np.where(view.instance >= 0, view.instance, view.label.astype(np.int32) * 1000).astype(np.uint16)
            write_png(sem_dir / "instance" / name, inst_map)
            dep = root / "depths" / seq / f"image_{cam}" / f"{int(f):010d}.npy"
            dep.parent.mkdir(parents=True, exist_ok=True)
            np.save(dep, view.depth)
            if f >= first:
                cams[cam].append(tc)
                if cam == "00":
                    collect_static_points(tc, view, spec.static_points_per_frame, rng, pts_xyz, pts_rgb, pts_sem, pts_inst, cars)
                    if int(f) not in test_set:  # held-out frames give no points: their images are the test
                        collect_dynamic_points(tc, view, spec.static_points_per_frame // 5, dyn_rng, dyn, cars, int(f))
            done += 1
            report(done / n_total, f"frame {int(f) + 1}/{len(all_frames)} camera {cam}")

    if pts_xyz:
        write_point_map(
            root / "data_3d_semantics" / "train" / seq / "static" / f"{int(frames[0]):010d}_{int(frames[-1]):010d}.ply",
            np.concatenate(pts_xyz), np.concatenate(pts_rgb), np.concatenate(pts_sem), np.concatenate(pts_inst),
        )
    if dyn["xyz"]:
        write_point_map(
            root / "data_3d_semantics" / "train" / seq / "dynamic" / f"{int(frames[0]):010d}_{int(frames[-1]):010d}.ply",
            *(np.concatenate(dyn[k]) for k in ("xyz", "rgb", "sem", "inst")), timestamp=np.concatenate(dyn["ts"]),
        )

    # Style references (other palettes, from raised / shifted viewpoints that
    # are not captures) and palette-swapped test views of both cameras.
    style_files: dict[str, dict[str, list[str]]] = {}
    ref_frames = [int(frames[int(i)]) for i in np.linspace(0, len(frames) - 1, n_refs + 2)[1:-1]] if n_refs else []
    for style in styles:
        pal = get_palette(style)
        files: dict[str, list[str]] = {"references": [], "reference_semantics": [], "test_views": []}
        for j, f in enumerate(ref_frames):
            lift = _h(_rx(-np.radians(8.0)), (0.0, -1.5, -0.8 - 0.6 * j))  # up and to the left, looking further down
            c2w = cam_to_world(f, "00") @ lift
            tc = TrueCamera(f"ref_{j:02d}.png", spec.width, spec.height, k[0, 0], k[1, 1], k[0, 2], k[1, 2], c2w, frame_index=f)
            view = render_view(frame_world(f), pal, tc, ss=spec.supersample)
            rel_i, rel_s = f"styles/{style}/images/{tc.name}", f"styles/{style}/semantics/{tc.name}"
            write_png(root / rel_i, view.rgb)
            write_png(root / rel_s, view.label)
            files["references"].append(rel_i)
            files["reference_semantics"].append(rel_s)
            done += 1
            report(done / n_total, f"{style} reference {tc.name}")
        for f in test_frames:
            for cam in ("00", "01"):
                tc = TrueCamera("", spec.width, spec.height, k[0, 0], k[1, 1], k[0, 2], k[1, 2], cam_to_world(f, cam), frame_index=f)
                view = render_view(frame_world(f), pal, tc, ss=spec.supersample)
                rel = f"styles/{style}/test_views/image_{cam}/{f:010d}.png"
                write_png(root / rel, view.rgb)
                files["test_views"].append(rel)
                done += 1
                report(done / n_total, f"{style} test view {rel}")
        style_files[style] = files

    facts = {
        "generator": "fpgs_flow.samples.drive",
        "format_version": FORMAT_VERSION,
        "kind": "drive",
        "size": size,
        "seed": seed,
        "sequence": seq,
        "frames": [int(f) for f in frames],
        "unposed_frames": [int(f) for f in all_frames[:first]],
        "world_up": [0.0, 0.0, 1.0],
        "depth_format": "npy float32, camera z-depth in metres, 0 where sky",
        "moving_instances": [L.CAR * 1000 + c["instance"] for c in cars],
        "cameras": {cam: [c.to_dict() for c in lst] for cam, lst in cams.items()},
        "test_every": test_every,
        "test_frames": test_frames,
        "styles": style_files,
    }
    if spec.route:  # what the route is: its turns, the ego's distance, the moving cars by kind
        facts["route"] = {"length_m": route.length, "ego_distance_m": float(np.linalg.norm(np.diff(imu[frames, :2, 3], axis=0), axis=1).sum()),
                          "corners_deg": [90 * k for k in route.spec.turns],
                          "turns_deg": turn_total_deg(yaw[frames]), "cars": {k: sum(c["kind"] == k for c in cars) for k in ("ahead", "overtaking", "oncoming")}}
    (root / "drive.json").write_text(json.dumps(facts, indent=1))
    return DriveResult(root, seq, [int(f) for f in frames], [int(f) for f in all_frames[:first]], cams, imu[frames], c2p, r_rect, boxes, test_frames, style_files)
