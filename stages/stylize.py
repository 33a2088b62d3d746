"""Stages ``style_scene_cache`` (scene-only work, once per scene) and
``stylize`` (one style over the scene, partitioned per style)."""

from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING, Literal

from fpgs_flow.engine import StageContext, StageError, StageParams, stage
from fpgs_flow.errors import UserInputError
from fpgs_flow.params import bool_field, float_field, int_field

if TYPE_CHECKING:
    from fpgs_flow.style.scene_cache import SceneCache

#: outputs of ``style_scene_cache``, read back by ``stylize``
CACHE_OUTPUT, TEMPLATE_OUTPUT = "cache", "template.ply"


class StyleSceneCacheParams(StageParams):
    #: PCA rank of the cached semantic features; null = exact (full 384-d).
    rank: int | None = int_field(32, ge=1, le=4096)
    dtype: Literal["float16", "float32"] = "float16"
    sample_rows: int = int_field(262_144, ge=1, le=1_000_000_000)
    opacity_threshold: float = float_field(0.0, ge=0, lt=1)
    mlp_vgg: str | None = None
    decoder: str | None = None
    #: Also write the scene's own .ply once, so every style's .ply is written
    #: by replacing its colour columns (a sequential copy) instead of reading
    #: the whole stylised store back.
    ply_template: bool = bool_field(True)


class StylizeParams(StageParams):
    iterations: int = int_field(2, ge=1, le=1000)
    temperature: float = float_field(100.0, gt=0)
    attention: Literal["dot", "cosine"] = "dot"
    eps: float = float_field(0.01, ge=0)
    opacity_threshold: float = float_field(0.0, ge=0, lt=1)
    zero_sh_rest: bool = bool_field(False)
    semantic: bool = bool_field(True)
    #: AdaIN content statistics: global over the scene (official FPGS) or per
    #: matched dictionary row (see fpgs_flow.style.dense)
    content_stats: Literal["global", "matched"] = "global"
    #: bfloat16 hidden layers: 10-30 % faster on CPUs with AMX or AVX512-BF16,
    #: colours within ~2e-3 on average (fpgs_flow.style.kernel)
    precision: Literal["float32", "bfloat16"] = "float32"
    write_ply: bool = bool_field(True)
    chunk_rows: int | None = int_field(None, ge=1)
    mlp_vgg: str | None = None
    decoder: str | None = None


@stage(
    "style_scene_cache",
    version="2",
    params=StyleSceneCacheParams,
    inputs={"store": True, "autoencoder": False},
    outputs=[CACHE_OUTPUT, TEMPLATE_OUTPUT],
    partitioning=("none", "sequence"),
)
def style_scene_cache(ctx: StageContext) -> None:
    """Decode and project the scene's semantic features once, for all styles."""
    import torch

    from fpgs_flow.gaussians.store import GaussianStore, store_folder
    from fpgs_flow.semantics.autoencoder import autoencoder_file, load_autoencoder
    from fpgs_flow.style.networks import load_style_nets
    from fpgs_flow.style.scene_cache import build_scene_cache

    p: StyleSceneCacheParams = ctx.params  # type: ignore[assignment]
    ae_in = ctx.single_input("autoencoder")
    ae_decode, ae_info = None, None
    try:  # what these loaders raise for a missing or unusable file
        store = GaussianStore.open(store_folder(ctx.single_input("store")), "r")
        nets, weights = load_style_nets(p.mlp_vgg, p.decoder)
        if ae_in is not None:
            ae_file = autoencoder_file(ae_in)
            ae_decode, ae_info = load_autoencoder(ae_file).eval().decode, str(ae_file)
    except (UserInputError, FileNotFoundError) as e:
        raise StageError(str(e)) from None
    if ae_in is not None:
        if store.latent_dim is None:
            raise StageError(f"{store.path}: store has no 'latents' field; lift semantics first or stylise with semantic off")
    with torch.no_grad():
        cache = build_scene_cache(store, ctx.output(CACHE_OUTPUT), nets=nets, ae_decode=ae_decode, rank=p.rank, dtype=p.dtype,
                                  sample_rows=p.sample_rows, opacity_threshold=p.opacity_threshold, progress=ctx.progress,
                                  info={"store": str(store.path), "autoencoder": ae_info})
    if p.ply_template:
        from fpgs_flow.gaussians.ply import export_ply

        ctx.progress(0.99, "scene .ply template")
        export_ply(store, ctx.output(TEMPLATE_OUTPUT))
    else:
        ctx.output(TEMPLATE_OUTPUT).write_bytes(b"")  # declared output; empty when disabled
    ctx.record(semantic=cache.has_semantics, rank=cache.group.attrs.get("rank"),
               explained_variance=cache.group.attrs.get("explained_variance"), **weights)


