"""The stylisation's equations on whole in-memory tensors: the reference.

Equations (paper sec. 5.2-5.3), per Gaussian i and iteration t:

    F_i    = D_AE(latent_i)                              (384-d semantic feature)
    A_i    = softmax(F_i K^T / temperature)              (T dictionary rows)
    M_w,i  = A_i mu,  S_w,i = A_i sigma
    f_i^t  = E_VGG(clamp(C0 * dc_i^t + 0.5, 0, 1))       (MLP VGGNet)
    mu_c^t, sigma_c^t = mean / unbiased std of f^t over Gaussians with opacity > thr
    dc_i^{t+1} = (D_VGG(S_w,i (f_i^t - mu_c^t) / (sigma_c^t + eps) + M_w,i) - 0.5) / C0

``content_stats: matched`` (beyond the official code, which normalises every
Gaussian by the global mu_c, sigma_c) gives each dictionary row k its own
content statistics, the attention-weighted moments of the content features
m_k = sum_i A_ik f_i / sum_i A_ik (and the same for the std), and each
Gaussian mu_c,i = A_i m, sigma_c,i = A_i s: every semantic part's content
distribution is mapped onto its own part of the references. With the global
statistics a part whose content mean differs from the scene's keeps that
offset, scaled by its style std, on top of its style mean.

:func:`stylize_dense` evaluates exactly that with the plain modules;
:func:`fpgs_flow.style.transfer.stylize_store` streams it over a store and the
tests compare the two. The colour and opacity conventions below are shared by
both, so they cannot drift apart.
"""

from __future__ import annotations

import torch
from torch import Tensor

from fpgs_flow.errors import UserInputError
from fpgs_flow.gaussians.layout import SH_C0

from .adain import MatchedMoments, local_adain, style_attention
from .dictionary import StyleDictionary, dictionary_global_code
from .networks import StyleNets
from .options import LatentDecoder, StylizeOptions


def dc_to_rgb(dc: Tensor) -> Tensor:
    """SH DC coefficients (n, 3) -> colours in [0, 1]."""
    return (SH_C0 * dc + 0.5).clamp(0.0, 1.0)


def rgb_to_dc(rgb: Tensor) -> Tensor:
    """Colours (n, 3) -> SH DC coefficients."""
    return (rgb - 0.5) / SH_C0


def opaque_mask(opacity_logits: Tensor, threshold: float) -> Tensor:
    """Gaussians whose opacity is above ``threshold``: the ones the content statistics use."""
    return torch.sigmoid(opacity_logits.reshape(-1)) > threshold


@torch.no_grad()
def stylize_dense(
    sh_dc: Tensor,
    opacity_logits: Tensor,
    latents: Tensor | None,
    dictionary: StyleDictionary,
    nets: StyleNets,
    ae_decode: LatentDecoder | None,
    options: StylizeOptions | None = None,
) -> Tensor:
    """The paper's equations on whole in-memory tensors: returns the new SH DC (N, 3).

    Reference implementation for tests; :func:`fpgs_flow.style.transfer.stylize_store` must match it."""
    opt = options or StylizeOptions()
    mu, sigma = dictionary.mu.float(), dictionary.sigma.float()
    attn = None
    if opt.semantic and dictionary.size > 1:
        if latents is None or ae_decode is None:
            raise UserInputError("semantic stylisation needs latents and an AE decoder")
        attn = style_attention(ae_decode(latents.float()), dictionary.keys.float(), opt.temperature, opt.attention)
        mean_w, std_w = attn @ mu, attn @ sigma
    else:
        mean_w, std_w = dictionary_global_code(dictionary)
    mask = opaque_mask(opacity_logits, opt.opacity_threshold)
    dc = sh_dc.float()
    for _ in range(opt.iterations):
        f = nets.mlp_vgg(dc_to_rgb(dc))
        fo = f[mask].double()
        mu_c, sd_c = fo.mean(0).float(), fo.std(0, unbiased=True).float()
        if attn is not None and opt.content_stats == "matched":
            rows = MatchedMoments.empty(attn.shape[1], f.shape[1]).add(attn[mask], f[mask])
            row_mean, row_std = rows.finalize(mu_c, sd_c)
            mu_c, sd_c = attn @ row_mean, attn @ row_std
        dc = rgb_to_dc(nets.decoder(local_adain(f, mu_c, sd_c, mean_w, std_w, opt.eps)))
    return dc
