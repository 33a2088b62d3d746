"""Style fidelity: colour distributions in CIE Lab (OpenCV conversion).
Sliced 1-Wasserstein distance between pixel sets, and the distance of their
per-channel mean/std, over all pixels and per semantic region, of pixels
pooled over many images (:class:`LabPool`: exact moments, a sample for the
Wasserstein distances), so that parts of an image set can be pooled apart
and merged."""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from .metrics import _check_mask, rgb_to_lab


def _subsample(x: np.ndarray, max_samples: int, rng: np.random.Generator) -> np.ndarray:
    return x if len(x) <= max_samples else x[rng.choice(len(x), max_samples, replace=False)]


def sliced_wasserstein(
    x: np.ndarray, y: np.ndarray, *, projections: int = 64, quantiles: int = 1024, seed: int = 0, max_samples: int = 200_000
) -> float:
    """Sliced 1-Wasserstein distance between two point sets (P, C) (e.g. Lab
    pixels): the mean over ``projections`` random unit directions of the 1D
    W1 distance, computed from ``quantiles`` evenly spaced quantiles (exact
    for equal-size sets with that many points). Deterministic in ``seed``."""
    x, y = np.asarray(x, np.float64), np.asarray(y, np.float64)
    if x.ndim != 2 or y.ndim != 2 or x.shape[1] != y.shape[1]:
        raise ValueError(f"point sets must be (P, C) with the same C, got {x.shape} and {y.shape}")
    if len(x) == 0 or len(y) == 0:
        return float("nan")
    rng = np.random.default_rng(seed)
    x, y = _subsample(x, max_samples, rng), _subsample(y, max_samples, rng)
    dirs = rng.normal(size=(projections, x.shape[1]))
    dirs /= np.linalg.norm(dirs, axis=1, keepdims=True)
    qx, qy = _quantiles(x @ dirs.T, quantiles), _quantiles(y @ dirs.T, quantiles)
    return float(np.abs(qx - qy).mean())


def _quantiles(v: np.ndarray, quantiles: int) -> np.ndarray:
    """Inverse empirical CDF of each column at levels (k + 0.5) / quantiles
    (numpy's ``inverted_cdf`` quantiles, computed by one sort)."""
    n = v.shape[0]
    q = (np.arange(quantiles) + 0.5) / quantiles
    idx = np.clip(np.ceil(q * n).astype(np.int64) - 1, 0, n - 1)
    return np.sort(v, axis=0)[idx]


#: label id of the pixels of an image without a label map
NO_LABEL = -1


class LabPool:
    """The CIE Lab pixels of several images, pooled: exact moments (count,
    sums, sums of squares) per label id, and a sample of the pixels with
    their labels (all of them unless :meth:`add` is given a cap). Pools of
    parts of an image set merge (:meth:`merged`) into the pool of the whole,
    so a colour distance over many views never holds all their pixels."""

    def __init__(self) -> None:
        self.moments: dict[int, np.ndarray] = {}  # id -> [count, sum L a b, sum of squares L a b]
        self.labelled = True  # every image added came with its label map
        self.empty = True
        self._lab: list[np.ndarray] = []
        self._ids: list[np.ndarray] = []

    def add(self, image: np.ndarray, mask: np.ndarray | None = None, labels: np.ndarray | None = None,
            cap: int | None = None, seed: int | Sequence[int] = 0) -> None:
        """Pool the (masked) pixels of ``image``; ``labels`` (H, W) ids or
        None; at most ``cap`` of them sampled (uniformly, reproducibly in
        ``seed``), the moments always of all."""
        lab = rgb_to_lab(image).reshape(-1, 3)
        m = _check_mask(mask, np.asarray(image).shape)
        if labels is not None and np.asarray(labels).shape[:2] != np.asarray(image).shape[:2]:
            raise ValueError("label maps must have the same size as their images")
        ids = np.full(len(lab), NO_LABEL, np.int32) if labels is None else np.asarray(labels).reshape(-1).astype(np.int32)
        if m is not None:
            keep = m.reshape(-1)
            lab, ids = lab[keep], ids[keep]
        self.labelled &= labels is not None
        self.empty = False
        lab64 = lab.astype(np.float64)
        for c in np.unique(ids):
            x = lab64[ids == c]
            row = np.concatenate([[len(x)], x.sum(0), (x * x).sum(0)])
            self.moments[int(c)] = self.moments[int(c)] + row if int(c) in self.moments else row
        if cap is not None and len(lab) > cap:
            pick = np.sort(np.random.default_rng(seed).choice(len(lab), cap, replace=False))
            lab, ids = lab[pick], ids[pick]
        self._lab.append(lab.astype(np.float32))
        self._ids.append(ids)

    @property
    def count(self) -> int:
        return int(sum(m[0] for m in self.moments.values()))

    def _stacked(self) -> tuple[np.ndarray, np.ndarray]:
        """The sampled pixels (P, 3) float32 and their label ids (P,), in the order added."""
        if not self._lab:
            return np.zeros((0, 3), np.float32), np.zeros(0, np.int32)
        return np.concatenate(self._lab), np.concatenate(self._ids)

    def sample(self, label: int | None = None) -> np.ndarray:
        """The sampled pixels (P, 3) float64, of one label id or of all, in
        a canonical (sorted) order: pools merged in any order give the same
        sample, and so the same subsample in :func:`sliced_wasserstein`."""
        lab, ids = self._stacked()
        if label is not None:
            lab = lab[ids == label]
        return lab[np.lexsort(lab.T[::-1])].astype(np.float64)

    def statistics(self, label: int | None = None) -> tuple[int, np.ndarray, np.ndarray]:
        """(count, per-channel mean, per-channel std) of all pooled pixels, or of one label id's."""
        rows = [self.moments[label]] if label is not None else list(self.moments.values())
        tot = np.sum(rows, axis=0) if rows else np.zeros(7)
        n = int(tot[0])
        if n == 0:
            return 0, np.full(3, np.nan), np.full(3, np.nan)
        mean = tot[1:4] / n
        return n, mean, np.sqrt(np.maximum(tot[4:7] / n - mean * mean, 0.0))

    def to_arrays(self) -> dict[str, np.ndarray]:
        """The pool as plain arrays (for ``np.savez``); :meth:`from_arrays` reads them back."""
        ids = sorted(self.moments)
        lab, sample_ids = self._stacked()
        return {"ids": np.asarray(ids, np.int32), "moments": np.asarray([self.moments[i] for i in ids]).reshape(-1, 7),
                "sample_lab": lab, "sample_ids": sample_ids, "flags": np.asarray([self.labelled, self.empty])}

    @classmethod
    def from_arrays(cls, arrays: dict[str, np.ndarray]) -> LabPool:
        pool = cls()
        pool.moments = {int(i): np.asarray(m, np.float64) for i, m in zip(arrays["ids"], arrays["moments"])}
        pool._lab, pool._ids = [np.asarray(arrays["sample_lab"], np.float32)], [np.asarray(arrays["sample_ids"], np.int32)]
        pool.labelled, pool.empty = (bool(f) for f in arrays["flags"])
        return pool

    @classmethod
    def merged(cls, pools: Sequence[LabPool]) -> LabPool:
        """The pool of the union of the pools' images (samples in the pools' order)."""
        out = cls()
        for p in pools:
            if p.empty:
                continue
            for c, m in p.moments.items():
                out.moments[c] = out.moments[c] + m if c in out.moments else m.copy()
            out._lab += p._lab
            out._ids += p._ids
            out.labelled &= p.labelled
            out.empty = False
        return out


