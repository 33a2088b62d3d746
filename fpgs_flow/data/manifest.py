"""The ingest manifest: parquet tables that every downstream stage reads.

Schema version 1 (documented in docs/datasets.md):

- ``frames.parquet``: one row per image (see :data:`FRAMES_SCHEMA`).
- ``objects.parquet`` (optional): one row per tracked object and annotated
  frame (static objects: ``frame_index = -1``).
- ``points.parquet`` (optional): initial 3D points with colours.
- ``dynamic_points.parquet`` (optional): points of moving objects, each with
  its instance id and the frame index it was measured at (KITTI-360's
  dynamic LiDAR maps).
- ``dataset.json``: schema_version, reader, root (the dataset root; image
  paths are relative to it), sequences, undistorted, counts of skipped
  frames. No path in it is absolute (older manifests with an absolute root
  still load). A path is recorded as :class:`fpgs_flow.recorded_paths.RecordedPaths`
  says: the ingest stage writes a dataset of the project as
  ``project:datasets/city``, against the project folder as its key names the
  dataset's files, so the manifest's bytes do not depend on where the
  workspace sits; an undistorted copy kept in the artifact is ``undistorted``;
  ``fpgs-flow ingest --out`` writes paths relative to the manifest folder.
  See :func:`manifest_root`.
"""

from __future__ import annotations

import json
import os
import tempfile
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from fpgs_flow.errors import UserInputError
from fpgs_flow.recorded_paths import PROJECT, RecordedPaths, is_inside, resolve_recorded

from .common import read_json

SCHEMA_VERSION = 1

FRAMES_SCHEMA = pa.schema(
    [
        ("frame_id", pa.string()),
        ("sequence", pa.string()),
        ("camera", pa.string()),
        ("frame_index", pa.int64()),
        ("timestamp", pa.float64()),
        ("image_path", pa.string()),
        ("width", pa.int32()),
        ("height", pa.int32()),
        ("camera_model", pa.string()),
        ("fx", pa.float64()),
        ("fy", pa.float64()),
        ("cx", pa.float64()),
        ("cy", pa.float64()),
        ("distortion", pa.list_(pa.float64())),
        ("cam_to_world", pa.list_(pa.float64(), 16)),
        ("split", pa.string()),
        ("semantic_path", pa.string()),
        ("depth_path", pa.string()),
    ]
)

OBJECTS_SCHEMA = pa.schema(
    [
        ("instance_id", pa.int64()),
        ("semantic_id", pa.int32()),
        ("label", pa.string()),
        ("frame_index", pa.int64()),
        ("obj_to_world", pa.list_(pa.float64(), 16)),
        ("sequence", pa.string()),
        ("dynamic", pa.bool_()),
        ("start_frame", pa.int64()),
        ("end_frame", pa.int64()),
    ]
)

POINTS_SCHEMA = pa.schema(
    [
        ("x", pa.float64()),
        ("y", pa.float64()),
        ("z", pa.float64()),
        ("r", pa.uint8()),
        ("g", pa.uint8()),
        ("b", pa.uint8()),
        ("sequence", pa.string()),
    ]
)

DYNAMIC_POINTS_SCHEMA = pa.schema(
    [*POINTS_SCHEMA, ("instance_id", pa.int64()), ("timestamp", pa.int64())]
)

#: Camera models a frame may carry: PINHOLE (no distortion) or OPENCV with
#: ``distortion = [k1, k2, p1, p2]`` (every supported COLMAP model maps to it).
FRAME_CAMERA_MODELS = ("PINHOLE", "OPENCV")


