"""KITTI-360 files of the synthetic drive (:mod:`.drive`): the 3D boxes XML,
the calibration text files and the semantic point maps, with the sampling of
those maps' points from rendered views (a stand-in for the LiDAR maps)."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from fpgs_flow.data import labels as L
from .views import TrueCamera

_UNIT_VERTICES = np.array([[x, y, z] for x in (0.5, -0.5) for y in (0.5, -0.5) for z in (0.5, -0.5)])
_FACES = np.array([[0, 2, 1], [2, 3, 1], [4, 5, 6], [5, 7, 6], [0, 1, 4], [1, 5, 4], [2, 6, 3], [3, 6, 7], [0, 4, 2], [2, 4, 6], [1, 3, 5], [3, 7, 5]])


def fmt_floats(values) -> str:
    """Numbers as KITTI-360 text files write them: space-separated floats."""
    return " ".join(repr(float(v)) for v in np.asarray(values).reshape(-1))


def write_bbox_xml(path: Path, objects: list[dict]) -> None:
    """Write objects in the KITTI-360 ``data_3d_bboxes`` XML format."""
    lines = ['<?xml version="1.0"?>', "<opencv_storage>"]
    for i, o in enumerate(objects):
        lines += [
            f"<object{i + 1}>",
            '  <transform type_id="opencv-matrix">',
            "    <rows>4</rows>", "    <cols>4</cols>", "    <dt>d</dt>",
            f"    <data>{fmt_floats(o['transform'])}</data></transform>",
            '  <vertices type_id="opencv-matrix">',
            "    <rows>8</rows>", "    <cols>3</cols>", "    <dt>f</dt>",
            f"    <data>{fmt_floats(_UNIT_VERTICES)}</data></vertices>",
            '  <faces type_id="opencv-matrix">',
            "    <rows>12</rows>", "    <cols>3</cols>", "    <dt>u</dt>",
            f"    <data>{' '.join(str(int(v)) for v in _FACES.reshape(-1))}</data></faces>",
            f"  <index>{i}</index>",
            f"  <label>{o['label']}</label>",
            f"  <category>{L.BY_NAME[o['label']].category}</category>",
            f"  <semanticId>{L.BY_NAME[o['label']].kitti_id}</semanticId>",
            f"  <instanceId>{o['instance']}</instanceId>",
            f"  <timestamp>{o['timestamp']}</timestamp>",
            f"  <start_frame>{o['start_frame']}</start_frame>",
            f"  <end_frame>{o['end_frame']}</end_frame>",
            f"  <dynamic>{1 if o['timestamp'] >= 0 else 0}</dynamic>",
            f"  <dynamicSeq>{o['instance'] if o['timestamp'] >= 0 else -1}</dynamicSeq>",
            f"</object{i + 1}>",
        ]
    lines.append("</opencv_storage>")
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text("\n".join(lines) + "\n")


def write_calibration(root: Path, c2p: dict, r_rect: dict, k: np.ndarray, w: int, h: int, baseline: float) -> None:
    """KITTI-360 ``perspective.txt`` and ``calib_cam_to_pose.txt`` of a stereo rig
    whose camera 01 sits ``baseline`` metres right of camera 00."""
    cal = root / "calibration"
    cal.mkdir(parents=True, exist_ok=True)
    lines = ["calib_time: 09-Jan-2015 00:00:00", "corner_dist: 9.950000e-02"]
    for cam in ("00", "01"):
        p = np.zeros((3, 4))
        p[:, :3] = k
        if cam == "01":
            p[0, 3] = -k[0, 0] * baseline
        lines += [
            f"S_{cam}: {w} {h}",
            f"K_{cam}: {fmt_floats(k)}",
            f"D_{cam}: 0.0 0.0 0.0 0.0 0.0",
            f"R_{cam}: {fmt_floats(np.eye(3))}",
            f"T_{cam}: 0.0 0.0 0.0",
            f"S_rect_{cam}: {float(w)} {float(h)}",
            f"R_rect_{cam}: {fmt_floats(r_rect[cam])}",
            f"P_rect_{cam}: {fmt_floats(p)}",
        ]
    (cal / "perspective.txt").write_text("\n".join(lines) + "\n")
    (cal / "calib_cam_to_pose.txt").write_text("".join(f"image_{c}: {fmt_floats(c2p[c][:3])}\n" for c in ("00", "01", "02", "03")))


def write_point_map(path: Path, xyz: np.ndarray, rgb: np.ndarray, sem: np.ndarray, inst: np.ndarray,
                      timestamp: np.ndarray | None = None) -> None:
    """A KITTI-360 semantic point map; with ``timestamp`` a dynamic one."""
    from plyfile import PlyData, PlyElement

    fields = [("x", "f4"), ("y", "f4"), ("z", "f4"), ("red", "u1"), ("green", "u1"), ("blue", "u1"),
              ("semantic", "i4"), ("instance", "i4"), ("visible", "u1")]
    v = np.empty(len(xyz), dtype=fields + ([("timestamp", "i4")] if timestamp is not None else []))
    v["x"], v["y"], v["z"] = xyz[:, 0], xyz[:, 1], xyz[:, 2]
    v["red"], v["green"], v["blue"] = rgb[:, 0], rgb[:, 1], rgb[:, 2]
    v["semantic"], v["instance"], v["visible"] = sem, inst, 1
    if timestamp is not None:
        v["timestamp"] = timestamp
    path.parent.mkdir(parents=True, exist_ok=True)
    PlyData([PlyElement.describe(v, "vertex")], byte_order="<").write(str(path))


def backproject(cam: TrueCamera, depth: np.ndarray, pixels: np.ndarray) -> np.ndarray:
    """World points of the flat pixel indices ``pixels`` at their z-depth."""
    v, u = np.divmod(pixels, cam.width)
    z = depth.reshape(-1)[pixels].astype(np.float64)
    pc = np.stack([(u + 0.5 - cam.cx) / cam.fx * z, (v + 0.5 - cam.cy) / cam.fy * z, z], axis=1)
    return pc @ cam.cam_to_world[:3, :3].T + cam.cam_to_world[:3, 3]


def collect_dynamic_points(cam: TrueCamera, view, n: int, rng, out: dict[str, list], cars, frame: int) -> None:
    """Back-project random moving-car pixels of one frame: a stand-in for the
    dynamic LiDAR map (points with their instance id and frame)."""
    moving = [L.CAR * 1000 + c["instance"] for c in cars]
    ok = (view.depth.reshape(-1) > 0) & np.isin(view.instance.reshape(-1), moving)
    idx = np.flatnonzero(ok)
    if len(idx) == 0 or n <= 0:
        return
    pick = rng.choice(idx, size=min(n, len(idx)), replace=False)
    out["xyz"].append(backproject(cam, view.depth, pick))
    out["rgb"].append(view.rgb.reshape(-1, 3)[pick])
    out["sem"].append(view.label.reshape(-1)[pick].astype(np.int32))
    out["inst"].append(view.instance.reshape(-1)[pick].astype(np.int32))
    out["ts"].append(np.full(len(pick), frame, np.int32))


def collect_static_points(cam: TrueCamera, view, n: int, rng, xyz_out, rgb_out, sem_out, inst_out, cars) -> None:
    """Back-project random static pixels: a stand-in for the static LiDAR map."""
    moving = {L.CAR * 1000 + c["instance"] for c in cars}
    ok = (view.depth.reshape(-1) > 0) & ~np.isin(view.instance.reshape(-1), list(moving)) & (view.depth.reshape(-1) < 60)
    idx = np.flatnonzero(ok)
    if len(idx) == 0:
        return
    pick = rng.choice(idx, size=min(n, len(idx)), replace=False)
    xyz_out.append(backproject(cam, view.depth, pick))
    rgb_out.append(view.rgb.reshape(-1, 3)[pick])
    sem_out.append(view.label.reshape(-1)[pick].astype(np.int32))
    inst = view.instance.reshape(-1)[pick]
    inst_out.append(np.where(inst >= 0, inst, view.label.reshape(-1)[pick].astype(np.int32) * 1000).astype(np.int32))
