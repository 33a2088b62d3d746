"""The style dictionary: semantic keys -> local style codes of reference images.

For each reference image (paper sec. 4.2): semantic tokens (DINO or the
``labels`` encoder) are clustered with K-means (K = 10, cosine); each cluster
gives one row: key = mean token of the cluster (raw, not normalised, because
attention uses raw dot products), mu / sigma = mean and unbiased std of the
relu2_1 features of the cluster's pixels, blended ``local_weight`` * local +
(1 - local_weight) * whole-image (0.7 / 0.3 in the official code). The rows
of all references are concatenated (T rows).

Saved as ``dictionary.npz`` (keys T x D, mu T x 128, sigma T x 128,
source_index, cluster_id, pixel_fraction) with ``dictionary.json`` (sources,
encoders, per-row summary) so that a user can inspect it.
"""

from __future__ import annotations

import json
import time
import zipfile
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch
import torch.nn.functional as F
from torch import Tensor

from fpgs_flow.errors import UserInputError

from .kmeans import kmeans

#: image (H,W,3) uint8 RGB + optional label map -> (h, w, D) semantic tokens
SemanticFeatures = Callable[[np.ndarray, "np.ndarray | None"], np.ndarray]
#: (1,3,H,W) RGB in [0,1] -> (1,128,h,w) relu2_1 features
StyleEncoder = Callable[[Tensor], Tensor]


@dataclass
class StyleDictionary:
    keys: Tensor  # (T, D) semantic keys
    mu: Tensor  # (T, C) local style means
    sigma: Tensor  # (T, C) local style stds
    source_index: np.ndarray  # (T,) which reference image
    cluster_id: np.ndarray  # (T,) cluster within that image
    pixel_fraction: np.ndarray  # (T,) share of the image's tokens in the cluster
    sources: list[str]
    meta: dict[str, Any] = field(default_factory=dict)

    @property
    def size(self) -> int:
        return int(self.keys.shape[0])

    def save(self, folder: str | Path) -> None:
        folder = Path(folder)
        folder.mkdir(parents=True, exist_ok=True)
        np.savez(
            folder / "dictionary.npz",
            keys=self.keys.numpy(), mu=self.mu.numpy(), sigma=self.sigma.numpy(),
            source_index=self.source_index, cluster_id=self.cluster_id, pixel_fraction=self.pixel_fraction,
        )
        rows = [
            {"row": i, "source": self.sources[int(s)], "cluster": int(c), "pixel_fraction": round(float(p), 5)}
            for i, (s, c, p) in enumerate(zip(self.source_index, self.cluster_id, self.pixel_fraction))
        ]
        (folder / "dictionary.json").write_text(
            json.dumps({"schema_version": 1, "sources": self.sources, "size": self.size, "key_dim": int(self.keys.shape[1]),
                        "style_dim": int(self.mu.shape[1]), "meta": self.meta, "rows": rows}, indent=1)
        )

    @classmethod
    def load(cls, folder: str | Path) -> StyleDictionary:
        """Load from the folder :meth:`save` wrote, or from an artifact folder
        that holds it as ``dictionary/`` (the ``style_dictionary`` stage's)."""
        folder = Path(folder)
        if not (folder / "dictionary.npz").is_file() and (folder / "dictionary" / "dictionary.npz").is_file():
            folder = folder / "dictionary"
        npz, js = folder / "dictionary.npz", folder / "dictionary.json"
        for p in (npz, js):
            if not p.is_file():
                raise FileNotFoundError(f"style dictionary file missing: {p}")
        try:
            info = json.loads(js.read_text())
            with np.load(npz) as z:
                return cls(
                    keys=torch.from_numpy(z["keys"]), mu=torch.from_numpy(z["mu"]), sigma=torch.from_numpy(z["sigma"]),
                    source_index=z["source_index"], cluster_id=z["cluster_id"], pixel_fraction=z["pixel_fraction"],
                    sources=list(info["sources"]), meta=dict(info.get("meta", {})),
                )
        except (KeyError, ValueError, zipfile.BadZipFile) as e:  # a missing array or key, bad JSON, not an .npz
            raise UserInputError(f"{folder}: not a readable style dictionary ({type(e).__name__}: {e}); "
                                 "rebuild it with the style_dictionary stage") from e

    @staticmethod
    def concat(parts: Sequence[StyleDictionary]) -> StyleDictionary:
        offsets = np.cumsum([0] + [len(p.sources) for p in parts])
        return StyleDictionary(
            keys=torch.cat([p.keys for p in parts]), mu=torch.cat([p.mu for p in parts]),
            sigma=torch.cat([p.sigma for p in parts]),
            source_index=np.concatenate([p.source_index + o for p, o in zip(parts, offsets)]),
            cluster_id=np.concatenate([p.cluster_id for p in parts]),
            pixel_fraction=np.concatenate([p.pixel_fraction for p in parts]),
            sources=[s for p in parts for s in p.sources], meta=dict(parts[0].meta) if parts else {},
        )


