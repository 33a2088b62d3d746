"""KITTI-360 reader (official layout) into a manifest.

Rectified perspective cameras 00 and 01 only (the fisheye cameras 02 and 03
are refused: they cannot be undistorted to pinhole). Camera-to-world is
``pose @ cam_to_pose @ inv(R_rect)`` as in the official devkit, from
``data_poses/<seq>/poses.txt`` (IMU -> world); when only
``cam0_to_world.txt`` exists, camera 01 is placed through the calibrated rig.
3D boxes come from ``data_3d_bboxes/train_full/<seq>.xml`` (else ``train/``):
dynamic objects give one ``objects.parquet`` row per annotated frame,
static ones a single row with ``frame_index = -1``. Static LiDAR maps
(``data_3d_semantics/train/<seq>/static/*.ply``) become ``points.parquet``,
dynamic ones (``dynamic/*.ply``, with instance ids and timestamps)
``dynamic_points.parquet``.
"""

from __future__ import annotations

import xml.etree.ElementTree as ET
from pathlib import Path
from typing import Any, Callable

import numpy as np
from pydantic import field_validator

from fpgs_flow.errors import UserInputError

from . import labels as L
from .common import ImageChecker, camera_columns, camera_names, check_size, checked_frame_range, parse_frame_range, split_for
from .manifest import IngestResult, require_finite_rows
from .readers import DatasetReader, ReadContext, ReaderOptions, dataset_root, has_images, option, register_reader, tree

from .kitti360_files import CAMERAS, parse_floats, read_calibration, read_poses, read_timestamps  # noqa: F401  (the reader's API)

#: the side-looking fisheye cameras (MEI model, calibration/image_0x.yaml): not pinhole, refused
FISHEYE_CAMERAS = ("02", "03")


def read_bboxes(path: Path, sequence: str, start: int | None = None, end: int | None = None) -> list[dict]:
    """Objects of a data_3d_bboxes XML as objects.parquet rows."""
    try:
        tree = ET.parse(path)
    except ET.ParseError as e:
        line, col = e.position
        raise UserInputError(f"{path} line {line} column {col}: malformed XML ({e.msg if hasattr(e, 'msg') else e})") from None
    rows = []
    for obj in tree.getroot():
        where = f"{path} <{obj.tag}>"

        def text(tag: str) -> str:
            node = obj.find(tag)
            if node is None or node.text is None:
                raise UserInputError(f"{where}: missing <{tag}>")
            return node.text

        tr = obj.find("transform")
        if tr is None or tr.find("data") is None:
            raise UserInputError(f"{where}: missing <transform><data>")
        m = parse_floats(tr.find("data").text or "", f"{where} <transform>")
        if len(m) != 16 or not np.all(np.isfinite(m)):
            raise UserInputError(f"{where}: <transform> must hold 16 finite numbers, got {len(m)}")
        try:
            kitti_id = int(text("semanticId"))
            label_id = L.kitti_id_to_label_id(kitti_id)
            inst = int(text("instanceId"))
            ts = int(text("timestamp"))
            s, e = int(text("start_frame")), int(text("end_frame"))
        except ValueError as err:
            raise UserInputError(f"{where}: {err}") from None
        if ts >= 0:
            if (start is not None and ts < start) or (end is not None and ts > end):
                continue
        elif (start is not None and e < start) or (end is not None and s > end):
            continue
        rows.append(
            {
                "instance_id": label_id * 1000 + inst,
                "semantic_id": label_id,
                "label": L.BY_ID[label_id].name,
                "frame_index": ts,
                "obj_to_world": m.tolist(),
                "sequence": sequence,
                "dynamic": ts >= 0,
                "start_frame": s,
                "end_frame": e,
            }
        )
    return rows


def read_static_points(seq_dir: Path, sequence: str, start: int | None, end: int | None) -> dict[str, np.ndarray] | None:
    """The static LiDAR maps ``static/<start>_<end>.ply`` overlapping the frame range."""
    return _read_semantic_points(seq_dir / "static", sequence, start, end, dynamic=False)


def read_dynamic_points(seq_dir: Path, sequence: str, start: int | None, end: int | None) -> dict[str, np.ndarray] | None:
    """The dynamic LiDAR maps ``dynamic/<start>_<end>.ply``: points of moving
    objects with their global ``instance`` id (semanticId * 1000 +
    instanceId) and ``timestamp`` (the frame they were measured at); points
    outside the frame range are dropped."""
    pts = _read_semantic_points(seq_dir / "dynamic", sequence, start, end, dynamic=True)
    if pts is None:
        return None
    keep = np.ones(len(pts["x"]), bool)
    if start is not None:
        keep &= pts["timestamp"] >= start
    if end is not None:
        keep &= pts["timestamp"] <= end
    return {k: np.asarray(v)[keep] for k, v in pts.items()} if keep.any() else None