@dataclass
class Manifest:
    """A loaded manifest folder."""

    path: Path
    root: Path
    info: dict[str, Any]
    frames: pa.Table
    objects: pa.Table | None = None
    points: pa.Table | None = None
    dynamic_points: pa.Table | None = None

    @property
    def n_frames(self) -> int:
        return self.frames.num_rows

    @property
    def sequences(self) -> list[str]:
        return list(self.info.get("sequences", []))

    def cam_to_world(self) -> np.ndarray:
        """(N, 4, 4) float64 camera-to-world matrices, OpenCV axes."""
        flat = self.frames.column("cam_to_world").combine_chunks().flatten().to_numpy()
        return flat.reshape(-1, 4, 4)

    def intrinsics(self) -> np.ndarray:
        """(N, 4) float64 [fx, fy, cx, cy]."""
        return np.stack([self.frames.column(k).to_numpy() for k in ("fx", "fy", "cx", "cy")], axis=1)

    def frame_rows(self, split: str | None = None) -> list[dict[str, Any]]:
        rows = self.frames.to_pylist()
        return rows if split is None else [r for r in rows if r["split"] == split]

    def image_file(self, row: dict[str, Any]) -> Path:
        return self.root / row["image_path"]

    def points_xyz_rgb(self) -> tuple[np.ndarray, np.ndarray] | None:
        if self.points is None:
            return None
        xyz = np.stack([self.points.column(k).to_numpy() for k in ("x", "y", "z")], axis=1)
        rgb = np.stack([self.points.column(k).to_numpy() for k in ("r", "g", "b")], axis=1)
        return xyz, rgb


def non_finite_rows(*columns: Any) -> np.ndarray:
    """Indices of the rows where any of the (equal-length) numeric columns
    is NaN or infinite."""
    bad = np.zeros(len(columns[0]), dtype=bool)
    for col in columns:
        arr = np.asarray(col, dtype=np.float64)
        bad |= ~np.isfinite(arr).all(axis=tuple(range(1, arr.ndim)))
    return np.flatnonzero(bad)


def require_finite(values: Any, where: str, what: str) -> None:
    """Raise UserInputError naming ``where`` (file and row) when ``values`` hold NaN or infinity."""
    if not np.all(np.isfinite(np.asarray(values, dtype=np.float64))):
        raise UserInputError(f"{where}: {what} contains NaN or infinite values")


def require_finite_rows(columns: Sequence[Any], where: Callable[[int], str], what: str) -> None:
    """:func:`require_finite` for the rows of equal-length ``columns``;
    ``where(i)`` names the first bad row (called only when there is one)."""
    bad = non_finite_rows(*columns)
    if len(bad):
        raise UserInputError(f"{where(int(bad[0]))}: {what} contains NaN or infinite values")


#: frame fields that must be finite numbers (None allowed where optional)
_FINITE_FRAME_FIELDS = ("fx", "fy", "cx", "cy", "distortion", "cam_to_world", "timestamp")


def check_finite(result: IngestResult) -> None:
    """The last gate before writing: no NaN or infinity in any frame or
    point, whichever reader produced them (readers name their own file and
    line first; this names the frame or the point row)."""
    for row in result.frames:
        for key in _FINITE_FRAME_FIELDS:
            if row.get(key) is not None:
                require_finite(row[key], f"{result.root}: frame {row.get('frame_id')}", key)
    for name, pts in (("points", result.points), ("dynamic points", result.dynamic_points)):
        if pts is not None:
            require_finite_rows((pts["x"], pts["y"], pts["z"]),
                                lambda i: f"{result.root}: {name} row {i} (of {len(pts['x'])})", "position")


@dataclass
class IngestResult:
    """What a reader produced, before it is written."""

    reader: str
    root: Path
    frames: list[dict[str, Any]]
    sequences: list[str]
    objects: list[dict[str, Any]] | None = None
    points: dict[str, np.ndarray] | None = None  # x y z r g b [sequence]
    #: x y z r g b sequence instance_id timestamp (frame index)
    dynamic_points: dict[str, np.ndarray] | None = None
    undistorted: bool = False
    source_root: Path | None = None
    skipped: dict[str, int] = field(default_factory=dict)
    extra: dict[str, Any] = field(default_factory=dict)


def frames_table(rows: list[dict[str, Any]]) -> pa.Table:
    cols = {name: [r.get(name) for r in rows] for name in FRAMES_SCHEMA.names}
    return pa.Table.from_pydict(cols, schema=FRAMES_SCHEMA)


def objects_table(rows: list[dict[str, Any]]) -> pa.Table:
    cols = {name: [r.get(name) for r in rows] for name in OBJECTS_SCHEMA.names}
    return pa.Table.from_pydict(cols, schema=OBJECTS_SCHEMA)


