"""Image metrics of the evaluation: fidelity (PSNR, SSIM), content
preservation (SSIM of luminance edges), style fidelity (colour statistics and
sliced Wasserstein distance in CIE Lab, per semantic region where label maps
exist) and semantic accuracy.

Images are numpy arrays (H, W, 3), float in [0, 1] or uint8; masks are (H, W)
bool. SSIM follows Wang et al. 2004 with the usual Gaussian window (11 taps,
sigma 1.5, K1 0.01, K2 0.03, population covariances) and averages the SSIM
map over the "valid" interior, which is what scikit-image's
``structural_similarity(gaussian_weights=True, use_sample_covariance=False)``
returns (the tests compare against it).
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from fpgs_flow.semantics.labels import NUM_IDS

SSIM_SIGMA = 1.5
SSIM_RADIUS = 5  # int(3.5 * sigma + 0.5): scikit-image's truncation


def to_float_image(img: np.ndarray, name: str = "image") -> np.ndarray:
    """(H, W, C) float32 in [0, 1] from uint8 or float input."""
    a = np.asarray(img)
    if a.ndim == 2:
        a = a[..., None]
    if a.ndim != 3:
        raise ValueError(f"{name}: expected an (H, W, C) image, got shape {a.shape}")
    if a.dtype == np.uint8:
        return a.astype(np.float32) / 255.0
    if a.dtype == np.uint16:
        return a.astype(np.float32) / 65535.0
    return np.clip(a.astype(np.float32), 0.0, 1.0)


def _pair(a: np.ndarray, b: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    fa, fb = to_float_image(a, "first image"), to_float_image(b, "second image")
    if fa.shape != fb.shape:
        raise ValueError(f"image shapes differ: {fa.shape} vs {fb.shape}")
    return fa, fb


def _check_mask(mask: np.ndarray | None, shape: tuple[int, ...]) -> np.ndarray | None:
    if mask is None:
        return None
    m = np.asarray(mask, dtype=bool)
    if m.shape != tuple(shape[:2]):
        raise ValueError(f"mask shape {m.shape} does not match image {tuple(shape[:2])}")
    return m


# --------------------------------------------------------------------- fidelity
def mse(a: np.ndarray, b: np.ndarray, mask: np.ndarray | None = None) -> float:
    fa, fb = _pair(a, b)
    m = _check_mask(mask, fa.shape)
    d = (fa.astype(np.float64) - fb) ** 2
    if m is not None:
        if not m.any():
            return float("nan")
        d = d[m]
    return float(d.mean())


def psnr(a: np.ndarray, b: np.ndarray, mask: np.ndarray | None = None, max_val: float = 1.0) -> float:
    """Peak signal-to-noise ratio in dB over all (or the masked) pixels; inf when equal."""
    e = mse(a, b, mask)
    if np.isnan(e):
        return float("nan")
    return float("inf") if e == 0 else float(10.0 * np.log10(max_val**2 / e))


def _gaussian_taps(sigma: float = SSIM_SIGMA, radius: int = SSIM_RADIUS) -> np.ndarray:
    x = np.arange(-radius, radius + 1, dtype=np.float64)
    g = np.exp(-0.5 * (x / sigma) ** 2)
    return g / g.sum()


def ssim_map(a: np.ndarray, b: np.ndarray, data_range: float = 1.0, k1: float = 0.01, k2: float = 0.03) -> np.ndarray:
    """SSIM map (H - 10, W - 10), channels averaged, over the valid interior
    of the 11-tap Gaussian window (separable float64 convolutions in torch)."""
    import torch
    import torch.nn.functional as F

    fa, fb = _pair(a, b)
    h, w, c = fa.shape
    r = SSIM_RADIUS
    if h <= 2 * r or w <= 2 * r:
        raise ValueError(f"SSIM needs images larger than {2 * r + 1}x{2 * r + 1}, got {w}x{h}")
    x = torch.from_numpy(fa).double().permute(2, 0, 1)[:, None]  # (C,1,H,W)
    y = torch.from_numpy(fb).double().permute(2, 0, 1)[:, None]
    g = torch.from_numpy(_gaussian_taps())

    def blur(t: torch.Tensor) -> torch.Tensor:
        t = F.conv2d(t, g.view(1, 1, 1, -1))
        return F.conv2d(t, g.view(1, 1, -1, 1))

    mx, my = blur(x), blur(y)
    vx = blur(x * x) - mx * mx
    vy = blur(y * y) - my * my
    cxy = blur(x * y) - mx * my
    c1, c2 = (k1 * data_range) ** 2, (k2 * data_range) ** 2
    s = ((2 * mx * my + c1) * (2 * cxy + c2)) / ((mx * mx + my * my + c1) * (vx + vy + c2))
    return s[:, 0].mean(0).numpy()


def ssim(a: np.ndarray, b: np.ndarray, mask: np.ndarray | None = None, data_range: float = 1.0) -> float:
    """Mean SSIM; with ``mask`` the mean over interior pixels inside the mask."""
    s = ssim_map(a, b, data_range)
    m = _check_mask(mask, np.asarray(a).shape)
    if m is None:
        return float(s.mean())
    r = SSIM_RADIUS
    m = m[r:-r, r:-r]
    return float(s[m].mean()) if m.any() else float("nan")


# ----------------------------------------------------------------------- colour
def rgb_to_lab(img: np.ndarray) -> np.ndarray:
    """CIE Lab (D65) of an RGB image via OpenCV: L in [0, 100], a/b about [-127, 127]."""
    import cv2

    f = to_float_image(img)
    if f.shape[2] != 3:
        raise ValueError(f"Lab conversion needs 3 channels, got {f.shape[2]}")
    return cv2.cvtColor(np.ascontiguousarray(f), cv2.COLOR_RGB2Lab)


def luminance_edges(img: np.ndarray) -> np.ndarray:
    """Sobel gradient magnitude of the Lab lightness (L / 100), (H, W) float32."""
    import cv2

    lum = rgb_to_lab(img)[..., 0] / 100.0
    gx = cv2.Sobel(lum, cv2.CV_32F, 1, 0, ksize=3) / 8.0
    gy = cv2.Sobel(lum, cv2.CV_32F, 0, 1, ksize=3) / 8.0
    return np.sqrt(gx * gx + gy * gy)


def edge_ssim(original: np.ndarray, stylized: np.ndarray, mask: np.ndarray | None = None) -> float:
    """Content preservation: SSIM between the luminance-edge maps of two
    renders. Each edge map is divided by its own 99th percentile (clipped to
    1), so a global change of contrast, which a colour transfer is allowed to
    make, does not count as structure lost; moved, missing or new edges do."""
    ea, eb = _normalized_edges(original), _normalized_edges(stylized)
    return ssim(ea[..., None], eb[..., None], mask, data_range=1.0)


def _normalized_edges(img: np.ndarray) -> np.ndarray:
    e = luminance_edges(img)
    scale = float(np.percentile(e, 99))
    return np.clip(e / scale, 0.0, 1.0) if scale > 1e-6 else np.zeros_like(e)


def _pixels(img: np.ndarray, mask: np.ndarray | None) -> np.ndarray:
    lab = rgb_to_lab(img).reshape(-1, 3)
    m = _check_mask(mask, np.asarray(img).shape)
    return lab if m is None else lab[m.reshape(-1)]


def lab_pixels(images: Sequence[np.ndarray], masks: Sequence[np.ndarray | None] | None = None) -> np.ndarray:
    """All (masked) pixels of several images in Lab, (P, 3) float64."""
    masks = list(masks) if masks is not None else [None] * len(images)
    if len(masks) != len(images):
        raise ValueError(f"{len(images)} images but {len(masks)} masks")
    parts = [_pixels(im, m) for im, m in zip(images, masks)]
    return np.concatenate(parts).astype(np.float64) if parts else np.zeros((0, 3))


def mean_std_distance(x: np.ndarray, y: np.ndarray) -> float:
    """Euclidean distance between the per-channel (mean, std) of two pixel sets (P, C)."""
    if len(x) == 0 or len(y) == 0:
        return float("nan")
    d = np.concatenate([x.mean(0) - y.mean(0), x.std(0) - y.std(0)])
    return float(np.sqrt((d**2).sum()))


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


def wasserstein_1d(x: np.ndarray, y: np.ndarray, quantiles: int = 1024) -> float:
    """W1 between two 1D samples from their quantile functions."""
    a, b = np.asarray(x, np.float64).reshape(-1, 1), np.asarray(y, np.float64).reshape(-1, 1)
    return float(np.abs(_quantiles(a, quantiles) - _quantiles(b, quantiles)).mean())


def color_statistics(pixels: np.ndarray) -> dict[str, list[float]]:
    """Per-channel mean and std of (P, 3) Lab pixels."""
    if len(pixels) == 0:
        return {"mean": [float("nan")] * 3, "std": [float("nan")] * 3}
    return {"mean": [float(v) for v in pixels.mean(0)], "std": [float(v) for v in pixels.std(0)]}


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
    if not stylized or not references:
        raise ValueError("style fidelity needs at least one stylised render and one reference image")
    sx = lab_pixels(stylized, stylized_masks)
    ry = lab_pixels(references)
    out: dict = {
        "swd_lab": sliced_wasserstein(sx, ry, seed=seed),
        "meanstd_lab": mean_std_distance(sx, ry),
        "stylized_stats": color_statistics(sx),
        "reference_stats": color_statistics(ry),
    }
    if stylized_labels is None or reference_labels is None or any(r is None for r in reference_labels):
        return out
    masks = list(stylized_masks) if stylized_masks is not None else [None] * len(stylized)
    s_lab = np.concatenate([rgb_to_lab(im).reshape(-1, 3)[(np.ones(im.shape[:2], bool) if m is None else np.asarray(m, bool)).reshape(-1)]
                            for im, m in zip(stylized, masks)])
    s_ids = np.concatenate([np.asarray(lb).reshape(-1)[(np.ones(lb.shape[:2], bool) if m is None else np.asarray(m, bool)).reshape(-1)]
                            for lb, m in zip(stylized_labels, masks)])
    r_lab = lab_pixels(references)
    r_ids = np.concatenate([np.asarray(lb).reshape(-1) for lb in reference_labels])
    if len(r_ids) != len(r_lab) or len(s_ids) != len(s_lab):
        raise ValueError("label maps must have the same size as their images")
    regions = {}
    total = 0
    for c in np.intersect1d(np.unique(s_ids), np.unique(r_ids)):
        a, b = s_lab[s_ids == c], r_lab[r_ids == c]
        if len(a) < min_region_pixels or len(b) < min_region_pixels:
            continue
        regions[int(c)] = {"pixels": int(len(a)), "swd_lab": sliced_wasserstein(a, b, seed=seed),
                           "meanstd_lab": mean_std_distance(a, b)}
        total += len(a)
    out["regions"] = regions
    out["region_swd_lab"] = (float(sum(r["swd_lab"] * r["pixels"] for r in regions.values()) / total)
                             if total else float("nan"))
    out["region_coverage"] = float(total / max(1, len(s_lab)))
    return out


# -------------------------------------------------------------------- semantics
def label_confusion(pred: np.ndarray, gt: np.ndarray, valid: np.ndarray | None = None,
                    ignore_ids: Sequence[int] = (), n_ids: int = NUM_IDS) -> np.ndarray:
    """(n_ids, n_ids) pixel counts of ground-truth class (row) against
    predicted class (column); pixels with ``ignore_ids`` in the ground truth or
    outside ``valid`` are not counted. Counts of view sets add up, so a
    metric over many views can be computed in parts."""
    p, g = np.asarray(pred).reshape(-1), np.asarray(gt).reshape(-1)
    if p.shape != g.shape:
        raise ValueError(f"label maps differ in size: {np.asarray(pred).shape} vs {np.asarray(gt).shape}")
    keep = ~np.isin(g, np.asarray(list(ignore_ids), dtype=g.dtype)) if ignore_ids else np.ones_like(g, bool)
    if valid is not None:
        keep &= np.asarray(valid, bool).reshape(-1)
    p, g = p[keep].astype(np.int64), g[keep].astype(np.int64)
    for name, ids in (("ground truth", g), ("prediction", p)):
        if len(ids) and (ids.min() < 0 or ids.max() >= n_ids):
            raise ValueError(f"{name} label ids must lie in [0, {n_ids}); found {ids.min()}..{ids.max()}")
    return np.bincount(g * n_ids + p, minlength=n_ids * n_ids).reshape(n_ids, n_ids)


def scores_from_confusion(confusion: np.ndarray, ids: np.ndarray | None = None) -> dict:
    """Pixel accuracy and mean IoU (over the classes present in the ground
    truth) of a :func:`label_confusion` count matrix (``ids``: the class id of
    each row, default the row index)."""
    c = np.asarray(confusion, dtype=np.int64)
    ids = np.arange(len(c)) if ids is None else np.asarray(ids)
    total = int(c.sum())
    if total == 0:
        return {"pixel_accuracy": float("nan"), "miou": float("nan"), "iou": {}, "pixels": 0}
    hit, in_gt, in_pred = np.diag(c), c.sum(1), c.sum(0)
    ious = {int(ids[k]): float(hit[k] / (in_gt[k] + in_pred[k] - hit[k])) for k in np.flatnonzero(in_gt)}
    return {"pixel_accuracy": float(hit.sum() / total), "miou": float(np.mean(list(ious.values()))),
            "iou": ious, "pixels": total}


def semantic_accuracy(pred: np.ndarray, gt: np.ndarray, valid: np.ndarray | None = None,
                      ignore_ids: Sequence[int] = ()) -> dict:
    """Pixel accuracy and mean IoU (over the classes present in the ground
    truth) of a predicted label map; pixels with ``ignore_ids`` in the ground
    truth or outside ``valid`` are not counted. Any integer ids (16-bit maps
    too): they are numbered densely first."""
    p, g = np.asarray(pred), np.asarray(gt)
    if p.shape != g.shape:
        raise ValueError(f"label maps differ in size: {p.shape} vs {g.shape}")
    ids, dense = np.unique(np.concatenate([p.reshape(-1), g.reshape(-1)]), return_inverse=True)
    ignore = np.searchsorted(ids, [i for i in ignore_ids if np.any(ids == i)]).tolist()  # in the dense numbering
    conf = label_confusion(dense[:p.size], dense[p.size:], valid, ignore, n_ids=max(len(ids), 1))
    return scores_from_confusion(conf, ids)
