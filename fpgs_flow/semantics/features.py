"""Per-frame semantic feature maps, extracted once and stored in zarr.

Layout of a feature store (a zarr v3 group, normally ``features.zarr``):

- ``features``: (F, h, w, C) float16, one chunk per frame, so a frame is one
  read and writers never share a chunk; or, for the ``labels`` encoder
  without guided filtering (``coding`` = "class_ids"), ``class_ids``:
  (F, h, w) uint8, the label ids whose fixed embeddings the features are
  (:func:`~fpgs_flow.semantics.labels.class_embedding_table`): the same maps
  on :meth:`FeatureStore.read`, at 1/768 of the bytes, and consumers can work
  per class instead of per pixel (:meth:`FeatureStore.read_ids`);
- attrs: ``format`` = "fpgs_flow.features", ``format_version``, ``encoder``
  (the encoder's info: name, weights hash...), ``frame_ids``, ``splits``,
  ``sequences``, ``image_sizes`` ([W, H] of each source image), ``height``,
  ``width``, ``dim``, ``guided`` (filter parameters or null), ``coding``
  ("dense" or "class_ids"; absent in stores written before it: dense).

All frames are stored at one common size (h, w): the first frame scaled so
its longer side is ``max_side`` (448 as FPGS's DINO input). Frames of other
sizes are resized to it; consumers scale camera intrinsics per axis
(:func:`camera_at`).
"""

from __future__ import annotations

import json
from collections.abc import Callable, Sequence
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

import numpy as np

from fpgs_flow.errors import UnknownNameError, UserInputError

from .encoders import SemanticEncoder
from .guided import guided_upsample, resize_features
from .labels import read_label_map

FORMAT = "fpgs_flow.features"
FORMAT_VERSION = 1
#: how a store holds its maps (see the module docstring)
CODINGS = ("dense", "class_ids")


# ---------------------------------------------------------------- manifest io
@dataclass
class FrameRecord:
    """The columns of one frames.parquet row that the semantics area uses."""

    row: dict[str, Any]
    image_path: Path
    semantic_path: Path | None

    @property
    def frame_id(self) -> str:
        return str(self.row["frame_id"])


def read_manifest_frames(manifest_dir: str | Path, *, splits: Sequence[str] | None = None,
                         sequence: str | None = None, dataset_root: str | Path | None = None) -> list[FrameRecord]:
    """Frames of a manifest folder (frames.parquet + dataset.json), paths made
    absolute against its dataset root (``dataset_root``: the pipeline's, the
    fallback when the recorded one is not there; see ``manifest_root``)."""
    import pyarrow.parquet as pq

    from fpgs_flow.data.manifest import manifest_root

    d = Path(manifest_dir)
    if (d / "manifest" / "frames.parquet").is_file() and not (d / "frames.parquet").is_file():
        d = d / "manifest"
    fp, dj = d / "frames.parquet", d / "dataset.json"
    if not fp.is_file():
        raise FileNotFoundError(f"{fp}: manifest has no frames.parquet")
    if not dj.is_file():
        raise FileNotFoundError(f"{dj}: manifest has no dataset.json")
    try:
        root = manifest_root(d, json.loads(dj.read_text())["root"], dataset_root)
    except (KeyError, TypeError, json.JSONDecodeError) as e:
        raise UserInputError(f"{dj}: cannot read field 'root' ({e})") from None
    table = pq.read_table(fp).to_pylist()
    out = []
    for i, row in enumerate(table):
        for k in ("frame_id", "image_path", "width", "height", "fx", "fy", "cx", "cy", "cam_to_world"):
            if row.get(k) is None:
                raise UserInputError(f"{fp}: row {i} has no value for column {k!r}")
        if splits is not None and row.get("split") not in splits:
            continue
        if sequence is not None and row.get("sequence") != sequence:
            continue
        sem = row.get("semantic_path")
        out.append(FrameRecord(row=row, image_path=root / row["image_path"], semantic_path=(root / sem) if sem else None))
    return out


def read_image(path: Path) -> np.ndarray:
    import cv2

    img = cv2.imread(str(path), cv2.IMREAD_COLOR)
    if img is None:
        raise FileNotFoundError(f"{path}: image missing or unreadable")
    return cv2.cvtColor(img, cv2.COLOR_BGR2RGB)


