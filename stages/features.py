"""Stage ``features``: per-frame semantic feature maps of the training images
(DINO ViT-S/8, DINOv2 ViT-S/14 or label-map embeddings) in a zarr store."""

from __future__ import annotations

from pathlib import Path

from fpgs_flow.engine import StageContext, StageError, StageParams, stage
from fpgs_flow.params import bool_field, float_field, int_field
from fpgs_flow.semantics.encoders import EncoderConfig

from ._kinds import context_dataset_root
from ._weights import encoder_weights


class FeaturesParams(StageParams):
    encoder: EncoderConfig = EncoderConfig()
    #: Which frames.parquet splits to encode (the autoencoder holds out "test").
    splits: list[str] = ["train", "test"]
    #: Longer side of the stored maps (pixels); FPGS filters at 448.
    max_side: int = int_field(448, ge=1, le=16384)
    #: None: guided-filter token-grid encoders, not the (exact) labels encoder.
    guided: bool | None = bool_field(None)
    guided_radius: int = int_field(30, ge=1, le=1024)
    guided_eps: float = float_field(1e-3, gt=0)


def _weights(params, dataset, partition) -> dict[str, Path | None]:
    return encoder_weights(params)


@stage("features", version="3", params=FeaturesParams, inputs={"manifest": "manifest"},
       outputs={"features.zarr": "features", "report.json": "json"}, partitioning=("none", "sequence"), external_inputs=_weights)
def features(ctx: StageContext[FeaturesParams]) -> None:
    """Encode every selected frame, guided-filter to image resolution, store float16 per frame."""
    import time

    from fpgs_flow.semantics.encoders import build_encoder
    from fpgs_flow.semantics.features import extract_features, read_manifest_frames

    p = ctx.params
    frames = read_manifest_frames(ctx.path("manifest"), splits=p.splits, sequence=ctx.partition.get("sequence"),
                                  dataset_root=context_dataset_root(ctx))
    enc = build_encoder(p.encoder)
    if not frames:
        raise StageError(f"features: no frames in splits {p.splits} (partition {dict(ctx.partition) or 'none'})")
    t0 = time.perf_counter()
    store = extract_features(enc, frames, ctx.output("features.zarr"), max_side=p.max_side, guided=p.guided,
                             radius=p.guided_radius, eps=p.guided_eps, progress=ctx.progress)
    report = {"encoder": enc.info(), "frames": len(store), "height": store.height, "width": store.width,
              "dim": store.dim, "guided": store.attrs["guided"]}
    ctx.save("report.json", report, indent=2)
    ctx.record(encoder=enc.info()["encoder"], weights_sha256=enc.info().get("weights_sha256"), frames=len(store),
               seconds=round(time.perf_counter() - t0, 3))
