"""Stage ``style_dictionary``: the style dictionary of one style's reference images."""

from __future__ import annotations

from pathlib import Path
from typing import Literal

from pydantic import Field

from fpgs_flow.engine import StageContext, StageError, StageParams, stage
from fpgs_flow.params import bool_field, float_field, int_field, seed_field
from fpgs_flow.semantics.encoders import EncoderConfig

from ._weights import dictionary_weights


def _label_maps(image: Path) -> list[Path]:
    """Where the dictionary looks for a reference's label map
    (fpgs_flow.style.networks.label_map_for), present or not: each is in the key."""
    return [image.with_name(image.stem + ".labels.png"), image.parent.parent / "semantics" / (image.stem + ".png")]


class StyleDictionaryParams(StageParams):
    #: Semantic encoder of the reference tokens; must match the scene's.
    encoder: EncoderConfig = Field(default_factory=EncoderConfig)
    semantic: bool = bool_field(True)  # False: one global style code (the ablation)
    clusters: int = int_field(10, ge=1, le=100_000)
    local_weight: float = float_field(0.7, ge=0, le=1)
    seed: int = seed_field()
    max_side: int | None = int_field(1024, ge=1, le=16384)
    #: CNN VGG19 weights (AdaIN vgg_normalised or torchvision vgg19 layout);
    #: unset: FPGS_FLOW_WEIGHTS/vgg_normalised.pth, else the MLP VGGNet per pixel.
    cnn_vgg: str | None = None
    pooling: Literal["max", "avg"] = "max"
    mlp_vgg: str | None = None
    decoder: str | None = None


@stage(
    "style_dictionary",
    version="1",
    params=StyleDictionaryParams,
    inputs={},
    outputs={"dictionary": "style_dictionary"},
    partitioning=("style",),
    external_inputs=dictionary_weights,
    companions=_label_maps,
    reads_dataset=False,  # a style's references and weights only: a sequence added leaves it cached
)
def style_dictionary(ctx: StageContext[StyleDictionaryParams]) -> None:
    """Cluster each reference's semantic tokens and store per-cluster style codes."""
    from fpgs_flow.semantics.encoders import build_encoder
    from fpgs_flow.style.networks import dictionary_from_files, load_style_nets, reference_encoder

    p = ctx.params
    files = list(ctx.partition_files.get("style", []))
    if not files:
        raise StageError(f"style partition {dict(ctx.partition)} has no reference images")
    nets, weights = load_style_nets(p.mlp_vgg, p.decoder)
    style_enc, style_enc_name = reference_encoder(nets, p.cnn_vgg, p.pooling)
    sem = build_encoder(p.encoder) if p.semantic else None
    d, cmaps, timings = dictionary_from_files(
        files, sem, style_enc, clusters=p.clusters, local_weight=p.local_weight, seed=p.seed,
        max_side=p.max_side, progress=ctx.progress,
    )
    d.meta.update({"style_encoder": style_enc_name, "semantic_encoder": sem.info() if sem is not None else None,
                   "clusters": p.clusters, "local_weight": p.local_weight, **weights})
    out = ctx.output("dictionary")
    d.save(out)
    _save_cluster_maps(out, d.sources, cmaps)
    ctx.record(style_encoder=style_enc_name, dictionary_rows=d.size, semantic=p.semantic,
               cluster_seconds=[round(t["cluster_s"], 4) for t in timings])


def _save_cluster_maps(folder, sources, cmaps) -> None:
    """Colour-coded cluster maps, one PNG per reference, for inspection."""
    import cv2
    import numpy as np

    palette = (np.random.default_rng(0).integers(0, 255, (256, 3))).astype(np.uint8)
    for i, cmap in enumerate(cmaps):
        cv2.imwrite(str(folder / f"clusters_{i:02d}.png"), palette[cmap % 256][..., ::-1])
