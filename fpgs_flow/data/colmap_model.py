"""Checks of a COLMAP model's files before pycolmap reads them.

pycolmap trusts every count in a binary model: a truncated file reads as
zeros past its end (a camera with a zero focal length is accepted), and a
garbage count (a track length, a number of 2D points) is allocated as is,
until ``std::bad_alloc`` minutes later. Its parse errors name no file.
Here each binary file is walked once against its own size: every declared
count must fit in the bytes that follow it, the file must end where its last
record does, and tracks must name images and 2D points that exist. Values
are checked as well, in text and binary models alike: image sizes, focal
lengths and principal points must be finite and above 0, and every pose (of
``images``, ``frames`` and ``rigs``) finite with a non-zero quaternion. Each
refusal is one line naming the file, the record (camera, image, frame,
point id, or the text line) and the field.

The layouts are COLMAP's (little endian): ``cameras.bin`` u64 count, then
u32 id, i32 model, u64 width, u64 height, f64 params[model]; ``rigs.bin``
u64 count, then u32 id, u32 sensors, the reference sensor (i32 type, u32
id) and for each other sensor i32 type, u32 id, u8 has_pose [, 7 f64];
``frames.bin`` u64 count, then u32 id, u32 rig, 7 f64 rig_from_world, u32
data ids of (i32 type, u32 sensor, u64 id); ``images.bin`` u64 count, then
u32 id, 7 f64 cam_from_world, u32 camera, a NUL-terminated name, u64 2D
points of (f64 x, f64 y, u64 point3D id); ``points3D.bin`` u64 count, then
u64 id, 3 f64 xyz, 3 u8 rgb, f64 error, u64 track length of (u32 image, u32
2D point index).
"""

from __future__ import annotations

import struct
from collections.abc import Iterator
from functools import lru_cache
from pathlib import Path

import numpy as np

from fpgs_flow.errors import UserInputError

from .common import check_intrinsics
from .manifest import require_finite

_CAMERA_SENSOR = 0  # COLMAP's SensorType::CAMERA
_POINT3D_HEAD = 51  # u64 id, 3 f64, 3 u8, f64 error, u64 track length


@lru_cache(maxsize=1)
def camera_models() -> dict[str, tuple[int, list[str]]]:
    """COLMAP camera model name -> (model id, parameter names), from pycolmap."""
    import pycolmap

    out = {}
    for name, model_id in pycolmap.CameraModelId.__members__.items():
        if int(model_id) < 0:
            continue
        cam = pycolmap.Camera.create_from_model_id(1, model_id, 1.0, 1, 1)
        out[name] = (int(model_id), [p.strip() for p in cam.params_info.split(",")])
    return out


def check_camera(where: str, model: str, width: float, height: float, params: list[float] | np.ndarray) -> None:
    """Refuse a camera whose parameter count does not fit its model, or whose
    image size, focal lengths or principal point is not a finite number
    above 0 (:func:`check_intrinsics`). An unknown model is left to the reader."""
    names = camera_models()[model][1] if model in camera_models() else []
    if names and len(params) != len(names):
        raise UserInputError(f"{where}: camera model {model} takes {len(names)} parameters ({', '.join(names)}), got {len(params)}")
    named = dict(zip(names, (float(v) for v in params)))
    bad = [k for k, v in named.items() if not np.isfinite(v)]
    if bad:
        raise UserInputError(f"{where}: camera intrinsics contains NaN or infinite values ({bad[0]} is {named[bad[0]]})")
    require_finite(params, where, "camera intrinsics")
    check_intrinsics(where, {"width": width, "height": height},
                     {k: v for k, v in named.items() if k in ("f", "fx", "fy")},
                     {k: v for k, v in named.items() if k in ("cx", "cy")})


def check_pose(values: list[float] | np.ndarray, where: str, what: str = "pose") -> None:
    """A COLMAP pose (qw qx qy qz tx ty tz): finite, with a non-zero quaternion."""
    require_finite(values, where, what)
    if float(np.linalg.norm(np.asarray(values[:4], np.float64))) < 1e-8:
        raise UserInputError(f"{where}: {what} has a zero rotation quaternion")


# ---------------------------------------------------------------------------- binary