def _read_semantic_points(folder: Path, sequence: str, start: int | None, end: int | None,
                          dynamic: bool) -> dict[str, np.ndarray] | None:
    from plyfile import PlyData

    files = sorted(folder.glob("*.ply")) if folder.is_dir() else []
    parts: list[dict[str, np.ndarray]] = []
    for f in files:
        try:
            a, b = (int(x) for x in f.stem.split("_"))
        except ValueError:
            continue
        if (start is not None and b < start) or (end is not None and a > end):
            continue
        try:
            v = PlyData.read(str(f))["vertex"]
        except Exception as e:
            raise UserInputError(f"{f}: cannot read PLY ({e})") from None
        names = {p.name for p in v.properties}
        need = ["x", "y", "z", "red", "green", "blue"] + (["instance", "timestamp"] if dynamic else [])
        missing = [n for n in need if n not in names]
        if missing:
            raise UserInputError(f"{f}: PLY vertex lacks {', '.join(missing)}")
        part = {"x": np.asarray(v["x"], np.float64), "y": np.asarray(v["y"], np.float64),
                "z": np.asarray(v["z"], np.float64), "r": np.asarray(v["red"], np.uint8),
                "g": np.asarray(v["green"], np.uint8), "b": np.asarray(v["blue"], np.uint8)}
        if dynamic:
            part["instance_id"] = np.asarray(v["instance"], np.int64)
            part["timestamp"] = np.asarray(v["timestamp"], np.int64)
        require_finite_rows((part["x"], part["y"], part["z"]), lambda i: f"{f}: vertex {i}", "position")
        parts.append(part)
    if not parts:
        return None
    out = {k: np.concatenate([p[k] for p in parts]) for k in parts[0]}
    out["sequence"] = np.asarray([sequence] * len(out["x"]), dtype=object)
    return out


def read_kitti360(
    root: str | Path,
    sequence: str,
    *,
    frames: str | tuple[int | None, int | None] | None = None,
    cameras: tuple[str, ...] | list[str] = CAMERAS,
    test_every: int = 8,
    checker: ImageChecker | None = None,
    progress: Callable[[float, str], None] | None = None,
) -> IngestResult:
    root = dataset_root(root)
    cameras = tuple(str(c).zfill(2) for c in cameras)
    for c in cameras:
        if c in FISHEYE_CAMERAS:
            raise UserInputError(f"{root / 'calibration' / f'image_{c}.yaml'}: KITTI-360 camera {c} is a fisheye camera (MEI model), which "
                                 f"the ingest cannot undistort to pinhole; ingest the perspective cameras {', '.join(CAMERAS)} "
                                 f"(cameras: [{', '.join(CAMERAS)}]) or rectify its images to a perspective camera first")
        if c not in CAMERAS:
            raise UserInputError(f"camera {c!r} is not a KITTI-360 perspective camera (choose from {', '.join(CAMERAS)})")
    start, end = parse_frame_range(frames) if isinstance(frames, str) or frames is None else frames
    report = progress or (lambda f, m: None)
    checker = checker or ImageChecker()
    calib = read_calibration(root, cameras)

    pose_dir = root / "data_poses" / sequence
    if (pose_dir / "poses.txt").is_file():
        imu = read_poses(pose_dir / "poses.txt", 12)
        cam_poses = {c: {f: p @ calib[c]["cam_to_pose"] @ np.linalg.inv(calib[c]["R_rect"]) for f, p in imu.items()} for c in cameras}
        pose_source = "poses.txt"
    elif (pose_dir / "cam0_to_world.txt").is_file():
        cam0 = read_poses(pose_dir / "cam0_to_world.txt", 16)
        rig = read_calibration(root, ("00",) + tuple(c for c in cameras if c != "00"))
        rect_to_pose = {c: rig[c]["cam_to_pose"] @ np.linalg.inv(rig[c]["R_rect"]) for c in rig}
        cam_poses = {c: {f: p @ np.linalg.inv(rect_to_pose["00"]) @ rect_to_pose[c] for f, p in cam0.items()} for c in cameras}
        pose_source = "cam0_to_world.txt"
    else:
        raise FileNotFoundError(f"{pose_dir}: neither poses.txt nor cam0_to_world.txt found")

    raw = root / "data_2d_raw" / sequence
    if not raw.is_dir():
        raise FileNotFoundError(f"{raw}: image folder of sequence {sequence!r} not found")
    in_range = lambda f: (start is None or f >= start) and (end is None or f <= end)  # noqa: E731
    posed = sorted(f for f in cam_poses[cameras[0]] if in_range(f))
    on_disk = set()
    for c in cameras:
        d = raw / f"image_{c}" / "data_rect"
        if d.is_dir():
            on_disk |= {int(p.stem) for p in d.glob("*.png") if p.stem.isdigit() and in_range(int(p.stem))}
    skipped = {"no_pose": len(on_disk - set(posed))}
    rows = []
    total = len(posed) * len(cameras)
    done = 0
    for c in cameras:
        stamps = read_timestamps(raw / f"image_{c}" / "timestamps.txt")
        k = calib[c]["K"]
        w, h = calib[c]["size"]
        for i, f in enumerate(posed):
            rel = f"data_2d_raw/{sequence}/image_{c}/data_rect/{f:010d}.png"
            size = checker.size(root / rel, f"{pose_dir / pose_source} frame {f}")
            check_size(root / rel, size, (w, h), f"{root / 'calibration' / 'perspective.txt'} S_rect_{c}")
            sem = f"data_2d_semantics/train/{sequence}/image_{c}/semantic/{f:010d}.png"
            dep = f"depths/{sequence}/image_{c}/{f:010d}.npy"
            c2w = cam_poses[c][f]
            rows.append(
                {
                    "frame_id": f"{sequence}/image_{c}/{f:010d}",
                    "sequence": sequence,
                    "camera": c,
                    "frame_index": int(f),
                    "timestamp": stamps[f] if stamps is not None and f < len(stamps) else None,
                    "image_path": rel,
                    **camera_columns(w, h, float(k[0, 0]), float(k[1, 1]), float(k[0, 2]), float(k[1, 2]), [], c2w),
                    "split": split_for(i, test_every),
                    "semantic_path": sem if (root / sem).is_file() else None,
                    "depth_path": dep if (root / dep).is_file() else None,
                }
            )
            done += 1
            report(done / max(1, total), f"checked frame {f} camera {c}")

    objects = None
    for split in ("train_full", "train"):
        xml = root / "data_3d_bboxes" / split / f"{sequence}.xml"
        if xml.is_file():
            lo = posed[0] if posed and start is None else start
            hi = posed[-1] if posed and end is None else end
            objects = read_bboxes(xml, sequence, lo, hi)
            break
    points = read_static_points(root / "data_3d_semantics" / "train" / sequence, sequence, start, end)
    dynamic_points = read_dynamic_points(root / "data_3d_semantics" / "train" / sequence, sequence, start, end)
    return IngestResult(
        reader="kitti360",
        root=root,
        frames=rows,
        sequences=[sequence],
        objects=objects,
        points=points,
        dynamic_points=dynamic_points,
        skipped=skipped,
        extra={"pose_source": pose_source, "cameras": list(cameras), "frame_range": [start, end], "test_every": test_every},
    )


