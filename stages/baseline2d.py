"""Stage ``baseline2d``: the 2D per-frame stylisation of the original
renders, per style (the baseline the evaluation compares the 3D one with)."""

from __future__ import annotations

from pathlib import Path
from typing import Literal

from pydantic import Field

from fpgs_flow.engine import Input, StageContext, StageError, StageParams, stage
from fpgs_flow.params import config_from, float_field, shared
from fpgs_flow.semantics.encoders import EncoderConfig
from fpgs_flow.style.options import StylizeOptions

from ._kinds import context_dataset_root, write_json
from ._weights import style_net_weights
from .evaluate import rebased_info, scene_autoencoder


class Baseline2DParams(StageParams):
    #: per-pixel semantics: rendered AE-decoded latents of the original scene,
    #: the semantic encoder run on each image, or none (global AdaIN)
    semantics: Literal["rendered", "image", "none"] = "rendered"
    encoder: EncoderConfig = Field(default_factory=EncoderConfig)
    #: the transfer's knobs, as the 3D stylisation's (set both the same for a fair comparison)
    iterations: int = shared(StylizeOptions, "iterations")
    temperature: float = shared(StylizeOptions, "temperature")
    attention: Literal["dot", "cosine"] = shared(StylizeOptions, "attention")
    eps: float = shared(StylizeOptions, "eps")
    content_stats: Literal["global", "matched"] = shared(StylizeOptions, "content_stats")
    #: pixels with at least this alpha define a frame's content statistics
    alpha_min: float = float_field(0.5, ge=0, le=1)
    mlp_vgg: str | None = None
    decoder: str | None = None


@stage(
    "baseline2d",
    version="1",
    params=Baseline2DParams,
    inputs={"views": "views", "dictionary": "style_dictionary", "autoencoder": Input("autoencoder", required=False)},
    outputs={"views": "views", "views.parquet": "file"},
    partitioning=("style", "sequence_style", "chunk_style"),
    external_inputs=style_net_weights,
)
def baseline2d(ctx: StageContext[Baseline2DParams]) -> None:
    """Stylise every original render on its own (the 2D per-frame baseline)."""
    from fpgs_flow.evaluation.views import write_index, write_rgb_png
    from fpgs_flow.style.networks import load_style_nets

    p = ctx.params
    views = ctx.load_one("views")
    dictionary = ctx.load_one("dictionary")
    nets, weights = load_style_nets(p.mlp_vgg, p.decoder)
    semantic = p.semantics != "none" and dictionary.size > 1
    opt = config_from(p, StylizeOptions).model_copy(update={"semantic": semantic})
    decode, encoder = None, None
    if semantic and p.semantics == "rendered":
        ae = scene_autoencoder(ctx)
        if ae is None:
            raise StageError("baseline2d with semantics 'rendered' needs the scene's 'autoencoder' input "
                             "(or semantics: image / none)")
        decode = ae.decode
    elif semantic:
        from fpgs_flow.semantics.encoders import build_encoder

        encoder = build_encoder(p.encoder)
    out = ctx.output("views")
    out.mkdir(parents=True)
    root = views.dataset_root(context_dataset_root(ctx))
    rows = []
    for i, r in enumerate(views.rows):
        styl = _stylize_view(views, r, dictionary, nets, opt, decode, encoder, root, p.alpha_min)
        write_rgb_png(out / f"{r['view_id']}.png", styl)
        rows.append({**r, "image": f"{r['view_id']}.png", "depth": None, "alpha": None, "latents": None,
                     "render_seconds": None})
        ctx.progress((i + 1) / len(views.rows), f"2D baseline {r['view_id']}")
    write_index(rows, ctx.output("views.parquet"))
    write_json(out / "_info.json", {**rebased_info(views, out), "baseline2d": p.model_dump(mode="json"),
                                    "dictionary_rows": dictionary.size, **weights})
    ctx.record(views=len(rows), semantics=p.semantics if semantic else "none",
               style_encoder=dictionary.meta.get("style_encoder"), **weights)


def _stylize_view(views, r, dictionary, nets, opt: StylizeOptions, decode, encoder, root, alpha_min: float):
    """One original render stylised on its own, with its rendered latents
    (``decode``), its image's encoded semantics (``encoder``) or neither."""
    import torch

    from fpgs_flow.evaluation.baseline2d import normalize_rendered_features, stylize_image_2d

    img = views.image(r)
    alpha = views.alpha(r)
    sem = None
    if opt.semantic and decode is not None:
        lat = views.latents(r)
        if lat is None:
            raise StageError(f"{views.folder}: view {r['view_id']} has no rendered latents (render a store with "
                             "semantic latents, or use semantics: image / none)")
        sem = normalize_rendered_features(lat, alpha)
    elif opt.semantic:
        sem = _image_semantics(encoder, img, r, root)
    with torch.no_grad():
        return stylize_image_2d(img, dictionary, nets, semantic_inputs=sem, decode=decode, mask=alpha >= alpha_min,
                                options=opt)


def _image_semantics(encoder, img, row, root):
    """The semantic encoder on one image (dense ``labels`` encoders read the frame's label map)."""
    import numpy as np

    from fpgs_flow.semantics.labels import read_label_map

    h, w = img.shape[:2]
    if getattr(encoder, "dense", False):
        if not row.get("semantic_path") or root is None:
            raise StageError(f"view {row['view_id']}: the {encoder.name} encoder needs a label map, but the view has "
                             "no captured frame label (interpolated trajectory view?); use semantics: rendered")
        return encoder.encode(None, read_label_map(Path(root) / row["semantic_path"]), out_size=(h, w))
    from fpgs_flow.semantics.guided import guided_upsample

    u8 = (np.clip(img, 0, 1) * 255 + 0.5).astype(np.uint8)
    return guided_upsample(encoder.encode(u8, None), u8)
