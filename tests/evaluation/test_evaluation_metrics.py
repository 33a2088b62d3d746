"""Image metrics against known values and independent implementations."""

from __future__ import annotations

import numpy as np
import pytest

from fpgs_flow.evaluation import colour as C
from fpgs_flow.evaluation import metrics as M


def smooth_image(h: int = 40, w: int = 52, seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    y, x = np.mgrid[0:h, 0:w] / 10.0
    img = np.stack([0.5 + 0.3 * np.sin(x * a + y * b) for a, b in rng.uniform(0.5, 2.0, (3, 2))], -1)
    return np.clip(img + rng.normal(0, 0.02, img.shape), 0, 1).astype(np.float32)


def test_psnr_known_value_and_mask():
    a = np.zeros((8, 8, 3), np.float32)
    b = a + 0.1
    assert M.psnr(a, b) == pytest.approx(20.0)
    assert M.psnr(a, a) == float("inf")
    mask = np.zeros((8, 8), bool)
    mask[:2] = True
    b2 = b.copy()
    b2[2:] = 0.5
    assert M.psnr(a, b2, mask) == pytest.approx(20.0)
    assert M.psnr(np.zeros((8, 8, 3), np.uint8), np.full((8, 8, 3), 255, np.uint8)) == pytest.approx(0.0)


def test_ssim_constant_images_closed_form():
    # constant images: SSIM = (2ab + C1) / (a^2 + b^2 + C1) exactly
    a, b = 0.3, 0.6
    c1 = 0.01**2
    val = M.ssim(np.full((20, 20, 3), a, np.float32), np.full((20, 20, 3), b, np.float32))
    assert val == pytest.approx((2 * a * b + c1) / (a * a + b * b + c1), rel=1e-6)


def test_ssim_matches_scikit_image():
    skm = pytest.importorskip("skimage.metrics")
    a = smooth_image(seed=0)
    b = np.clip(a * 0.8 + 0.1 + np.random.default_rng(3).normal(0, 0.05, a.shape), 0, 1).astype(np.float32)
    ref = skm.structural_similarity(a, b, channel_axis=2, gaussian_weights=True, sigma=1.5,
                                    use_sample_covariance=False, data_range=1.0)
    assert M.ssim(a, b) == pytest.approx(ref, abs=1e-6)
    assert M.ssim(a, a) == pytest.approx(1.0)


def test_edge_ssim_keeps_structure_under_recolouring_but_not_under_blur():
    import cv2

    a = smooth_image(seed=1)
    recoloured = np.clip(a[..., [2, 0, 1]] * 0.9 + 0.05, 0, 1)
    shifted = np.roll(a, 6, axis=1)
    s_recol = M.edge_ssim(a, np.clip(a * 0.7 + 0.2, 0, 1))
    assert s_recol > 0.9
    assert M.edge_ssim(a, shifted) < s_recol - 0.3
    blurred = cv2.GaussianBlur(a, (0, 0), 3)
    assert M.edge_ssim(a, blurred) < s_recol
    assert np.isfinite(M.edge_ssim(a, recoloured))


def test_sliced_wasserstein_against_scipy_and_properties():
    from scipy.stats import wasserstein_distance

    rng = np.random.default_rng(0)
    x = rng.normal(0, 1, (1024, 1))
    y = rng.normal(0.7, 2.0, (1024, 1))
    # 1D: every projection is +-1, so SWD equals the exact W1 for equal sizes
    assert C.sliced_wasserstein(x, y, quantiles=1024) == pytest.approx(wasserstein_distance(x[:, 0], y[:, 0]), rel=1e-9)
    x3 = rng.normal(0, 1, (3000, 3))
    assert C.sliced_wasserstein(x3, x3) == 0.0
    near = C.sliced_wasserstein(x3, x3 + [0.1, 0, 0])
    far = C.sliced_wasserstein(x3, x3 + [2.0, 0, 0])
    assert 0 < near < far
    assert C.sliced_wasserstein(x3, y.repeat(3, 1), seed=5) == C.sliced_wasserstein(x3, y.repeat(3, 1), seed=5)


def test_lab_conversion_known_values():
    lab = M.rgb_to_lab(np.array([[[1.0, 1.0, 1.0], [0.0, 0.0, 0.0]]], np.float32))
    np.testing.assert_allclose(lab[0, 0], [100.0, 0.0, 0.0], atol=0.05)
    np.testing.assert_allclose(lab[0, 1], [0.0, 0.0, 0.0], atol=0.05)


def test_style_fidelity_regions():
    rng = np.random.default_rng(0)
    labels = np.zeros((20, 20), np.uint8)
    labels[:, 10:] = 7
    ref = np.zeros((20, 20, 3), np.float32)
    ref[labels == 0] = [0.8, 0.3, 0.2]
    ref[labels == 7] = [0.2, 0.3, 0.8]
    good = ref + rng.normal(0, 0.01, ref.shape).astype(np.float32)
    swapped = good[:, ::-1].copy()  # same colours overall, wrong regions
    r_good = C.style_fidelity([good], [ref], stylized_labels=[labels], reference_labels=[labels])
    r_swap = C.style_fidelity([swapped], [ref], stylized_labels=[labels], reference_labels=[labels])
    # global statistics cannot tell them apart, the per-region distance can
    assert r_swap["swd_lab"] == pytest.approx(r_good["swd_lab"], rel=0.3, abs=0.5)
    assert r_swap["region_swd_lab"] > 10 * r_good["region_swd_lab"]
    assert set(r_good["regions"]) == {0, 7}
    assert C.style_fidelity([good], [ref])["meanstd_lab"] < 1.0


def test_lab_pools_of_parts_merge_into_the_pool_of_the_whole():
    """Pooled Lab pixels: exact moments (numpy's mean and population std of
    every pixel) and a capped, reproducible sample; pools of parts of an
    image set, merged in any order, give the whole set's moments, sample and
    style distances."""
    rng = np.random.default_rng(1)
    images = [rng.random((12, 10, 3)).astype(np.float32) for _ in range(4)]
    masks = [rng.random((12, 10)) > 0.3 for _ in images]
    labels = [np.where(rng.random((12, 10)) > 0.5, 7, 8).astype(np.uint8) for _ in images]
    ref = rng.random((12, 12, 3)).astype(np.float32)
    ref_labels = np.where(np.arange(144).reshape(12, 12) % 2, 7, 8).astype(np.uint8)

    def pool(ix, cap=None):
        out = C.LabPool()
        for i in ix:
            out.add(images[i], masks[i], labels[i], cap=cap, seed=[0, i])
        return out

    whole = pool(range(4))
    lab = np.concatenate([M.rgb_to_lab(im)[m] for im, m in zip(images, masks)]).astype(np.float64)
    n, mean, std = whole.statistics()
    assert n == len(lab) == sum(int(m.sum()) for m in masks)
    np.testing.assert_allclose(mean, lab.mean(0), rtol=1e-10)
    np.testing.assert_allclose(std, lab.std(0), rtol=1e-8)
    ids = np.concatenate([lb[m] for lb, m in zip(labels, masks)])
    assert whole.statistics(7)[0] == int((ids == 7).sum())
    np.testing.assert_allclose(whole.statistics(8)[1], lab[ids == 8].mean(0), rtol=1e-10)
    assert len(whole.sample()) == n  # no cap: every pixel
    merged = C.LabPool.merged([pool([3, 1]), C.LabPool(), pool([0, 2])])
    back = C.LabPool.from_arrays(merged.to_arrays())
    refs = C.LabPool()
    refs.add(ref, None, ref_labels)
    want = C.style_fidelity_of_pools(whole, refs)
    for other in (merged, back):
        assert other.count == n and np.array_equal(other.sample(), whole.sample())
        got = C.style_fidelity_of_pools(other, refs)
        assert got["swd_lab"] == want["swd_lab"] and set(got["regions"]) == {7, 8}
        assert got["meanstd_lab"] == pytest.approx(want["meanstd_lab"], rel=1e-9)
        assert got["region_swd_lab"] == pytest.approx(want["region_swd_lab"], rel=1e-12)
    # the list form is the pools' distance
    direct = C.style_fidelity(images, [ref], stylized_masks=masks, stylized_labels=labels, reference_labels=[ref_labels])
    assert direct["swd_lab"] == want["swd_lab"] and direct["regions"] == want["regions"]
    # a cap samples that many pixels of each image, the same ones whatever the split; moments stay exact
    capped = pool(range(4), cap=20)
    assert len(capped.sample()) == 4 * 20 and capped.statistics()[0] == n
    assert np.array_equal(C.LabPool.merged([pool([2, 3], cap=20), pool([0, 1], cap=20)]).sample(), capped.sample())
    assert not np.array_equal(pool([0], cap=20).sample(), pool([0], cap=21).sample()[:20])
    unlabelled = C.LabPool()
    unlabelled.add(images[0])
    assert not unlabelled.labelled and "regions" not in C.style_fidelity_of_pools(unlabelled, refs)
    with pytest.raises(ValueError, match="same size"):
        unlabelled.add(images[0], None, labels[0][:5])
    with pytest.raises(ValueError, match="at least one stylised render"):
        C.style_fidelity_of_pools(C.LabPool(), refs)


def test_semantic_accuracy():
    gt = np.array([[0, 0, 1, 1], [2, 2, 1, 255]])
    pred = np.array([[0, 1, 1, 1], [2, 2, 1, 0]])
    r = M.semantic_accuracy(pred, gt, ignore_ids=[255])
    assert r["pixel_accuracy"] == pytest.approx(6 / 7)
    assert r["iou"] == {0: 0.5, 1: 0.75, 2: 1.0}
    assert r["miou"] == pytest.approx(0.75)


def _accuracy_by_class_masks(pred, gt, keep):
    """Pixel accuracy and IoU straight from class masks (the reference)."""
    p, g = pred[keep], gt[keep]
    ious = {int(c): np.count_nonzero((p == c) & (g == c)) / np.count_nonzero((p == c) | (g == c)) for c in np.unique(g)}
    return (p == g).mean(), ious


def test_semantic_confusion_counts_add_up_over_parts():
    """Accuracy and IoU from summed confusion counts of view parts equal the
    class-mask computation over all pixels at once (what a chunked
    evaluate_semantics relies on), for 8-bit and 16-bit ids."""
    rng = np.random.default_rng(0)
    gt = rng.integers(0, 12, (3, 20, 30))
    pred = np.where(rng.random(gt.shape) < 0.7, gt, rng.integers(0, 14, gt.shape))
    gt[0, :2] = 255
    valid = rng.random(gt.shape) < 0.9
    parts = [M.label_confusion(pred[i], gt[i], valid[i], ignore_ids=[255]) for i in range(3)]
    got = M.scores_from_confusion(sum(parts))
    acc, ious = _accuracy_by_class_masks(pred, gt, valid & (gt != 255))
    assert got["pixel_accuracy"] == pytest.approx(acc) and got["pixels"] == np.count_nonzero(valid & (gt != 255))
    assert got["iou"].keys() == ious.keys() and all(got["iou"][k] == pytest.approx(v) for k, v in ious.items())
    wide = gt * 1000  # 16-bit label maps: ids are numbered densely
    r = M.semantic_accuracy(pred * 1000, wide, valid, ignore_ids=[255_000])
    assert r["pixel_accuracy"] == pytest.approx(acc) and set(r["iou"]) == {k * 1000 for k in ious}
    with pytest.raises(ValueError, match=r"ground truth label ids must lie in \[0, 256\)"):
        M.label_confusion(pred[0], wide[0])


def test_bad_inputs_are_clear():
    with pytest.raises(ValueError, match="shapes differ"):
        M.psnr(np.zeros((4, 4, 3)), np.zeros((4, 5, 3)))
    with pytest.raises(ValueError, match="larger than"):
        M.ssim(np.zeros((5, 5, 3)), np.zeros((5, 5, 3)))
    with pytest.raises(ValueError, match="mask shape"):
        M.psnr(np.zeros((4, 4, 3)), np.zeros((4, 4, 3)), np.ones((3, 3), bool))