def _scene_cache(artifact: Path | None) -> tuple[SceneCache | None, Path | None]:
    """The cache and the scene .ply template of a ``style_scene_cache``
    artifact (or of a cache folder given directly); none without the input."""
    from fpgs_flow.style.scene_cache import SceneCache

    if artifact is None:
        return None, None
    folder = artifact / CACHE_OUTPUT if (artifact / CACHE_OUTPUT).is_dir() else artifact
    template = artifact / TEMPLATE_OUTPUT
    return SceneCache.open(folder), template if template.is_file() else None


@stage(
    "stylize",
    version="1",
    params=StylizeParams,
    inputs={"store": True, "dictionary": True, "scene_cache": False},
    outputs=["store", "scene.ply", "report.json"],
    partitioning=("style", "sequence_style"),
)
def stylize(ctx: StageContext) -> None:
    """Restyle every Gaussian of the scene with one style dictionary."""
    import json

    from fpgs_flow.gaussians.store import GaussianStore, store_folder
    from fpgs_flow.style.dictionary import StyleDictionary
    from fpgs_flow.style.networks import load_style_nets
    from fpgs_flow.style.options import StylizeOptions
    from fpgs_flow.style.transfer import stylize_store

    p: StylizeParams = ctx.params  # type: ignore[assignment]
    # the library's errors for bad inputs (missing or unusable store, dictionary,
    # cache or weights; a dictionary that does not fit the scene); anything
    # else is a bug and keeps its traceback
    try:
        store = GaussianStore.open(store_folder(ctx.single_input("store")), "r")
        dictionary = StyleDictionary.load(ctx.single_input("dictionary"))
        cache, template = _scene_cache(ctx.single_input("scene_cache"))
        nets, weights = load_style_nets(p.mlp_vgg, p.decoder)
        opts = StylizeOptions(iterations=p.iterations, temperature=p.temperature, attention=p.attention, eps=p.eps,
                              opacity_threshold=p.opacity_threshold, zero_sh_rest=p.zero_sh_rest, semantic=p.semantic,
                              content_stats=p.content_stats, precision=p.precision)
        _, report = stylize_store(store, ctx.output("store"), dictionary, nets, cache=cache, options=opts,
                                  chunk_rows=p.chunk_rows, ply_path=ctx.output("scene.ply") if p.write_ply else None,
                                  ply_template=template, progress=ctx.progress)
    except (UserInputError, FileNotFoundError) as e:
        raise StageError(str(e)) from None
    if not p.write_ply:
        ctx.output("scene.ply").write_bytes(b"")  # declared output; empty when disabled
    info = {**report.to_dict(), "style_encoder": dictionary.meta.get("style_encoder"), **weights}
    ctx.output("report.json").write_text(json.dumps(info, indent=1))
    if report.warning:
        ctx.progress(1.0, f"warning: {report.warning}")
    ctx.record(**{k: info[k] for k in ("n", "semantic", "dictionary_rows", "seconds", "gaussians_per_s", "used_cached_stats",
                                       "precision", "warning")},
               style_encoder=info["style_encoder"])
