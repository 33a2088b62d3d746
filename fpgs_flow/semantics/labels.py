"""The ``labels`` semantic encoder: a fixed 384-d embedding per class id.

For datasets with semantic label maps (KITTI-360, the synthetic city) and for
reference images that come with a label map. Each 8-bit class id c gets row c
of a 256x256 Sylvester-Hadamard matrix placed in the first 256 of 384
channels: the embeddings are exactly orthogonal, need no random numbers or
LAPACK (identical on every machine) and give exact ground truth for lifting
and matching tests.

They have length :data:`FEATURE_NORM`, not 1. The official style attention is
softmax(F K^T / 100) on raw dot products, a temperature set for DINO tokens,
whose lengths are tens. Unit-length embeddings would give logits of at most
0.01 there, a uniform attention and no semantic matching at all; at length 32
a matching key scores 10.24 logits above any other class, so the official
temperature selects the class as it does for DINO.
"""

from __future__ import annotations

from functools import lru_cache

import numpy as np

from fpgs_flow.errors import UserInputError

NUM_IDS = 256
DIM = 384
#: Length of every class embedding (see the module docstring).
FEATURE_NORM = 32.0


@lru_cache(maxsize=1)
def class_embedding_table() -> np.ndarray:
    """(256, 384) float32, row c = embedding of class id c (orthogonal rows of length FEATURE_NORM)."""
    h = np.ones((1, 1), dtype=np.float32)
    while h.shape[0] < NUM_IDS:
        h = np.block([[h, h], [h, -h]])
    table = np.zeros((NUM_IDS, DIM), dtype=np.float32)
    table[:, :NUM_IDS] = h * (FEATURE_NORM / np.sqrt(NUM_IDS))
    table.setflags(write=False)
    return table


def class_keys(class_ids: np.ndarray | list[int]) -> np.ndarray:
    """(K, 384) embeddings of the given class ids."""
    ids = np.asarray(class_ids, dtype=np.int64)
    if ids.size and (ids.min() < 0 or ids.max() >= NUM_IDS):
        raise UserInputError(f"class ids must be in [0, {NUM_IDS - 1}], got {ids.min()}..{ids.max()}")
    return class_embedding_table()[ids]


def read_label_map(path) -> np.ndarray:  # type: ignore[no-untyped-def]
    """(H, W) class ids of a label PNG (8- or 16-bit; the first channel of a 3-channel one)."""
    import cv2

    lm = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if lm is None:
        raise FileNotFoundError(f"cannot read label map {path}")
    return lm[..., 0] if lm.ndim == 3 else lm


def resize_labels(label_map: np.ndarray, size: tuple[int, int]) -> np.ndarray:
    """Nearest-neighbour resize of an (H,W) id map to ``size`` (h, w), sampling pixel centres."""
    H, W = label_map.shape[:2]
    h, w = size
    if (h, w) == (H, W):
        return label_map
    rows = np.minimum(((np.arange(h) + 0.5) * H / h).astype(np.int64), H - 1)
    cols = np.minimum(((np.arange(w) + 0.5) * W / w).astype(np.int64), W - 1)
    return label_map[rows[:, None], cols[None, :]]


class LabelsEncoder:
    """Image + label map -> (h, w, 384) class embeddings (exact, offline)."""

    name = "labels"
    dim = DIM
    dense = True  # already at (output) image resolution; no guided upsampling

    def info(self) -> dict:
        return {"encoder": self.name, "embedding": "hadamard256", "norm": FEATURE_NORM, "dim": DIM}

    def class_ids(self, label_map: np.ndarray | None) -> np.ndarray:
        """(H, W) uint8 class ids of a label map (checked), whose rows of the table are the features."""
        if label_map is None:
            raise UserInputError("the labels encoder needs a semantic label map for every frame (frames.parquet semantic_path is empty)")
        lm = np.asarray(label_map)
        if lm.ndim == 3:  # some writers store ids in a 3-channel PNG
            lm = lm[..., 0]
        if lm.ndim != 2:
            raise UserInputError(f"label map must be (H,W) class ids, got shape {lm.shape}")
        if lm.size and (int(lm.min()) < 0 or int(lm.max()) >= NUM_IDS):
            raise UserInputError(f"label map ids must be in [0, {NUM_IDS - 1}], got {int(lm.min())}..{int(lm.max())}")
        return lm.astype(np.uint8)

    def encode(self, image: np.ndarray | None, label_map: np.ndarray | None, out_size: tuple[int, int] | None = None) -> np.ndarray:
        lm = self.class_ids(label_map)
        if out_size is not None:
            lm = resize_labels(lm, out_size)
        return class_embedding_table()[lm.astype(np.int64)]
