"""Stages ``style_scene_cache`` (scene-only work, once per scene) and
``stylize`` (one style over the scene, partitioned per style)."""

from __future__ import annotations

from pathlib import Path
from typing import Literal

from fpgs_flow.engine import Input, Output, StageContext, StageError, StageParams, stage
from fpgs_flow.params import bool_field, config_from, int_field, shared
from fpgs_flow.recorded_paths import relative_path
from fpgs_flow.style.options import StylizeOptions

from ._weights import style_net_weights

#: outputs of ``style_scene_cache``, read back by ``stylize``
CACHE_OUTPUT, TEMPLATE_OUTPUT = "cache", "template.ply"
#: the stylise report's timings: recorded in _meta.json, left out of report.json
TIMINGS = ("seconds", "pass_seconds", "gaussians_per_s")


class StyleSceneCacheParams(StageParams):
    #: PCA rank of the cached semantic features; null = exact (full 384-d).
    rank: int | None = int_field(32, ge=1, le=4096)
    dtype: Literal["float16", "float32"] = "float16"
    #: the transfer's knob: cached statistics are reused only by a stylize with the same value
    opacity_threshold: float = shared(StylizeOptions, "opacity_threshold")
    mlp_vgg: str | None = None
    decoder: str | None = None
    #: Also write the scene's own .ply once, so every style's .ply is written
    #: by replacing its colour columns (a sequential copy) instead of reading
    #: the whole stylised store back.
    ply_template: bool = bool_field(True)


class StylizeParams(StylizeOptions, StageParams):
    """The transfer's options (:class:`~fpgs_flow.style.options.StylizeOptions`,
    one definition with the CLI and the library) and where it writes."""

    write_ply: bool = bool_field(True)
    chunk_rows: int | None = int_field(None, ge=1)
    mlp_vgg: str | None = None
    decoder: str | None = None


@stage(
    "style_scene_cache",
    version="3",  # 3: no empty template.ply when ply_template is off; sample_rows gone (the library's default)
    params=StyleSceneCacheParams,
    inputs={"store": "gaussians", "autoencoder": Input("autoencoder", required=False)},
    outputs={CACHE_OUTPUT: "scene_cache", TEMPLATE_OUTPUT: Output("ply", optional=True)},
    partitioning=("none", "sequence"),
    external_inputs=style_net_weights,
)
def style_scene_cache(ctx: StageContext[StyleSceneCacheParams]) -> None:
    """Decode and project the scene's semantic features once, for all styles."""
    import torch

    from fpgs_flow.style.networks import load_style_nets
    from fpgs_flow.style.scene_cache import build_scene_cache

    p = ctx.params
    ae = ctx.load_one("autoencoder")  # a handle: nothing read yet
    ae_decode, ae_info = None, None
    store = ctx.load_one("store")
    nets, weights = load_style_nets(p.mlp_vgg, p.decoder)
    if ae is not None:  # recorded relative to the cache folder, like the store (portable workspaces)
        ae_decode, ae_info = ae.model().decode, relative_path(ae.file, ctx.output(CACHE_OUTPUT))
    if ae is not None:
        if store.latent_dim is None:
            raise StageError(f"{store.path}: store has no 'latents' field; lift semantics first or stylise with semantic off")
    with torch.no_grad():
        cache = build_scene_cache(store, ctx.output(CACHE_OUTPUT), nets=nets, ae_decode=ae_decode, rank=p.rank, dtype=p.dtype,
                                  opacity_threshold=p.opacity_threshold, progress=ctx.progress,
                                  info={"store": relative_path(store.path, ctx.output(CACHE_OUTPUT)), "autoencoder": ae_info})
    if p.ply_template:  # an optional output: absent when disabled
        from fpgs_flow.gaussians.ply import export_ply

        ctx.progress(0.99, "scene .ply template")
        export_ply(store, ctx.output(TEMPLATE_OUTPUT))
    ctx.record(semantic=cache.has_semantics, rank=cache.group.attrs.get("rank"),
               explained_variance=cache.group.attrs.get("explained_variance"), **weights)


def _template(ctx: StageContext) -> Path | None:
    """The scene .ply template beside the scene cache, when the input is a
    ``style_scene_cache`` artifact that has one."""
    template = ctx.single_input("scene_cache", "ply") if ctx.provides("scene_cache", "ply") else None
    return template if template is not None and template.is_file() else None


@stage(
    "stylize",
    version="2",  # 2: no empty scene.ply when write_ply is off
    params=StylizeParams,
    inputs={"store": "gaussians", "dictionary": "style_dictionary", "scene_cache": Input("scene_cache", required=False)},
    outputs={"store": "gaussians", "scene.ply": Output("ply", optional=True), "report.json": "json"},
    partitioning=("style", "sequence_style"),
    external_inputs=style_net_weights,
)
def stylize(ctx: StageContext[StylizeParams]) -> None:
    """Restyle every Gaussian of the scene with one style dictionary."""

    from fpgs_flow.style.networks import load_style_nets
    from fpgs_flow.style.transfer import stylize_store

    p = ctx.params
    store = ctx.load_one("store")
    dictionary = ctx.load_one("dictionary")
    cache, template = ctx.load_one("scene_cache"), _template(ctx)
    nets, weights = load_style_nets(p.mlp_vgg, p.decoder)
    opts = config_from(p, StylizeOptions)
    _, report = stylize_store(store, ctx.output("store"), dictionary, nets, cache=cache, options=opts,
                              chunk_rows=p.chunk_rows, ply_path=ctx.output("scene.ply") if p.write_ply else None,
                              ply_template=template, progress=ctx.progress)
    info = {**report.to_dict(), "style_encoder": dictionary.meta.get("style_encoder"), **weights}
    # the timings are the record's (_meta.json): the artifact holds only what its key determines
    ctx.save("report.json", {k: v for k, v in info.items() if k not in TIMINGS})
    if report.warning:
        ctx.progress(1.0, f"warning: {report.warning}")
    ctx.record(**{k: info[k] for k in ("n", "semantic", "dictionary_rows", "seconds", "pass_seconds", "gaussians_per_s",
                                       "used_cached_stats", "precision", "warning")},
               style_encoder=info["style_encoder"])