def _statistics_distance(a: tuple[int, np.ndarray, np.ndarray], b: tuple[int, np.ndarray, np.ndarray]) -> float:
    if a[0] == 0 or b[0] == 0:
        return float("nan")
    return float(np.sqrt(((a[1] - b[1]) ** 2).sum() + ((a[2] - b[2]) ** 2).sum()))


def _statistics_json(st: tuple[int, np.ndarray, np.ndarray]) -> dict[str, list[float]]:
    return {"mean": [float(v) for v in st[1]], "std": [float(v) for v in st[2]]}


def style_fidelity_of_pools(stylized: LabPool, references: LabPool, *, min_region_pixels: int = 64,
                            seed: int = 0) -> dict:
    """:func:`style_fidelity` of pooled pixels: the distances of the pools'
    samples (sliced Wasserstein) and of their exact moments (mean/std)."""
    if stylized.empty or references.empty:
        raise ValueError("style fidelity needs at least one stylised render and one reference image")
    s_all, r_all = stylized.statistics(), references.statistics()
    out: dict = {
        "swd_lab": sliced_wasserstein(stylized.sample(), references.sample(), seed=seed),
        "meanstd_lab": _statistics_distance(s_all, r_all),
        "stylized_stats": _statistics_json(s_all),
        "reference_stats": _statistics_json(r_all),
    }
    if not (stylized.labelled and references.labelled):
        return out
    regions = {}
    total = 0
    for c in sorted(set(stylized.moments) & set(references.moments)):
        a, b = stylized.statistics(c), references.statistics(c)
        if a[0] < min_region_pixels or b[0] < min_region_pixels:
            continue
        regions[int(c)] = {"pixels": a[0], "swd_lab": sliced_wasserstein(stylized.sample(c), references.sample(c), seed=seed),
                           "meanstd_lab": _statistics_distance(a, b)}
        total += a[0]
    out["regions"] = regions
    out["region_swd_lab"] = (float(sum(r["swd_lab"] * r["pixels"] for r in regions.values()) / total)
                             if total else float("nan"))
    out["region_coverage"] = float(total / max(1, s_all[0]))
    return out


def style_fidelity(
    stylized: Sequence[np.ndarray],
    references: Sequence[np.ndarray],
    *,
    stylized_masks: Sequence[np.ndarray | None] | None = None,
    stylized_labels: Sequence[np.ndarray] | None = None,
    reference_labels: Sequence[np.ndarray | None] | None = None,
    min_region_pixels: int = 64,
    seed: int = 0,
) -> dict:
    """Distance between the Lab colour distribution of stylised renders and
    of the reference images: sliced Wasserstein (``swd_lab``) and mean/std
    distance (``meanstd_lab``) over all pixels, and, when label maps exist
    for both sides, per semantic region (classes with at least
    ``min_region_pixels`` on both sides), aggregated weighted by the region's
    share of the stylised pixels (``region_swd_lab``)."""
    masks = list(stylized_masks) if stylized_masks is not None else [None] * len(stylized)
    if len(masks) != len(stylized):
        raise ValueError(f"{len(stylized)} images but {len(masks)} masks")
    s_labels = list(stylized_labels) if stylized_labels is not None else [None] * len(stylized)
    r_labels = list(reference_labels) if reference_labels is not None else [None] * len(references)
    s, r = LabPool(), LabPool()
    for im, m, lb in zip(stylized, masks, s_labels):
        s.add(im, m, lb)
    for im, lb in zip(references, r_labels):
        r.add(im, None, lb)
    return style_fidelity_of_pools(s, r, min_region_pixels=min_region_pixels, seed=seed)