def storage_size(width: int, height: int, max_side: int) -> tuple[int, int]:
    """(h, w) with the longer side ``max_side`` (never upscaled)."""
    s = min(1.0, max_side / max(width, height))
    return max(1, int(round(height * s))), max(1, int(round(width * s)))


def camera_at(row: dict[str, Any], size: tuple[int, int]):
    """The frame's Camera with intrinsics scaled to a (h, w) feature map."""
    from fpgs_flow.gaussians.camera import Camera

    cam = Camera.from_row(row)
    h, w = size
    sx, sy = w / cam.width, h / cam.height
    return replace(cam, width=w, height=h, fx=cam.fx * sx, fy=cam.fy * sy, cx=cam.cx * sx, cy=cam.cy * sy,
                   cam_to_world=cam.cam_to_world.copy())


# -------------------------------------------------------------- feature store
class FeatureStore:
    """Reader/writer of a per-frame feature store (see module docstring)."""

    def __init__(self, group: Any, path: Path) -> None:
        self.group = group
        self.path = path
        a = dict(group.attrs)
        if a.get("format") != FORMAT:
            raise UserInputError(f"{path}: not a feature store (attrs.format={a.get('format')!r})")
        self.coding = str(a.get("coding", "dense"))
        if self.coding not in CODINGS:
            raise UserInputError(f"{path}: unknown feature coding {self.coding!r} (expected one of {', '.join(CODINGS)})")
        self.array = group["class_ids" if self.coding == "class_ids" else "features"]
        self.attrs = a
        self.frame_ids: list[str] = list(a["frame_ids"])
        self.splits: list[str] = list(a["splits"])
        self.height, self.width, self.dim = int(a["height"]), int(a["width"]), int(a["dim"])
        self._index = {f: i for i, f in enumerate(self.frame_ids)}

    @classmethod
    def create(cls, path: str | Path, frames: Sequence[FrameRecord], size: tuple[int, int], dim: int,
               encoder_info: dict, guided: dict | None, coding: str = "dense") -> FeatureStore:
        import zarr

        from .labels import DIM

        if coding not in CODINGS:
            raise ValueError(f"feature coding {coding!r}: expected one of {', '.join(CODINGS)}")
        if coding == "class_ids" and (dim != DIM or guided is not None):
            raise ValueError("class_ids coding holds the labels encoder's unfiltered maps only")
        p = Path(path)
        g = zarr.open_group(str(p), mode="w")
        h, w = size
        if coding == "class_ids":
            g.create_array("class_ids", shape=(len(frames), h, w), chunks=(1, h, w), dtype="uint8", fill_value=0)
        else:
            g.create_array("features", shape=(len(frames), h, w, dim), chunks=(1, h, w, dim), dtype="float16", fill_value=0)
        g.attrs.update({
            "coding": coding,
            "format": FORMAT, "format_version": FORMAT_VERSION, "encoder": encoder_info,
            "frame_ids": [f.frame_id for f in frames], "splits": [str(f.row.get("split") or "train") for f in frames],
            "sequences": [str(f.row.get("sequence") or "") for f in frames],
            "image_sizes": [[int(f.row["width"]), int(f.row["height"])] for f in frames],
            "height": h, "width": w, "dim": dim, "guided": guided,
        })
        return cls(g, p)

    @classmethod
    def open(cls, path: str | Path, mode: str = "r") -> FeatureStore:
        import zarr

        p = Path(path)
        if p.is_dir() and not (p / "zarr.json").is_file() and (p / "features.zarr").is_dir():
            p = p / "features.zarr"
        if not (p / "zarr.json").is_file():
            raise FileNotFoundError(f"{p}: no feature store here (expected a zarr group written by the features stage)")
        return cls(zarr.open_group(str(p), mode=mode), p)

    @property
    def encoder(self) -> dict:
        return dict(self.attrs.get("encoder") or {})

    def __len__(self) -> int:
        return len(self.frame_ids)

    def index_of(self, frame_id: str) -> int:
        try:
            return self._index[frame_id]
        except KeyError:
            raise UnknownNameError(f"{self.path}: frame {frame_id!r} has no features") from None

    def read(self, i: int) -> np.ndarray:
        """(h, w, C) float32 feature map of frame i."""
        if self.coding == "class_ids":
            from .labels import class_embedding_table

            return class_embedding_table()[self.read_ids(i)]
        return np.asarray(self.array[i], dtype=np.float32)

    @property
    def class_ids_coded(self) -> bool:
        """Whether the maps are held as class ids (:meth:`read_ids`)."""
        return self.coding == "class_ids"

    def read_ids(self, i: int) -> np.ndarray:
        """(h, w) uint8 class ids of frame i (a ``class_ids`` store): its
        features are ``class_embedding_table()[ids]``."""
        if self.coding != "class_ids":
            raise ValueError(f"{self.path}: a {self.coding} feature store holds no class ids")
        return np.asarray(self.array[i])

    def write(self, i: int, fmap: np.ndarray) -> None:
        if fmap.shape != (self.height, self.width, self.dim):
            raise ValueError(f"feature map {fmap.shape} != store frame shape {(self.height, self.width, self.dim)}")
        if self.coding == "class_ids":
            raise ValueError(f"{self.path}: a class_ids store is written with write_ids")
        self.array[i] = fmap.astype(np.float16)

    def write_ids(self, i: int, ids: np.ndarray) -> None:
        if ids.shape != (self.height, self.width):
            raise ValueError(f"class id map {ids.shape} != store frame shape {(self.height, self.width)}")
        self.array[i] = np.asarray(ids, dtype=np.uint8)


