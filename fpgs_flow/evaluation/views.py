"""Evaluation views: which cameras to render, rendering them to files, and
reading a rendered view set back.

Two kinds of views are rendered:

* ``test``: the test-split frames of the manifest (metrics against palette
  ground truth, content preservation, style fidelity, semantic accuracy);
* ``trajectory``: runs of consecutive frames of a sequence (by frame index),
  optionally with poses interpolated between captured frames (rotation
  slerp, linear translation), for the warp error of pairs (i, i+1) and
  (i, i+3) / (i, i+5) along a continuous camera path, as in the paper.

A view set folder holds ``<view_id>.png`` (RGB), ``<view_id>.depth.npy``
(float32 camera z-depth, 0 where empty), ``<view_id>.alpha.npy`` (float32)
and, for stores with semantic latents, ``<view_id>.latents.npy`` (float16,
alpha-weighted rendered latents), plus ``_info.json``; the index
``views.parquet`` has one row per view (:data:`VIEW_COLUMNS`).
"""

from __future__ import annotations

import json
import re
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from fpgs_flow.errors import UserInputError

from .parts import of_part

VIEW_COLUMNS = ("view_id", "kind", "trajectory", "step", "frame_id", "sequence", "frame_index", "image_path",
                "semantic_path", "width", "height", "fx", "fy", "cx", "cy", "cam_to_world", "image", "depth",
                "alpha", "latents", "render_seconds")


@dataclass
class ViewSpec:
    """One camera to render, with where it came from."""

    view_id: str
    kind: str  # "test" | "trajectory"
    camera: Any  # fpgs_flow.gaussians.camera.Camera
    frame_id: str | None = None
    sequence: str | None = None
    frame_index: int | None = None
    image_path: str | None = None  # relative to the dataset root (captured frames only)
    semantic_path: str | None = None
    trajectory: int = -1
    step: int = -1


def interpolate_pose(a: np.ndarray, b: np.ndarray, t: float) -> np.ndarray:
    """Camera-to-world pose between ``a`` (t = 0) and ``b`` (t = 1)."""
    from scipy.spatial.transform import Rotation, Slerp

    rots = Rotation.from_matrix(np.stack([a[:3, :3], b[:3, :3]]))
    out = np.eye(4)
    out[:3, :3] = Slerp([0.0, 1.0], rots)([t]).as_matrix()[0]
    out[:3, 3] = (1 - t) * a[:3, 3] + t * b[:3, 3]
    return out


def _camera(row: Mapping[str, Any], scale: float):
    from fpgs_flow.gaussians.camera import Camera

    cam = Camera.from_row(row)
    return cam.scaled(scale) if scale != 1.0 else cam


def select_views(
    frames: Sequence[Mapping[str, Any]],
    *,
    split: str = "test",
    max_views: int | None = None,
    scale: float = 1.0,
    trajectory_runs: int = 1,
    trajectory_length: int = 6,
    trajectory_substeps: int = 1,
) -> list[ViewSpec]:
    """Views to render from frames.parquet rows (see module doc). ``split``
    is ``test``, ``train``, ``all`` or ``none``; trajectory runs are spread
    evenly over each sequence's frames."""
    if split not in ("test", "train", "all", "none"):
        raise UserInputError(f"split must be test, train, all or none, got {split!r}")
    views: list[ViewSpec] = []
    if split != "none":
        rows = [r for r in frames if split == "all" or r.get("split") == split]
        if max_views is not None and len(rows) > max_views:
            keep = np.linspace(0, len(rows) - 1, max_views).round().astype(int)
            rows = [rows[i] for i in keep]
        for i, r in enumerate(rows):
            views.append(ViewSpec(f"test_{i:04d}", "test", _camera(r, scale), r.get("frame_id"), r.get("sequence"),
                                  r.get("frame_index"), r.get("image_path"), r.get("semantic_path")))
    if trajectory_runs <= 0:
        return views
    by_seq: dict[str, list[Mapping[str, Any]]] = {}
    for r in frames:
        by_seq.setdefault(str(r.get("sequence")), []).append(r)
    run = 0
    sub = max(1, int(trajectory_substeps))
    need = int(np.ceil((trajectory_length - 1) / sub)) + 1  # captured frames per run
    for seq in sorted(by_seq):
        rows = sorted(by_seq[seq], key=lambda r: (r.get("frame_index") or 0, str(r.get("frame_id"))))
        if len(rows) < need:
            continue
        starts = sorted(set(np.linspace(0, len(rows) - need, trajectory_runs).round().astype(int).tolist()))
        for s in starts:
            for k in range(trajectory_length):
                j, frac = divmod(k, sub)
                a = rows[s + j]
                cam = _camera(a, scale)
                if frac:
                    b = rows[s + j + 1]
                    cam.cam_to_world = interpolate_pose(cam.cam_to_world, _camera(b, scale).cam_to_world, frac / sub)
                exact = frac == 0
                views.append(ViewSpec(f"traj{run:02d}_{k:03d}", "trajectory", cam, a.get("frame_id") if exact else None,
                                      a.get("sequence"), a.get("frame_index"), a.get("image_path") if exact else None,
                                      a.get("semantic_path") if exact else None, run, k))
            run += 1
    return views