def resize_label_map(labels: np.ndarray, size: tuple[int, int]) -> np.ndarray:
    """Nearest-neighbour resize of an (h, w) cluster map to (H, W), sampling pixel centres."""
    h, w = labels.shape
    H, W = size
    rows = np.minimum(((np.arange(H) + 0.5) * h / H).astype(np.int64), h - 1)
    cols = np.minimum(((np.arange(W) + 0.5) * w / W).astype(np.int64), w - 1)
    return labels[rows[:, None], cols[None, :]]


def cluster_style_codes(
    vgg: Tensor, labels: np.ndarray, num_clusters: int, local_weight: float = 0.7
) -> tuple[Tensor, Tensor]:
    """Per-cluster (mu, sigma) of a (C, h, w) feature map given an (h', w')
    cluster map (resized to the feature grid), blended with the whole-image
    statistics. A cluster with fewer than two feature pixels uses the
    whole-image code."""
    c = vgg.shape[0]
    lab = torch.from_numpy(resize_label_map(labels, tuple(vgg.shape[1:]))).reshape(-1)
    feats = vgg.reshape(c, -1).T.double()  # (P, C)
    g_mu, g_sd = feats.mean(0), feats.std(0, unbiased=True)
    mus, sds = [], []
    for j in range(num_clusters):
        sel = feats[lab == j]
        if sel.shape[0] >= 2:
            m, s = sel.mean(0), sel.std(0, unbiased=True)
        else:
            m, s = g_mu, g_sd
        mus.append(local_weight * m + (1 - local_weight) * g_mu)
        sds.append(local_weight * s + (1 - local_weight) * g_sd)
    return torch.stack(mus).float(), torch.stack(sds).float()


def build_image_dictionary(
    image: np.ndarray,
    semantic_features: SemanticFeatures,
    style_encoder: StyleEncoder,
    *,
    label_map: np.ndarray | None = None,
    clusters: int = 10,
    local_weight: float = 0.7,
    seed: int = 0,
    source: str = "image",
) -> tuple[StyleDictionary, np.ndarray, dict[str, float]]:
    """Dictionary rows of one reference; also returns its token cluster map
    (h, w) and timings (seconds: tokens, clustering, style codes)."""
    if image.ndim != 3 or image.shape[2] != 3 or image.dtype != np.uint8:
        raise UserInputError(f"{source}: expected an (H,W,3) uint8 RGB image, got {image.dtype} {image.shape}")
    t0 = time.perf_counter()
    tokens = np.asarray(semantic_features(image, label_map), dtype=np.float32)
    if tokens.ndim != 3:
        raise ValueError(f"{source}: semantic encoder returned shape {tokens.shape}, expected (h, w, D)")
    h, w, d = tokens.shape
    t1 = time.perf_counter()
    flat = torch.from_numpy(tokens.reshape(-1, d))
    labels = kmeans(flat, clusters, metric="cosine", seed=seed)
    k = int(labels.max()) + 1
    one_hot = F.one_hot(labels, k).float()  # (P, k)
    counts = one_hot.sum(0)
    keys = (one_hot.T @ flat) / counts[:, None]
    t2 = time.perf_counter()
    x = torch.from_numpy(image).permute(2, 0, 1)[None].float() / 255.0
    with torch.no_grad():
        vgg = style_encoder(x)[0]
    label_map_tokens = labels.reshape(h, w).numpy()
    mu, sigma = cluster_style_codes(vgg, label_map_tokens, k, local_weight)
    t3 = time.perf_counter()
    d_out = StyleDictionary(
        keys=keys, mu=mu, sigma=sigma, source_index=np.zeros(k, np.int64), cluster_id=np.arange(k, dtype=np.int64),
        pixel_fraction=(counts / counts.sum()).numpy().astype(np.float64), sources=[source],
    )
    return d_out, label_map_tokens, {"tokens_s": t1 - t0, "cluster_s": t2 - t1, "style_codes_s": t3 - t2}


