"""Image metrics of the evaluation: fidelity (PSNR, SSIM), content
preservation (SSIM of luminance edges), the Lab conversion and semantic
accuracy (style fidelity, colour statistics in Lab: :mod:`.colour`).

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