def chunk_label(index: int, count: int) -> str:
    """The ``chunk`` partition value of part ``index`` of ``count``."""
    return f"c{index:03d}of{count:03d}"


def views_of_chunk(views: Sequence[Any], label: str) -> list[Any]:
    """The views of chunk ``label`` (``chunk_label``): every ``count``-th
    view from the ``index``-th. Strided, not contiguous: a capture's cost per
    view changes along it (orbit views see the whole town, street views a
    street), so contiguous parts were up to 4x apart in time and two workers
    waited on the slowest; a part beyond the views is empty.
    :func:`join_chunks` restores the order."""
    return of_part(views, chunk_part(label))


def chunk_part(label: str) -> tuple[int, int]:
    """(index, count) of a chunk label ``cIofN``."""
    m = re.fullmatch(r"c(\d+)of(\d+)", label)
    if m is None or not int(m[1]) < int(m[2]):
        raise UserInputError(f"chunk {label!r} is not cIofN with I < N")
    return int(m[1]), int(m[2])


def join_chunks(parts: Sequence[Sequence[Any]]) -> list[Any]:
    """The items of all ``count`` chunks (in chunk order, each as
    :func:`views_of_chunk` cut it) in their original order."""
    count = len(parts)
    if any(len(parts[i]) < len(parts[i + 1]) or len(parts[0]) - len(parts[i]) > 1 for i in range(count - 1)):
        raise UserInputError(f"chunk sizes {[len(p) for p in parts]} are not those of one strided split")
    return [parts[j % count][j // count] for j in range(sum(len(p) for p in parts))]


def instance_transforms_by_frame(objects: Any | None) -> dict[tuple[str | None, int], dict[int, np.ndarray]]:
    """(sequence, frame_index) -> {instance_id: 4x4 obj_to_world} from an objects.parquet table."""
    if objects is None or objects.num_rows == 0:
        return {}
    out: dict[tuple[str | None, int], dict[int, np.ndarray]] = {}
    for r in objects.to_pylist():
        if r.get("frame_index") is None or r.get("obj_to_world") is None:
            continue
        key = (r.get("sequence"), int(r["frame_index"]))
        out.setdefault(key, {})[int(r["instance_id"])] = np.asarray(r["obj_to_world"], np.float64).reshape(4, 4)
    return out


def write_rgb_png(path: Path, rgb: np.ndarray) -> None:
    import cv2

    img = (np.clip(np.asarray(rgb, np.float32), 0, 1) * 255.0 + 0.5).astype(np.uint8)
    if not cv2.imwrite(str(path), np.ascontiguousarray(img[..., ::-1])):
        raise OSError(f"{path}: could not write PNG")


def read_rgb_float(path: str | Path) -> np.ndarray:
    """(H, W, 3) float32 RGB in [0, 1] from an image file."""
    import cv2

    img = cv2.imread(str(path), cv2.IMREAD_COLOR)
    if img is None:
        raise FileNotFoundError(f"cannot read image {path}")
    return cv2.cvtColor(img, cv2.COLOR_BGR2RGB).astype(np.float32) / 255.0


def view_row(v: ViewSpec, **files: Any) -> dict[str, Any]:
    c = v.camera
    row = {"view_id": v.view_id, "kind": v.kind, "trajectory": v.trajectory, "step": v.step, "frame_id": v.frame_id,
           "sequence": v.sequence, "frame_index": v.frame_index, "image_path": v.image_path,
           "semantic_path": v.semantic_path, "width": c.width, "height": c.height, "fx": c.fx, "fy": c.fy, "cx": c.cx,
           "cy": c.cy, "cam_to_world": [float(x) for x in np.asarray(c.cam_to_world).reshape(-1)],
           "image": None, "depth": None, "alpha": None, "latents": None, "render_seconds": None}
    row.update(files)
    return row


def write_index(rows: list[dict[str, Any]], path: Path) -> None:
    import pyarrow as pa
    import pyarrow.parquet as pq

    schema = pa.schema([
        ("view_id", pa.string()), ("kind", pa.string()), ("trajectory", pa.int32()), ("step", pa.int32()),
        ("frame_id", pa.string()), ("sequence", pa.string()), ("frame_index", pa.int64()), ("image_path", pa.string()),
        ("semantic_path", pa.string()), ("width", pa.int32()), ("height", pa.int32()), ("fx", pa.float64()),
        ("fy", pa.float64()), ("cx", pa.float64()), ("cy", pa.float64()), ("cam_to_world", pa.list_(pa.float64())),
        ("image", pa.string()), ("depth", pa.string()), ("alpha", pa.string()), ("latents", pa.string()),
        ("render_seconds", pa.float64()),
    ])
    pq.write_table(pa.Table.from_pylist(rows, schema=schema), path)


def render_view_set(
    gaussians: Any,
    views: Sequence[ViewSpec],
    out_dir: str | Path,
    *,
    sh_degree: int | None = None,
    background: tuple[float, float, float] = (0.0, 0.0, 0.0),
    backend: str = "auto",
    render_latents: bool = True,
    instance_transforms: Mapping[tuple[str | None, int], Mapping[int, np.ndarray]] | None = None,
    progress: Callable[[float, str], None] | None = None,
) -> list[dict[str, Any]]:
    """Render every view of ``views`` into ``out_dir`` (see module doc) and
    return the index rows. ``gaussians`` is a
    :class:`fpgs_flow.gaussians.store.GaussianTensors`, or a spatially
    indexed :class:`~fpgs_flow.gaussians.store.GaussianStore` from which each
    view reads only what it can see (its rows then record ``bytes_read`` and
    ``bytes_drawn``)."""
    import torch

    from fpgs_flow.gaussians.render import render
    from fpgs_flow.gaussians.store import GaussianStore
    from fpgs_flow.gaussians.visible import RENDER_FIELDS, read_view

    # without rendered latents a view need not read them (half the bytes of a surfel scene's rows)
    fields = RENDER_FIELDS if render_latents else tuple(f for f in RENDER_FIELDS if f != "latents")
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    store = gaussians if isinstance(gaussians, GaussianStore) else None
    rows = []
    for i, v in enumerate(views):
        io: dict[str, Any] = {}
        if store is not None:
            seen = read_view(store, v.camera, fields=fields)
            gaussians = seen.gaussians
            io = {"bytes_read": seen.bytes_read, "bytes_drawn": seen.bytes_drawn}
        latents = gaussians.latents if (render_latents and gaussians.latents is not None) else None
        dynamic = gaussians.instance_ids is not None and bool((gaussians.instance_ids >= 0).any())
        tf = None
        if dynamic and instance_transforms and v.frame_index is not None:
            tf = instance_transforms.get((v.sequence, int(v.frame_index)), {})
        t0 = time.perf_counter()
        with torch.no_grad():
            res = render(gaussians, v.camera, sh_degree=sh_degree, features=latents, background=background,
                         backend=backend, instance_transforms=tf)
        secs = time.perf_counter() - t0
        files = {"image": f"{v.view_id}.png", "depth": f"{v.view_id}.depth.npy", "alpha": f"{v.view_id}.alpha.npy"}
        write_rgb_png(out / files["image"], res.rgb.cpu().numpy())
        np.save(out / files["depth"], res.depth.cpu().numpy().astype(np.float32))
        np.save(out / files["alpha"], res.alpha.cpu().numpy().astype(np.float32))
        if res.features is not None:
            files["latents"] = f"{v.view_id}.latents.npy"
            np.save(out / files["latents"], res.features.cpu().numpy().astype(np.float16))
        rows.append(view_row(v, render_seconds=secs, **files, **io))
        if progress is not None:
            progress((i + 1) / len(views), f"rendered {v.view_id} ({i + 1}/{len(views)})")
    return rows


@dataclass
class ViewSet:
    """A rendered view set read back (images are loaded on demand)."""

    folder: Path
    rows: list[dict[str, Any]]
    info: dict[str, Any] = field(default_factory=dict)

    @classmethod
    def open(cls, artifact: str | Path) -> ViewSet:
        """From a render artifact (holding ``views/`` and ``views.parquet``) or the views folder itself."""
        import pyarrow.parquet as pq

        p = Path(artifact)
        folder, index = (p / "views", p / "views.parquet") if (p / "views.parquet").is_file() else (p, p.parent / "views.parquet")
        if not index.is_file():
            raise FileNotFoundError(f"{p}: no views.parquet (is it a render artifact?)")
        info_file = folder / "_info.json"
        info = json.loads(info_file.read_text()) if info_file.is_file() else {}
        return cls(folder, pq.read_table(index).to_pylist(), info)

    def dataset_root(self, fallback: str | Path | None = None, project: str | Path | None = None) -> Path | None:
        """The dataset root of the rendered frames: ``_info.json``'s
        ``dataset_root`` (relative to this views folder, or ``project:REL``
        to the ``project`` folder; absolute in older renders) when it exists
        here, else ``fallback`` (the pipeline's current dataset root), else
        None. A ``project:`` root read without its project is the fallback
        (the render's key holds the ingest's, which names the dataset by its
        place in the project)."""
        from fpgs_flow.recorded_paths import PROJECT, resolve_recorded

        recorded = self.info.get("dataset_root")
        if recorded and str(recorded).startswith(PROJECT) and project is None and fallback is not None:
            return Path(fallback)
        if recorded:
            found = resolve_recorded(recorded, self.folder, project)
            if found.is_dir():
                return found
        return Path(fallback) if fallback is not None else None

    @property
    def ids(self) -> list[str]:
        return [r["view_id"] for r in self.rows]

    def by_id(self) -> dict[str, dict[str, Any]]:
        return {r["view_id"]: r for r in self.rows}

    def of_kind(self, kind: str) -> list[dict[str, Any]]:
        return [r for r in self.rows if r["kind"] == kind]

    def _file(self, row: Mapping[str, Any], col: str) -> Path:
        name = row.get(col)
        if not name:
            raise FileNotFoundError(f"{self.folder}: view {row['view_id']} has no {col}")
        return self.folder / name

    def image(self, row: Mapping[str, Any]) -> np.ndarray:
        return read_rgb_float(self._file(row, "image"))

    def depth(self, row: Mapping[str, Any]) -> np.ndarray:
        return np.load(self._file(row, "depth"))

    def alpha(self, row: Mapping[str, Any]) -> np.ndarray:
        return np.load(self._file(row, "alpha"))

    def latents(self, row: Mapping[str, Any]) -> np.ndarray | None:
        return np.load(self._file(row, "latents")).astype(np.float32) if row.get("latents") else None

    @staticmethod
    def camera(row: Mapping[str, Any]):
        from fpgs_flow.gaussians.camera import Camera

        return Camera(row["width"], row["height"], row["fx"], row["fy"], row["cx"], row["cy"],
                      np.asarray(row["cam_to_world"], np.float64).reshape(4, 4))