def build_style_dictionary(
    images: Sequence[np.ndarray],
    semantic_features: SemanticFeatures,
    style_encoder: StyleEncoder,
    *,
    label_maps: Sequence[np.ndarray | None] | None = None,
    sources: Sequence[str] | None = None,
    clusters: int = 10,
    local_weight: float = 0.7,
    seed: int = 0,
    progress: Callable[[float, str], None] | None = None,
) -> tuple[StyleDictionary, list[np.ndarray], list[dict[str, float]]]:
    """Concatenated dictionary of several references (see module doc)."""
    if not images:
        raise UserInputError("a style dictionary needs at least one reference image")
    sources = list(sources) if sources is not None else [f"image{i}" for i in range(len(images))]
    label_maps = list(label_maps) if label_maps is not None else [None] * len(images)
    parts, maps, timings = [], [], []
    for i, img in enumerate(images):
        part, cmap, t = build_image_dictionary(
            img, semantic_features, style_encoder, label_map=label_maps[i], clusters=clusters,
            local_weight=local_weight, seed=seed, source=sources[i],
        )
        parts.append(part)
        maps.append(cmap)
        timings.append(t)
        if progress is not None:
            progress((i + 1) / len(images), f"reference {i + 1}/{len(images)}: {part.size} clusters")
    return StyleDictionary.concat(parts), maps, timings


def global_style_code(images: Sequence[np.ndarray], style_encoder: StyleEncoder) -> tuple[Tensor, Tensor]:
    """Whole-image (mu, sigma) pooled over all references (for ``semantic: off``)."""
    from .adain import RunningMoments

    acc = None
    for img in images:
        x = torch.from_numpy(img).permute(2, 0, 1)[None].float() / 255.0
        with torch.no_grad():
            f = style_encoder(x)[0]
        rows = f.reshape(f.shape[0], -1).T
        acc = RunningMoments.of(rows) if acc is None else acc.add(rows)
    assert acc is not None
    return torch.from_numpy(acc.mean).float(), torch.from_numpy(acc.std()).float()


def global_dictionary(images: Sequence[np.ndarray], style_encoder: StyleEncoder, sources: Sequence[str] | None = None) -> StyleDictionary:
    """A one-row dictionary holding the whole-image style code of all
    references pooled: the single-reference global AdaIN ablation (``semantic: off``)."""
    mu, sigma = global_style_code(images, style_encoder)
    srcs = list(sources) if sources is not None else [f"image{i}" for i in range(len(images))]
    return StyleDictionary(
        keys=torch.zeros(1, 1), mu=mu[None], sigma=sigma[None], source_index=np.zeros(1, np.int64),
        cluster_id=np.full(1, -1, np.int64), pixel_fraction=np.ones(1), sources=srcs, meta={"global": True},
    )


def dictionary_global_code(dictionary: StyleDictionary) -> tuple[Tensor, Tensor]:
    """The style code (mu, sigma) used without semantics: the dictionary's
    single row, or the pixel-weighted mean of its rows when it has several."""
    if dictionary.size == 1:
        return dictionary.mu[0].float(), dictionary.sigma[0].float()
    w = torch.from_numpy(np.asarray(dictionary.pixel_fraction, dtype=np.float64)).float()
    w = w / w.sum()
    return w @ dictionary.mu.float(), w @ dictionary.sigma.float()