def points_table(points: dict[str, np.ndarray]) -> pa.Table:
    n = len(points["x"])
    seq = points.get("sequence")
    cols = {
        "x": pa.array(np.asarray(points["x"], np.float64)),
        "y": pa.array(np.asarray(points["y"], np.float64)),
        "z": pa.array(np.asarray(points["z"], np.float64)),
        "r": pa.array(np.asarray(points["r"], np.uint8)),
        "g": pa.array(np.asarray(points["g"], np.uint8)),
        "b": pa.array(np.asarray(points["b"], np.uint8)),
        "sequence": pa.array(list(seq) if seq is not None else [None] * n, pa.string()),
    }
    return pa.Table.from_pydict(cols, schema=POINTS_SCHEMA)


def dynamic_points_table(points: dict[str, np.ndarray]) -> pa.Table:
    base = points_table(points)
    return pa.Table.from_arrays(
        [*base.columns, pa.array(np.asarray(points["instance_id"], np.int64)),
         pa.array(np.asarray(points["timestamp"], np.int64))], schema=DYNAMIC_POINTS_SCHEMA)


def sequence_rows(table: pa.Table, sequence: str | None) -> pa.Table:
    """The rows of ``sequence`` plus the rows without one (shared by every
    sequence); all rows when ``sequence`` is None or the table has no
    ``sequence`` column."""
    if sequence is None or "sequence" not in table.column_names:
        return table
    seq = np.asarray(table.column("sequence").to_pylist(), dtype=object)
    return table.filter((seq == sequence) | (seq == None))  # noqa: E711


def _atomic_write_table(table: pa.Table, path: Path) -> None:
    fd, tmp = tempfile.mkstemp(prefix=path.name + ".", suffix=".tmp", dir=path.parent)
    os.close(fd)
    try:
        pq.write_table(table, tmp, compression="zstd")
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def write_manifest(result: IngestResult, out_dir: str | Path, paths: RecordedPaths | None = None) -> Path:
    """Write the tables and dataset.json into ``out_dir``. Each file is written
    to a temporary name and renamed, so a failed ingest leaves an earlier
    manifest intact. ``paths`` says how its paths are recorded (default:
    relative to ``out_dir``)."""
    out = Path(out_dir)
    paths = paths or RecordedPaths()
    out.mkdir(parents=True, exist_ok=True)
    if not result.frames:
        raise UserInputError(f"no frames to write for dataset {result.root} (skipped: {result.skipped})")
    check_finite(result)
    _atomic_write_table(frames_table(result.frames), out / "frames.parquet")
    for name, rows, build in (("objects.parquet", result.objects, objects_table),):
        if rows:
            _atomic_write_table(build(rows), out / name)
        else:
            (out / name).unlink(missing_ok=True)
    if result.points is not None and len(result.points["x"]):
        _atomic_write_table(points_table(result.points), out / "points.parquet")
    else:
        (out / "points.parquet").unlink(missing_ok=True)
    if result.dynamic_points is not None and len(result.dynamic_points["x"]):
        _atomic_write_table(dynamic_points_table(result.dynamic_points), out / "dynamic_points.parquet")
    else:
        (out / "dynamic_points.parquet").unlink(missing_ok=True)
    info = {
        "schema_version": SCHEMA_VERSION,
        "reader": result.reader,
        "root": paths.record(result.root, out),
        "sequences": result.sequences,
        "undistorted": bool(result.undistorted),
        "n_frames": len(result.frames),
        "skipped": result.skipped,
    }
    if result.source_root is not None:
        info["source_root"] = paths.record(result.source_root, out)
    # a reader's extra paths (the COLMAP model folder...) are recorded the same way
    info.update({k: _portable(v, out, paths) for k, v in result.extra.items()})
    tmp = out / "dataset.json.tmp"
    tmp.write_text(json.dumps(info, indent=1))
    os.replace(tmp, out / "dataset.json")
    return out


def manifest_table_file(manifest_dir: str | Path, table: str) -> Path:
    """The file of one table ("frames", "points", "objects", "dynamic_points") of a manifest folder."""
    return Path(manifest_dir) / f"{table}.parquet"


def read_manifest_table(manifest_dir: str | Path, table: str, columns: list[str] | None = None) -> pa.Table | None:
    """One table of a manifest folder (only ``columns``, when given), or None
    when the folder has none; for readers that need less than :func:`load_manifest`."""
    f = manifest_table_file(manifest_dir, table)
    return pq.read_table(f, columns=columns) if f.is_file() else None


