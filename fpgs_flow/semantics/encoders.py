"""One interface for the semantic encoders, chosen by name in pipeline.yaml.

Every encoder maps an RGB image (and, for ``labels``, its label map) to a
feature map with ``dim`` channels; ``dense`` encoders already produce maps at
the requested output size, the others return a token grid that
:func:`fpgs_flow.semantics.guided.guided_upsample` brings to image resolution.
"""

from __future__ import annotations

from typing import Literal, Protocol

import numpy as np
from pydantic import BaseModel, ConfigDict

from fpgs_flow.params import bool_field, int_field, int_item

EncoderName = Literal["dino_vits8", "dinov2_vits14", "labels"]
#: an input image side (pixels)
_Side = int_item(ge=8, le=8192)


class EncoderConfig(BaseModel):
    """Which encoder, and where its weights come from."""

    model_config = ConfigDict(extra="forbid")

    name: EncoderName = "dino_vits8"
    #: Weights file; when unset: $FPGS_FLOW_WEIGHTS/<official name>, then the cache, then the official URL.
    weights: str | None = None
    allow_download: bool = bool_field(False)
    #: Patch-embedding stride (FPGS: 4 on ViT-S/8); None = patch size.
    stride: int | None = int_field(4, ge=1, le=64)
    input_size: tuple[_Side, _Side] = (448, 448)
    flip_average: bool = bool_field(True)


class SemanticEncoder(Protocol):
    name: str
    dim: int
    dense: bool

    def info(self) -> dict: ...

    def encode(self, image: np.ndarray | None, label_map: np.ndarray | None, *args, **kwargs) -> np.ndarray: ...


def build_encoder(cfg: EncoderConfig, device: str = "cpu") -> SemanticEncoder:
    """Instantiate the configured encoder (loads weights; raises FileNotFoundError
    with a how-to line when DINO weights are missing)."""
    if cfg.name == "labels":
        from .labels import LabelsEncoder

        return LabelsEncoder()
    from .dino import DinoEncoder

    stride = cfg.stride
    if cfg.name == "dinov2_vits14" and stride == 4:
        stride = None  # the stride-4 option is defined for ViT-S/8; DINOv2 runs at its native stride
    return DinoEncoder(
        cfg.name,
        cfg.weights,
        allow_download=cfg.allow_download,
        stride=stride,
        input_size=tuple(cfg.input_size),
        flip_average=cfg.flip_average,
        device=device,
    )


def weights_file_for(cfg: EncoderConfig) -> str | None:
    """The weights path a run would depend on when it is known without loading (for cache keys)."""
    if cfg.name == "labels":
        return None
    if cfg.weights:
        return cfg.weights
    import os

    from .dino import DINO_VITS8, DINOV2_VITS14
    from .weights import WEIGHTS_ENV

    env = os.environ.get(WEIGHTS_ENV)
    if env:
        spec = DINO_VITS8 if cfg.name == "dino_vits8" else DINOV2_VITS14
        return os.path.join(env, spec.file_name)
    return None
