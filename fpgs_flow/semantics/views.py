"""Training views for lifting: each frame's camera (at feature-map resolution)
with its feature map encoded to latents by the scene autoencoder.

Encoded maps are computed once and kept in a float16 memory-mapped file, so
``distill`` can revisit views thousands of times without re-encoding and
without holding every map in RAM.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch

from fpgs_flow.errors import UserInputError

from .autoencoder import SemanticAutoencoder, encode_map
from .features import FeatureStore, camera_at


class EncodedViews:
    """``views[i] -> (Camera, (h, w, D) float32 latents)`` for the chosen frames."""

    def __init__(self, features: FeatureStore, rows: Sequence[dict[str, Any]], model: SemanticAutoencoder,
                 cache_file: str | Path | None = None,
                 progress: Callable[[float, str], None] | None = None,
                 instance_transforms: dict[tuple[str, int], dict[int, np.ndarray]] | None = None) -> None:
        self.features = features
        #: (sequence, frame_index) -> {instance id: 4x4 object-to-world} for 4D scenes.
        self.instance_transforms = instance_transforms
        self.rows = list(rows)
        self.size = (features.height, features.width)
        self.indices = [features.index_of(str(r["frame_id"])) for r in self.rows]
        self.cameras = [camera_at(r, self.size) for r in self.rows]
        shape = (len(self.rows), *self.size, model.latent_dim)
        if cache_file is None:
            self.maps = np.zeros(shape, dtype=np.float16)
        else:
            self.maps = np.lib.format.open_memmap(str(cache_file), mode="w+", dtype=np.float16, shape=shape)
        model = model.eval()
        coded = features.class_ids_coded
        if coded:  # every pixel of a class has the same features: encode the 256 classes once
            from .labels import class_embedding_table

            with torch.no_grad():
                per_class = encode_map(model, class_embedding_table()[None].copy()).reshape(-1, model.latent_dim)
        with torch.no_grad():
            for k, i in enumerate(self.indices):
                if coded:
                    self.maps[k] = per_class[features.read_ids(i).astype(np.int64)].astype(np.float16)
                else:
                    self.maps[k] = encode_map(model, features.read(i)).astype(np.float16)
                if progress is not None:
                    progress((k + 1) / len(self.indices), f"encoding view {k + 1}/{len(self.indices)}")

    def __len__(self) -> int:
        return len(self.rows)

    def __getitem__(self, k: int) -> tuple[Any, np.ndarray]:
        return self.cameras[k], np.asarray(self.maps[k], dtype=np.float32)

    def render_kwargs(self, k: int) -> dict:
        if not self.instance_transforms:
            return {}
        r = self.rows[k]
        tr = self.instance_transforms.get((str(r.get("sequence") or ""), int(r["frame_index"])))
        # render() hides instances missing from a non-empty mapping; an empty one
        # would leave them unmoved, so a frame without boxes gets a stand-in id.
        return {"instance_transforms": tr if tr else {-2: np.eye(4)}}


def read_instance_transforms(manifest_dir: str | Path) -> dict[tuple[str, int], dict[int, np.ndarray]] | None:
    """objects.parquet -> {(sequence, frame_index): {instance_id: 4x4}}; None when the manifest has none."""
    import pyarrow.parquet as pq

    d = Path(manifest_dir)
    if (d / "manifest" / "objects.parquet").is_file():
        d = d / "manifest"
    p = d / "objects.parquet"
    if not p.is_file():
        return None
    out: dict[tuple[str, int], dict[int, np.ndarray]] = {}
    for i, row in enumerate(pq.read_table(p).to_pylist()):
        m = np.asarray(row.get("obj_to_world") or [], dtype=np.float64)
        if m.size != 16:
            raise UserInputError(f"{p}: row {i} obj_to_world has {m.size} values, expected 16")
        key = (str(row.get("sequence") or ""), int(row["frame_index"]))
        out.setdefault(key, {})[int(row["instance_id"])] = m.reshape(4, 4)
    return out