class Kitti360Options(ReaderOptions):
    test_every: int = option(8, "Every N-th posed frame is a test frame; 0 = none.", ge=0, le=1_000_000)
    #: None: every sequence of data_poses/ (the file list); an ingest needs one
    sequence: str | None = option(None, "Sequence name, e.g. 2013_05_28_drive_0000_sync (repeatable).")
    frames: str | None = option(None, "Frame range START:END (inclusive).")
    cameras: tuple[str, ...] = option(CAMERAS, "Comma-separated perspective cameras.")

    @field_validator("frames")
    @classmethod
    def _frames(cls, v: str | None) -> str | None:
        return checked_frame_range(v)

    @field_validator("cameras", mode="before")
    @classmethod
    def _cameras(cls, v: Any) -> Any:
        return camera_names(v)  # the CLI's "00,01" as well


@register_reader
class Kitti360Reader(DatasetReader):
    name = "kitti360"
    summary = "KITTI-360 sequence(s), rectified perspective cameras."
    layout = "calibration/perspective.txt"
    root_help = "KITTI-360 root (calibration/, data_poses/, data_2d_raw/ ...)."
    options = Kitti360Options
    per_sequence = True
    init_lines = ('# frames: "0:199"        # START:END (inclusive) of every sequence; all frames when unset',
                  'cameras: ["00", "01"]   # the perspective cameras (02/03 are fisheye)')

    def detect(self, root: Path) -> bool:
        return (root / "calibration" / "perspective.txt").is_file()

    def read(self, root: Path, options: Kitti360Options, ctx: ReadContext) -> IngestResult:
        if options.sequence is None:
            raise UserInputError(f"{root}: kitti360 ingest needs a sequence (one of {', '.join(self.sequences(root)) or 'none found'})")
        return read_kitti360(root, options.sequence, frames=options.frames, cameras=options.cameras,
                             test_every=options.test_every, checker=ctx.checker, progress=ctx.progress)

    def sequences(self, root: Path) -> list[str]:
        return sorted(p.name for p in (root / "data_poses").glob("*") if p.is_dir())

    def files(self, root: Path, options: Kitti360Options) -> list[Path]:
        files = tree(root / "calibration")
        for s in [options.sequence] if options.sequence else self.sequences(root):
            # data_3d_semantics: the static and the dynamic LiDAR maps are both read
            for d in (f"data_poses/{s}", f"data_2d_raw/{s}", f"data_2d_semantics/train/{s}",
                      f"data_3d_semantics/train/{s}", f"depths/{s}"):
                files += tree(root / d)
            files += [f for split in ("train", "train_full") if (f := root / "data_3d_bboxes" / split / f"{s}.xml").is_file()]
        return files

    def has_label_maps(self, root: Path, sequences: list[str]) -> bool:
        return bool(sequences) and all(has_images(root / "data_2d_semantics" / "train" / s) for s in sequences)
