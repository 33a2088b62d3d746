"""KITTI-360's calibration, pose and timestamp text files, read and checked
(for :mod:`.kitti360`, the reader)."""

from __future__ import annotations

from datetime import datetime
from pathlib import Path

import numpy as np

from fpgs_flow.errors import UserInputError

from .common import check_intrinsics, check_rigid
from .manifest import require_finite

CAMERAS = ("00", "01")


def parse_floats(text: str, where: str) -> np.ndarray:
    try:
        return np.array([float(x) for x in text.split()], dtype=np.float64)
    except ValueError:
        raise UserInputError(f"{where}: expected numbers, got {text.strip()[:60]!r}") from None


def _key_values(path: Path) -> dict[str, tuple[np.ndarray, int]]:
    """'KEY: v v v' lines -> {KEY: (values, line number)}; non-numeric
    entries (calib_time) are skipped."""
    if not path.is_file():
        raise FileNotFoundError(f"{path}: calibration file not found")
    out: dict[str, tuple[np.ndarray, int]] = {}
    for n, line in enumerate(path.read_text().splitlines(), 1):
        if ":" not in line:
            if line.strip():
                raise UserInputError(f"{path} line {n}: expected 'KEY: values', got {line.strip()[:60]!r}")
            continue
        key, val = line.split(":", 1)
        key = key.strip()
        if key == "calib_time":
            continue
        out[key] = (parse_floats(val, f"{path} line {n} ({key})"), n)
    return out


def _need(kv: dict, path: Path, key: str, count: int) -> np.ndarray:
    if key not in kv:
        raise UserInputError(f"{path}: missing entry {key}")
    vals, line = kv[key]
    if len(vals) != count:
        raise UserInputError(f"{path} line {line}: {key} has {len(vals)} values, expected {count}")
    require_finite(vals, f"{path} line {line}", key)
    return vals


def read_calibration(root: Path, cameras=CAMERAS) -> dict[str, dict]:
    """Per camera: K (3x3), size (w, h), R_rect (4x4), cam_to_pose (4x4)."""
    persp = root / "calibration" / "perspective.txt"
    c2p_file = root / "calibration" / "calib_cam_to_pose.txt"
    kv = _key_values(persp)
    c2p = _key_values(c2p_file)
    out = {}
    for cam in cameras:
        p = _need(kv, persp, f"P_rect_{cam}", 12).reshape(3, 4)
        r = np.eye(4)
        r[:3, :3] = _need(kv, persp, f"R_rect_{cam}", 9).reshape(3, 3)
        r = check_rigid(r, f"{persp} line {kv[f'R_rect_{cam}'][1]} (R_rect_{cam})")
        size = _need(kv, persp, f"S_rect_{cam}", 2)
        check_intrinsics(f"{persp} line {kv[f'S_rect_{cam}'][1]} (S_rect_{cam})", {"width": size[0], "height": size[1]}, {}, {})
        check_intrinsics(f"{persp} line {kv[f'P_rect_{cam}'][1]} (P_rect_{cam})", {},
                         {"fx": p[0, 0], "fy": p[1, 1]}, {"cx": p[0, 2], "cy": p[1, 2]})
        m = check_rigid(_need(c2p, c2p_file, f"image_{cam}", 12).reshape(3, 4), f"{c2p_file} line {c2p[f'image_{cam}'][1]} (image_{cam})")
        out[cam] = {"K": p[:, :3], "size": (int(size[0]), int(size[1])), "R_rect": r, "cam_to_pose": m}
    return out


def read_poses(path: Path, values_per_line: int) -> dict[int, np.ndarray]:
    """'frame v...' lines (12 -> 3x4, 16 -> 4x4) -> {frame: 4x4}; NaN or
    non-rigid poses raise ValueError with the line number."""
    if not path.is_file():
        raise FileNotFoundError(f"{path}: pose file not found")
    poses: dict[int, np.ndarray] = {}
    for n, line in enumerate(path.read_text().splitlines(), 1):
        if not line.strip():
            continue
        vals = parse_floats(line, f"{path} line {n}")
        if len(vals) != values_per_line + 1:
            raise UserInputError(f"{path} line {n}: expected a frame index and {values_per_line} numbers, got {len(vals)} values")
        frame = int(vals[0])
        m = vals[1:].reshape(3, 4) if values_per_line == 12 else vals[1:].reshape(4, 4)
        poses[frame] = check_rigid(m, f"{path} line {n} (frame {frame})")
    return poses


def read_timestamps(path: Path) -> list[float] | None:
    """data_2d_raw timestamps.txt ('YYYY-mm-dd HH:MM:SS.fffffffff' per frame)
    -> seconds since the first line, or None when absent."""
    if not path.is_file():
        return None
    out: list[float] = []
    t0 = None
    for n, line in enumerate(path.read_text().splitlines(), 1):
        if not line.strip():
            continue
        day, _, frac = line.strip().partition(".")
        try:
            whole = datetime.strptime(day, "%Y-%m-%d %H:%M:%S")
            t = (whole, float("0." + frac) if frac else 0.0)
        except ValueError:
            raise UserInputError(f"{path} line {n}: bad timestamp {line.strip()!r}") from None
        t0 = t if t0 is None else t0
        # Whole seconds and the fraction separately: no float epoch round-off.
        out.append((t[0] - t0[0]).total_seconds() + (t[1] - t0[1]))
    return out