def read_sequence_rows(manifest_dir: str | Path, table: str, sequence: str | None) -> pa.Table | None:
    """The :func:`sequence_rows` of one table of a manifest folder; None when
    the folder has no such table or the sequence no rows in it."""
    t = read_manifest_table(manifest_dir, table)
    if t is None:
        return None
    t = sequence_rows(t, sequence)
    return t if t.num_rows else None


def xyz_rgb(table: pa.Table) -> tuple[np.ndarray, np.ndarray]:
    """(xyz float64 (N, 3), rgb uint8 (N, 3)) of a points table's rows."""
    xyz = np.stack([table.column(k).to_numpy() for k in ("x", "y", "z")], axis=1).astype(np.float64)
    rgb = np.stack([table.column(k).to_numpy() for k in ("r", "g", "b")], axis=1).astype(np.uint8)
    return xyz, rgb


def _portable(value: Any, out: Path, paths: RecordedPaths) -> Any:
    """An absolute path among a reader's extra facts, recorded by ``paths``."""
    if isinstance(value, Path) or (isinstance(value, str) and os.path.isabs(value)):
        return paths.record(value, out)
    return value


def manifest_root(manifest_dir: str | Path, recorded: str, dataset_root: str | Path | None = None,
                  project: str | Path | None = None) -> Path:
    """The dataset root of a manifest folder whose dataset.json records
    ``recorded`` (``project:REL``: relative to the ``project`` folder; else
    relative to the manifest folder; absolute in older manifests).

    When that root does not exist here (the dataset lives outside a project
    that was moved, or cluster workers mount it elsewhere), the pipeline's
    current dataset root ``dataset_root`` is used instead, unless the
    recorded root is inside the manifest folder (an undistorted copy must be
    there). A root recorded against the project, read where the project
    folder is not known, is the pipeline's dataset root when one is given
    (the ingest key names the dataset's files by their place in the project,
    so a key holds one such root). Neither existing is a one-line UserInputError."""
    if recorded.startswith(PROJECT) and project is None and dataset_root is not None and Path(dataset_root).is_dir():
        return Path(dataset_root)
    found = resolve_recorded(recorded, manifest_dir, project)
    if found.is_dir():
        return found
    if dataset_root is not None and not is_inside(recorded) and Path(dataset_root).is_dir():
        return Path(dataset_root)
    info = Path(manifest_dir) / "dataset.json"
    also = f", nor does the pipeline's dataset root {dataset_root}" if dataset_root is not None else ""
    raise UserInputError(
        f"{info}: dataset root {recorded!r} ({found}) does not exist{also}; point the pipeline's dataset "
        "manifest 'root' at the dataset, or re-run the ingest (`fpgs-flow run ... --force ingest`)")


def load_manifest(path: str | Path, dataset_root: str | Path | None = None, project: str | Path | None = None) -> Manifest:
    """Load a manifest folder written by the ingest stage; its dataset root
    is resolved by :func:`manifest_root` (``dataset_root``: the pipeline's,
    ``project``: the pipeline's folder)."""
    p = Path(path)
    info_file = p / "dataset.json"
    frames_file = manifest_table_file(p, "frames")
    if not info_file.is_file():
        raise FileNotFoundError(f"{info_file}: not found (is {p} an ingest manifest folder?)")
    if not frames_file.is_file():
        raise FileNotFoundError(f"{frames_file}: not found")
    info = read_json(info_file)
    version = info.get("schema_version")
    if version != SCHEMA_VERSION:
        raise UserInputError(f"{info_file}: schema_version {version!r} is not supported (this code reads {SCHEMA_VERSION})")
    frames = pq.read_table(frames_file)
    missing = [n for n in FRAMES_SCHEMA.names if n not in frames.column_names]
    if missing:
        raise UserInputError(f"{frames_file}: missing columns {', '.join(missing)}")
    if not isinstance(info.get("root"), str):
        raise UserInputError(f"{info_file}: field 'root' is missing or not a path")
    root = manifest_root(p, info["root"], dataset_root, project)
    return Manifest(path=p, root=root, info=info, frames=frames, objects=read_manifest_table(p, "objects"),
                    points=read_manifest_table(p, "points"), dynamic_points=read_manifest_table(p, "dynamic_points"))
