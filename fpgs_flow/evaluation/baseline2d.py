"""The 2D per-frame stylisation baseline.

The same MLP VGGNet, colour decoder D_VGG and style dictionary as the 3D
method (``fpgs_flow.style``), applied to the PIXELS of each rendered image
independently instead of to the Gaussians of the scene:

    f_p     = E_VGG(rgb_p)                           per pixel p of one image
    mu_c, sigma_c = mean / unbiased std of f over that image's covered pixels
    A_p     = softmax(F_p K^T / temperature)         F_p: the pixel's semantic feature
    rgb_p  <- D_VGG(S_w,p (f_p - mu_c) / (sigma_c + eps) + M_w,p)     (x iterations)

Only the content statistics (per frame instead of per scene) and the domain
(pixels instead of Gaussians) differ from the 3D transfer, which is what
makes a per-frame method flicker between views. The semantic feature of a
pixel is either the rendered, AE-decoded latent of the original scene
(``rendered``: same semantics as the 3D method), the semantic encoder run on
the image itself (``image``: a truly 2D method) or none (global AdaIN).

:func:`stylize_image_2d` streams pixels in chunks (statistics merged exactly
with :class:`fpgs_flow.style.adain.RunningMoments`); it equals
:func:`fpgs_flow.style.dense.stylize_dense` applied to the pixels as if
they were Gaussians (the tests check this).
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np
import torch
from torch import Tensor

from fpgs_flow.style.adain import MatchedMoments, RunningMoments, local_adain, style_attention
from fpgs_flow.style.dictionary import StyleDictionary, dictionary_global_code
from fpgs_flow.style.networks import StyleNets
from fpgs_flow.style.options import StylizeOptions

#: (n, d) per-pixel semantic inputs -> (n, D) features comparable with the dictionary keys
FeatureDecoder = Callable[[Tensor], Tensor]


@torch.no_grad()
def stylize_image_2d(
    image: np.ndarray,
    dictionary: StyleDictionary,
    nets: StyleNets,
    *,
    semantic_inputs: np.ndarray | None = None,
    decode: FeatureDecoder | None = None,
    mask: np.ndarray | None = None,
    options: StylizeOptions | None = None,
    chunk_pixels: int = 65_536,
) -> np.ndarray:
    """Stylise one image (H, W, 3) float in [0, 1] -> (H, W, 3) float32.

    ``semantic_inputs`` (H, W, d) are per-pixel semantic inputs, turned into
    dictionary-key space by ``decode`` (e.g. the scene AE decoder for
    rendered 16-d latents; identity when None). ``mask`` (H, W) selects the
    pixels whose features define the frame's content statistics (covered
    pixels; all pixels when None or when fewer than two are covered)."""
    opt = options or StylizeOptions()
    img = np.asarray(image, np.float32)
    if img.ndim != 3 or img.shape[2] != 3:
        raise ValueError(f"expected an (H, W, 3) image, got shape {img.shape}")
    h, w = img.shape[:2]
    rgb = torch.from_numpy(np.clip(img, 0.0, 1.0).reshape(-1, 3).copy())
    m = torch.ones(h * w, dtype=torch.bool) if mask is None else torch.from_numpy(np.asarray(mask, bool).reshape(-1))
    if int(m.sum()) < 2:
        m = torch.ones_like(m)
    semantic = opt.semantic and dictionary.size > 1
    feats = None
    if semantic:
        if semantic_inputs is None:
            raise ValueError("semantic 2D stylisation needs per-pixel semantic inputs (rendered latents or encoder "
                             "features); use semantic off for the global code")
        sem = np.asarray(semantic_inputs, np.float32)
        if sem.shape[:2] != (h, w):
            raise ValueError(f"semantic inputs {sem.shape[:2]} do not match the image {h}x{w}")
        feats = torch.from_numpy(sem.reshape(h * w, -1).copy())
    g_mean, g_std = dictionary_global_code(dictionary)
    mu, sigma = dictionary.mu.float(), dictionary.sigma.float()
    keys = dictionary.keys.float()
    ranges = [(s, min(s + chunk_pixels, h * w)) for s in range(0, h * w, chunk_pixels)]

    attn = None
    if feats is not None:  # per-pixel attention, fixed over the iterations
        attn = [style_attention((feats[s:e] if decode is None else decode(feats[s:e])).float(), keys,
                                opt.temperature, opt.attention) for s, e in ranges]
    matched = attn is not None and opt.content_stats == "matched"
    dim = nets.mlp_vgg.model[5].out_features

    for _ in range(opt.iterations):
        moments = RunningMoments.empty(dim)
        rows = MatchedMoments.empty(dictionary.size, dim) if matched else None
        for i, (s, e) in enumerate(ranges):
            f = nets.mlp_vgg(rgb[s:e])[m[s:e]]
            moments = moments.add(f)
            if rows is not None:
                rows = rows.add(attn[i][m[s:e]], f)
        mu_c = torch.from_numpy(moments.mean).float()
        sd_c = torch.from_numpy(moments.std(unbiased=True)).float()
        row_codes = torch.cat(rows.finalize(mu_c, sd_c), dim=1) if rows is not None else None
        out = torch.empty_like(rgb)
        for i, (s, e) in enumerate(ranges):
            mean_w, std_w = (attn[i] @ mu, attn[i] @ sigma) if attn is not None else (g_mean, g_std)
            mean_c, std_c = mu_c, sd_c
            if row_codes is not None:
                mc = attn[i] @ row_codes
                mean_c, std_c = mc[:, :dim], mc[:, dim:]
            out[s:e] = nets.decoder(local_adain(nets.mlp_vgg(rgb[s:e]), mean_c, std_c, mean_w, std_w, opt.eps))
        rgb = out.clamp(0.0, 1.0)
    return rgb.reshape(h, w, 3).numpy()


def normalize_rendered_features(features: np.ndarray, alpha: np.ndarray, min_alpha: float = 1e-3) -> np.ndarray:
    """Rendered features are alpha-weighted sums; divide by alpha where
    something was rendered so that every covered pixel carries a full feature."""
    a = np.asarray(alpha, np.float32)[..., None]
    return np.where(a > min_alpha, np.asarray(features, np.float32) / np.maximum(a, min_alpha), 0.0).astype(np.float32)