class _Cursor:
    """Reads a binary model file front to back; every read checks that the
    bytes are there."""

    def __init__(self, path: Path) -> None:
        self.path, self.buf, self.pos = path, path.read_bytes(), 0

    def take(self, fmt: str, what: str) -> tuple:
        size = struct.calcsize(fmt)
        if self.pos + size > len(self.buf):
            raise UserInputError(f"{self.path}: truncated: the file ends at byte {len(self.buf)}, inside {what}")
        values = struct.unpack_from(fmt, self.buf, self.pos)
        self.pos += size
        return values

    def count(self, what: str, min_bytes: int) -> int:
        """A u64 record count, refused when its records cannot fit in the rest of the file."""
        (n,) = self.take("<Q", f"the number of {what}")
        self.fits(n, min_bytes, what, "the file")
        return n

    def records(self, what: str, min_bytes: int) -> Iterator[int]:
        """Each record's index after the checked count; the file must end with the last record."""
        n = self.count(what, min_bytes)
        yield from range(n)
        self.end(n, what)

    def fits(self, n: int, each: int, what: str, owner: str) -> None:
        left = len(self.buf) - self.pos
        if n * each > left:
            raise UserInputError(f"{self.path}: {owner} declares {n} {what} of at least {each} bytes, but only {left} bytes "
                                 "follow (a truncated or corrupt file)")

    def end(self, n: int, what: str) -> None:
        extra = len(self.buf) - self.pos
        if extra:
            raise UserInputError(f"{self.path}: {extra} bytes follow the last of its {n} {what} (a corrupt file, "
                                 "or a count that is too small)")


def check_cameras_bin(path: Path) -> None:
    by_id = {model_id: (name, names) for name, (model_id, names) in camera_models().items()}
    c = _Cursor(path)
    for _ in c.records("cameras", 24):
        cid, model_id, width, height = c.take("<IiQQ", "a camera")
        if model_id not in by_id:
            raise UserInputError(f"{path} camera {cid}: unknown camera model id {model_id}")
        name, names = by_id[model_id]
        params = c.take(f"<{len(names)}d", f"the {name} parameters of camera {cid}")
        check_camera(f"{path} camera {cid}", name, width, height, list(params))


def check_rigs_bin(path: Path) -> None:
    c = _Cursor(path)
    for _ in c.records("rigs", 8):
        rid, sensors = c.take("<II", "a rig")
        if sensors:
            c.take("<iI", f"the reference sensor of rig {rid}")
        c.fits(max(sensors - 1, 0), 9, "sensors", f"rig {rid}")
        for _ in range(max(sensors - 1, 0)):
            kind, sid, has_pose = c.take("<iIB", f"a sensor of rig {rid}")
            if has_pose:
                check_pose(c.take("<7d", f"the pose of sensor {sid} of rig {rid}"), f"{path} rig {rid} sensor {sid}", "sensor_from_rig pose")


def check_frames_bin(path: Path) -> None:
    c = _Cursor(path)
    for _ in c.records("frames", 68):
        fid, _rig = c.take("<II", "a frame")
        pose = c.take("<7d", f"the pose of frame {fid}")
        (k,) = c.take("<I", f"the data ids of frame {fid}")
        c.fits(k, 16, "data ids", f"frame {fid}")
        data = [c.take("<iIQ", f"a data id of frame {fid}") for _ in range(k)]
        images = [str(d[2]) for d in data if d[0] == _CAMERA_SENSOR]
        label = f" (image {', '.join(images)})" if images else ""
        check_pose(pose, f"{path} frame {fid}{label}", "rig_from_world pose")


def check_images_bin(path: Path) -> dict[int, int]:
    """Image id -> number of 2D points."""
    c = _Cursor(path)
    points2d: dict[int, int] = {}
    for _ in c.records("images", 73):
        (iid,) = c.take("<I", "an image id")
        pose = c.take("<7d", f"the pose of image {iid}")
        (cam,) = c.take("<I", f"the camera of image {iid}")
        end = c.buf.find(b"\0", c.pos)
        if end < 0:
            raise UserInputError(f"{path}: truncated: the name of image {iid} has no end")
        name = c.buf[c.pos:end].decode("utf-8", "replace")
        c.pos = end + 1
        check_pose(pose, f"{path} image {iid} ({name})")
        (k,) = c.take("<Q", f"the number of 2D points of image {iid} ({name})")
        c.fits(k, 24, "2D points", f"image {iid} ({name})")
        c.pos += 24 * k
        points2d[iid] = k
    return points2d