def _frame_label_map(encoder: SemanticEncoder, frame: FrameRecord) -> np.ndarray:
    """The label map a dense (label) encoder reads for ``frame``."""
    if frame.semantic_path is None:
        raise UserInputError(f"frame {frame.frame_id}: the {encoder.name} encoder needs semantic_path in frames.parquet")
    return read_label_map(frame.semantic_path)


def extract_frame(encoder: SemanticEncoder, frame: FrameRecord, size: tuple[int, int], *,
                  guided: bool, radius: int = 30, eps: float = 1e-3) -> np.ndarray:
    """One frame's (h, w, C) float32 feature map at storage ``size``."""
    import cv2

    if encoder.dense:
        fmap = encoder.encode(None, _frame_label_map(encoder, frame), out_size=size)
        if guided:
            img = cv2.resize(read_image(frame.image_path), (size[1], size[0]), interpolation=cv2.INTER_AREA)
            fmap = guided_upsample(fmap, img, radius, eps)
        return fmap
    img = read_image(frame.image_path)
    tokens = encoder.encode(img, None)
    if not guided:
        return resize_features(tokens, size)
    guide = cv2.resize(img, (size[1], size[0]), interpolation=cv2.INTER_AREA)
    return guided_upsample(tokens, guide, radius, eps)


def extract_features(encoder: SemanticEncoder, frames: Sequence[FrameRecord], out_path: str | Path, *,
                     max_side: int = 448, guided: bool | None = None, radius: int = 30, eps: float = 1e-3,
                     progress: Callable[[float, str], None] | None = None) -> FeatureStore:
    """Encode every frame and write the maps to a new feature store at ``out_path``.

    ``guided=None`` filters token-grid encoders (DINO) and leaves dense ones
    (``labels``, exact already) unfiltered."""
    if not frames:
        raise UserInputError("no frames to extract features from (check the split/sequence selection)")
    from .labels import LabelsEncoder, resize_labels

    first = frames[0].row
    size = storage_size(int(first["width"]), int(first["height"]), max_side)
    use_guided = (not encoder.dense) if guided is None else bool(guided)
    # the labels encoder's exact maps are their class ids (see the module docstring)
    ids_only = isinstance(encoder, LabelsEncoder) and not use_guided
    store = FeatureStore.create(out_path, frames, size, encoder.dim, encoder.info(),
                                {"radius": radius, "eps": eps} if use_guided else None,
                                coding="class_ids" if ids_only else "dense")
    for i, fr in enumerate(frames):
        if ids_only:
            lm = _frame_label_map(encoder, fr)
            try:
                ids = encoder.class_ids(lm)
            except UserInputError as e:
                raise UserInputError(f"{fr.semantic_path}: {e}") from None
            store.write_ids(i, resize_labels(ids, size))
        else:
            store.write(i, extract_frame(encoder, fr, size, guided=use_guided, radius=radius, eps=eps))
        if progress is not None:
            progress((i + 1) / len(frames), f"features {i + 1}/{len(frames)}")
    return store
