"""Scribble stylisation: colours painted over a rendered view reach the
Gaussians of the matching semantic region (FPGS appendix A)."""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import pytest
import torch

WEIGHTS = Path(os.environ.get("FPGS_FLOW_WEIGHTS", Path(__file__).resolve().parents[3] / "shared" / "weights"))
needs_weights = pytest.mark.skipif(not (WEIGHTS / "mlp_vgg_relu2_1.pth").is_file(), reason="published weights absent")


def two_region_scene(n_side: int = 24):
    """A wall of grey Gaussians at z = 3: the left half has semantic latent A,
    the right half latent B."""
    from fpgs_flow.gaussians.tensors import GaussianTensors

    xs, ys = np.meshgrid(np.linspace(-1.6, 1.6, n_side), np.linspace(-1.2, 1.2, n_side))
    n = xs.size
    means = np.stack([xs.ravel(), ys.ravel(), np.full(n, 3.0)], 1)
    lat = np.zeros((n, 16), np.float32)
    left = means[:, 0] < 0
    lat[left, 0], lat[~left, 1] = 3.0, 3.0
    g = GaussianTensors(
        means=torch.tensor(means, dtype=torch.float32),
        quats=torch.tensor([[1.0, 0, 0, 0]]).repeat(n, 1),
        log_scales=torch.full((n, 3), float(np.log(0.09))),
        opacity_logits=torch.full((n,), 4.0),
        sh=torch.full((n, 1, 3), 0.0),  # grey: C0 * 0 + 0.5
        latents=torch.tensor(lat),
    )
    return g, left


def test_scribble_dictionary_clusters_the_render_and_reads_codes_from_the_scribble():
    from fpgs_flow.gaussians.camera import Camera
    from fpgs_flow.semantics.autoencoder import SemanticAutoencoder
    from fpgs_flow.style.scribble import render_view_features, scribble_dictionary

    torch.manual_seed(0)
    g, _ = two_region_scene()
    cam = Camera.look_at([0, 0, 0], [0, 0, 3], width=64, height=48)
    ae = SemanticAutoencoder().eval()
    rgb, feats, mask = render_view_features(g, cam, ae.decode)
    assert rgb.shape == (48, 64, 3) and feats.shape == (48, 64, 384) and mask.mean() > 0.9
    scribble = rgb.copy()
    scribble[:, :32] = (220, 30, 30)  # left half red
    scribble[:, 32:] = (30, 30, 220)  # right half blue

    def mean_colour_encoder(x):  # (1,3,H,W) -> (1,3,H,W): codes are plain colour statistics
        return x

    d, cmap = scribble_dictionary(scribble, feats, mask, mean_colour_encoder, clusters=2)
    assert d.size == 2
    left_cluster, right_cluster = cmap[24, 8], cmap[24, 56]
    assert left_cluster != right_cluster
    assert d.mu[left_cluster, 0] > 0.8 and d.mu[right_cluster, 2] > 0.8  # red and blue codes
    with pytest.raises(ValueError, match="paint over the written view"):
        scribble_dictionary(scribble[:, :40], feats, mask, mean_colour_encoder)


@needs_weights
def test_scribble_stylises_the_matching_gaussians(tmp_path, monkeypatch):
    from fpgs_flow.gaussians.camera import Camera
    from fpgs_flow.gaussians.store import GaussianStore
    from fpgs_flow.semantics.autoencoder import SemanticAutoencoder
    from fpgs_flow.style.dense import dc_to_rgb
    from fpgs_flow.style.networks import load_style_nets, reference_encoder
    from fpgs_flow.style.options import StylizeOptions
    from fpgs_flow.style.scene_cache import build_scene_cache
    from fpgs_flow.style.scribble import render_view_features, scribble_dictionary
    from fpgs_flow.style.transfer import stylize_store

    monkeypatch.setenv("FPGS_FLOW_WEIGHTS", str(WEIGHTS))  # found beside the checkout without the variable too
    torch.manual_seed(0)
    g, left = two_region_scene()
    g.to_store(tmp_path / "scene")
    store = GaussianStore.open(tmp_path / "scene")
    cam = Camera.look_at([0, 0, 0], [0, 0, 3], width=64, height=48)
    ae = SemanticAutoencoder().eval()
    rgb, feats, mask = render_view_features(g, cam, ae.decode)
    scribble = rgb.copy()
    scribble[:, :32] = (200, 60, 40)
    scribble[:, 32:] = (40, 80, 200)
    nets, _ = load_style_nets(allow_download=False)
    enc, _ = reference_encoder(nets, None)
    d, _ = scribble_dictionary(scribble, feats, mask, enc, clusters=2)
    with torch.no_grad():
        cache = build_scene_cache(store, tmp_path / "cache", nets=nets, ae_decode=ae.decode, rank=None)
        out, _ = stylize_store(store, tmp_path / "out", d, nets, cache=cache, options=StylizeOptions(iterations=2))
    rgb_out = dc_to_rgb(torch.from_numpy(out.read(["sh_dc"])["sh_dc"])).numpy()
    red_minus_blue = rgb_out[:, 0] - rgb_out[:, 2]
    assert red_minus_blue[left].mean() > 0.2 > -0.2 > red_minus_blue[~left].mean()
