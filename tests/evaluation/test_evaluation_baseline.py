"""The 2D per-frame baseline against the stylisation engineer's dense equations."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from fpgs_flow.evaluation.baseline2d import (
    normalize_rendered_features,
    stylize_image_2d,
)
from fpgs_flow.style.decoder import ColorDecoder
from fpgs_flow.style.dense import rgb_to_dc, stylize_dense
from fpgs_flow.style.dictionary import StyleDictionary
from fpgs_flow.style.networks import StyleNets
from fpgs_flow.style.options import StylizeOptions
from fpgs_flow.style.vgg import MLPVGG


def nets(seed: int = 0) -> StyleNets:
    torch.manual_seed(seed)
    mlp = MLPVGG()
    with torch.no_grad():  # keep relu2_1 features alive for random weights
        for lin in mlp.model[1::2]:
            lin.bias.add_(0.3)
    return StyleNets(mlp.eval(), ColorDecoder().eval())


def decoder16(seed: int = 0) -> torch.nn.Module:
    torch.manual_seed(seed)
    return torch.nn.Sequential(torch.nn.Linear(16, 64), torch.nn.ReLU(), torch.nn.Linear(64, 384)).eval()


def dictionary(t: int = 6, seed: int = 0) -> StyleDictionary:
    g = torch.Generator().manual_seed(seed)
    return StyleDictionary(keys=torch.randn(t, 384, generator=g), mu=torch.rand(t, 128, generator=g),
                           sigma=torch.rand(t, 128, generator=g) + 0.1, source_index=np.zeros(t, np.int64),
                           cluster_id=np.arange(t), pixel_fraction=np.full(t, 1 / t), sources=["ref.png"])


@pytest.mark.parametrize("content_stats", ["global", "matched"])
def test_chunked_2d_equals_dense_equations_on_pixels(content_stats):
    rng = np.random.default_rng(0)
    img = rng.uniform(0.05, 0.95, (12, 17, 3)).astype(np.float32)
    lat = rng.normal(size=(12, 17, 16)).astype(np.float32)
    mask = rng.random((12, 17)) > 0.3
    n, d, dec = nets(), dictionary(), decoder16()
    opt = StylizeOptions(iterations=2, temperature=5.0, content_stats=content_stats)
    ours = stylize_image_2d(img, d, n, semantic_inputs=lat, decode=dec, mask=mask, options=opt, chunk_pixels=50)
    logits = torch.from_numpy(np.where(mask.reshape(-1), 20.0, -20.0).astype(np.float32))
    ref_dc = stylize_dense(rgb_to_dc(torch.from_numpy(img.reshape(-1, 3))), logits, torch.from_numpy(lat.reshape(-1, 16)),
                           d, n, dec, StylizeOptions(iterations=2, temperature=5.0, opacity_threshold=0.5,
                                                     content_stats=content_stats))
    ref = (0.28209479177387814 * ref_dc + 0.5).clamp(0, 1).reshape(12, 17, 3).numpy()
    np.testing.assert_allclose(ours, ref, atol=2e-5)
    assert np.abs(ours - img).mean() > 0.01  # it did restyle


def test_global_mode_and_per_frame_statistics():
    rng = np.random.default_rng(1)
    n, d = nets(), dictionary()
    opt = StylizeOptions(semantic=False)
    img = rng.uniform(0.3, 0.7, (16, 16, 3)).astype(np.float32)
    wider = np.concatenate([img, np.full((16, 16, 3), 0.05, np.float32)], axis=1)  # same pixels + a dark region
    a = stylize_image_2d(img, d, n, options=opt)
    b = stylize_image_2d(wider, d, n, options=opt)[:, :16]
    # per-frame content statistics: identical input pixels get different colours
    assert np.abs(a - b).mean() > 1e-3
    # excluding the dark region from the statistics (mask) restores the same result
    mask = np.zeros((16, 32), bool)
    mask[:, :16] = True
    c = stylize_image_2d(wider, d, n, options=opt, mask=mask)[:, :16]
    np.testing.assert_allclose(a, c, atol=1e-5)


def test_semantic_mode_needs_inputs():
    with pytest.raises(ValueError, match="semantic inputs"):
        stylize_image_2d(np.zeros((4, 4, 3), np.float32), dictionary(), nets())
    with pytest.raises(ValueError, match="do not match"):
        stylize_image_2d(np.zeros((4, 4, 3), np.float32), dictionary(), nets(), semantic_inputs=np.zeros((3, 4, 384)))


def test_normalize_rendered_features():
    f = np.ones((2, 2, 3), np.float32) * 0.5
    a = np.array([[0.5, 1.0], [0.0, 0.25]], np.float32)
    out = normalize_rendered_features(f * a[..., None] * 2, a)
    np.testing.assert_allclose(out[0, 0], 1.0)
    np.testing.assert_allclose(out[1, 0], 0.0)
    np.testing.assert_allclose(out[1, 1], 1.0)