def check_points3d_bin(path: Path, points2d: dict[int, int] | None) -> None:
    """Walks the variable-length tracks (one Python step per point, about
    0.3 s per million), then checks every track element at once against
    ``points2d`` (image id -> number of 2D points; None: not checked): about
    1 s in all for a million points of 4-element tracks."""
    c = _Cursor(path)
    n = c.count("3D points", _POINT3D_HEAD)
    buf, size, pos = c.buf, len(c.buf), c.pos
    starts: list[int] = []
    lengths: list[int] = []
    unpack = struct.Struct("<Q").unpack_from
    for i in range(n):
        if pos + _POINT3D_HEAD > size:
            raise UserInputError(f"{path}: truncated: the file ends at byte {size}, inside 3D point {i + 1} of {n}")
        (length,) = unpack(buf, pos + _POINT3D_HEAD - 8)
        starts.append(pos + _POINT3D_HEAD)
        lengths.append(length)
        pos += _POINT3D_HEAD + 8 * length
        if pos > size:
            (pid,) = unpack(buf, starts[-1] - _POINT3D_HEAD)
            raise UserInputError(f"{path} id {pid}: a track of {length} elements runs past the end of the file "
                                 "(a truncated or corrupt file)")
    c.pos = pos
    c.end(n, "3D points")
    total = sum(lengths)
    if points2d is None or not total:
        return
    first = np.array(starts, np.int64)
    count = np.array(lengths, np.int64)
    # every element's byte offset: its point's track start + 8 * its place in the track
    offsets = np.repeat(first - 8 * (np.cumsum(count) - count), count) + 8 * np.arange(total)
    image, index = np.empty(total, np.int64), np.empty(total, np.int64)
    for r in range(4):  # unaligned u32 pairs, read through one u32 view per byte offset mod 4
        sel = np.flatnonzero(offsets % 4 == r)
        if len(sel):
            words = np.frombuffer(buf, "<u4", count=(size - r) // 4, offset=r)
            at = (offsets[sel] - r) // 4
            image[sel], index[sel] = words[at], words[at + 1]
    # 2D points per image id (-1: no such image), as a table over the ids (they are small in COLMAP)
    top = max(points2d, default=0)
    if top < (1 << 24):
        limit = np.full(top + 1, -1, np.int64)
        limit[list(points2d)] = list(points2d.values())
        ok = index < limit[np.minimum(image, top)]
        ok &= image <= top
    else:
        ids = np.array(sorted(points2d), np.int64)
        at = np.searchsorted(ids, image).clip(0, len(ids) - 1)
        ok = (ids[at] == image) & (index < np.array([points2d[i] for i in ids.tolist()], np.int64)[at])
    if not ok.all():
        e = int(np.flatnonzero(~ok)[0])
        point = int(np.searchsorted(np.cumsum(count), e, side="right"))
        (pid,) = unpack(buf, starts[point] - _POINT3D_HEAD)
        img, idx = int(image[e]), int(index[e])
        why = (f"2D point {idx} of image {img}, which has {points2d[img]}" if img in points2d
               else f"image {img}, which images.bin does not hold")
        raise UserInputError(f"{path} id {pid}: its track names {why}")


# ---------------------------------------------------------------------------- text


def _data_lines(path: Path):  # type: ignore[no-untyped-def]
    with open(path) as fh:
        for n, line in enumerate(fh, 1):
            if line.startswith("#") or not line.strip():
                continue
            yield n, line.split()


def _numbers(parts: list[str], where: str, what: str) -> list[float]:
    try:
        return [float(x) for x in parts]
    except ValueError:
        raise UserInputError(f"{where}: {what} must be numbers") from None


def check_cameras_txt(path: Path) -> None:
    """CAMERA_ID MODEL WIDTH HEIGHT PARAMS[]"""
    for n, parts in _data_lines(path):
        where = f"{path} line {n} (id {parts[0]})"
        if len(parts) < 4:
            raise UserInputError(f"{where}: expected 'CAMERA_ID MODEL WIDTH HEIGHT PARAMS[]', got {len(parts)} fields")
        params = _numbers(parts[4:], where, "camera intrinsics")
        width, height = _numbers(parts[2:4], where, "the image width and height")
        check_camera(where, parts[1], width, height, params)


def check_images_txt(path: Path) -> None:
    """Pose lines (every other data line): IMAGE_ID QW QX QY QZ TX TY TZ CAMERA_ID NAME.
    Blank lines count only as an image's (empty) list of 2D points."""
    pose_line = True
    with open(path) as fh:
        for n, line in enumerate(fh, 1):
            if line.startswith("#") or (pose_line and not line.strip()):
                continue
            if pose_line:
                parts = line.split()
                if len(parts) < 10:
                    raise UserInputError(f"{path} line {n}: expected 'IMAGE_ID QW QX QY QZ TX TY TZ CAMERA_ID NAME', got {len(parts)} fields")
                try:
                    int(parts[0]), int(parts[8])
                except ValueError:
                    raise UserInputError(f"{path} line {n}: image and camera ids must be whole numbers") from None
                check_pose(_numbers(parts[1:8], f"{path} line {n}", "pose fields"), f"{path} line {n}")
            pose_line = not pose_line


def check_frames_txt(path: Path) -> None:
    """FRAME_ID RIG_ID QW QX QY QZ TX TY TZ NUM_DATA_IDS (SENSOR_TYPE SENSOR_ID DATA_ID)[]"""
    for n, parts in _data_lines(path):
        where = f"{path} line {n} (frame {parts[0]})"
        if len(parts) < 10:
            raise UserInputError(f"{where}: expected 'FRAME_ID RIG_ID QW QX QY QZ TX TY TZ NUM_DATA_IDS ...', got {len(parts)} fields")
        check_pose(_numbers(parts[2:9], where, "pose fields"), where, "rig_from_world pose")


def check_rigs_txt(path: Path) -> None:
    """RIG_ID NUM_SENSORS REF_TYPE REF_ID (TYPE ID HAS_POSE [QW QX QY QZ TX TY TZ])[]"""
    for n, parts in _data_lines(path):
        where = f"{path} line {n} (rig {parts[0]})"
        i = 4
        while i + 3 <= len(parts):
            sensor, has_pose = parts[i + 1], parts[i + 2]
            i += 3
            if has_pose == "1":
                check_pose(_numbers(parts[i:i + 7], where, "sensor poses"), f"{where} sensor {sensor}", "sensor_from_rig pose")
                i += 7


def check_points3d_txt(path: Path) -> None:
    """POINT3D_ID X Y Z R G B ERROR TRACK[]: finite positions."""
    for n, parts in _data_lines(path):
        where = f"{path} line {n} (id {parts[0]})"
        require_finite(_numbers(parts[1:4], where, "3D point"), where, "3D point")


def check_model_files(model_dir: Path) -> None:
    """Check every COLMAP model file in ``model_dir`` (see the module docstring)."""
    for name, check in (("cameras.txt", check_cameras_txt), ("rigs.txt", check_rigs_txt), ("frames.txt", check_frames_txt),
                        ("images.txt", check_images_txt), ("points3D.txt", check_points3d_txt),
                        ("cameras.bin", check_cameras_bin), ("rigs.bin", check_rigs_bin), ("frames.bin", check_frames_bin)):
        if (model_dir / name).is_file():
            check(model_dir / name)
    points2d = check_images_bin(model_dir / "images.bin") if (model_dir / "images.bin").is_file() else None
    if (model_dir / "points3D.bin").is_file():
        check_points3d_bin(model_dir / "points3D.bin", points2d)


def pose_source(model_dir: Path) -> str | None:
    """The file that holds the poses pycolmap uses: ``frames`` when the model
    has rigs and frames (COLMAP 3.12 on), else None (the images' own)."""
    ext = ".txt" if (model_dir / "cameras.txt").is_file() else ".bin"
    return "frames" if (model_dir / f"frames{ext}").is_file() else None
