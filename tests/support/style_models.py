"""Shared test setup (moved from the test modules that first needed it)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch

from fpgs_flow.gaussians.layout import SH_C0
from fpgs_flow.gaussians.store import GaussianStore
from fpgs_flow.style.decoder import ColorDecoder
from fpgs_flow.style.dictionary import StyleDictionary
from fpgs_flow.style.networks import StyleNets
from fpgs_flow.style.vgg import MLPVGG, VGGRelu21Weights


def make_store(path: Path, n: int, chunk_rows: int, seed: int = 0, colours: np.ndarray | None = None) -> GaussianStore:
    rng = np.random.default_rng(seed)
    st = GaussianStore.create(path, n, sh_degree=1, latent_dim=16, chunk_rows=chunk_rows, shard_rows=chunk_rows * 2)
    rgb = colours if colours is not None else rng.uniform(0.05, 0.95, (n, 3))
    st.write_rows(0, {
        "means": rng.normal(size=(n, 3)).astype(np.float32),
        "log_scales": np.full((n, 3), -3, np.float32),
        "quats": np.tile(np.array([1, 0, 0, 0], np.float32), (n, 1)),
        "opacity_logits": rng.normal(0, 3, n).astype(np.float32),
        "sh_dc": ((rgb - 0.5) / SH_C0).astype(np.float32),
        "sh_rest": rng.normal(0, 0.05, (n, 3, 3)).astype(np.float32),
        "latents": rng.normal(size=(n, 16)).astype(np.float32),
    })
    return st


def random_nets(seed: int = 0) -> StyleNets:
    torch.manual_seed(seed)
    mlp = MLPVGG.from_vgg(VGGRelu21Weights.from_state_dict(random_vgg_state_dict("adain", seed)))
    return StyleNets(mlp, ColorDecoder())


def random_dictionary(t: int, seed: int = 0) -> StyleDictionary:
    g = torch.Generator().manual_seed(seed)
    return StyleDictionary(
        keys=torch.randn(t, 384, generator=g), mu=torch.rand(t, 128, generator=g) * 2,
        sigma=torch.rand(t, 128, generator=g) + 0.1, source_index=np.zeros(t, np.int64),
        cluster_id=np.arange(t), pixel_fraction=np.full(t, 1.0 / t), sources=["ref.png"],
    )


def random_vgg_state_dict(layout: str, seed: int = 0) -> dict[str, torch.Tensor]:
    g = torch.Generator().manual_seed(seed)

    def conv(o: int, i: int, k: int = 3) -> tuple[torch.Tensor, torch.Tensor]:
        return torch.randn(o, i, k, k, generator=g) * (2.0 / (i * k * k)) ** 0.5, torch.randn(o, generator=g) * 0.1

    c11, c12, c21 = conv(64, 3), conv(64, 64), conv(128, 64)
    if layout == "adain":
        pre = conv(3, 3, 1)
        sd = {"0.weight": pre[0], "0.bias": pre[1]}
        for idx, (w, b) in zip((2, 5, 9), (c11, c12, c21)):
            sd[f"{idx}.weight"], sd[f"{idx}.bias"] = w, b
        sd["12.weight"] = torch.zeros(128, 128, 3, 3)  # deeper layers are ignored
        sd["12.bias"] = torch.zeros(128)
        return sd
    sd = {}
    for idx, (w, b) in zip((0, 2, 5), (c11, c12, c21)):
        sd[f"features.{idx}.weight"], sd[f"features.{idx}.bias"] = w, b
    sd["classifier.0.weight"] = torch.zeros(4, 4)
    return sd
