"""Command-line commands of the style area (registered on the main app)."""

from __future__ import annotations

from pathlib import Path
from typing import NoReturn

import typer

from fpgs_flow.style.options import StylizeOptions

from .error_boundary import USER_ERRORS, fail, report_error
from .modeloptions import model_option, validated
from .outputs import OVERWRITE, check_entries, check_files, check_folder, has_json

#: what an earlier run of these commands left (replaced without --overwrite)
_OUR_DICTIONARY = has_json("dictionary.json", "schema_version")
_OUR_SCENE_CACHE = has_json("zarr.json", "zarr_format")


def _check_style_out(out: Path, overwrite: bool, files: list[str]) -> None:
    from fpgs_flow.gaussians.store import is_gaussian_store

    check_entries(out, files, overwrite)
    check_entries(out, ["store"], overwrite, is_gaussian_store)
    check_entries(out, ["dictionary"], overwrite, _OUR_DICTIONARY)


def register(app: typer.Typer) -> None:
    """Add this area's commands to the main `fpgs-flow` app."""
    app.command("stylize")(stylize_cmd)
    app.command("train-decoder")(train_decoder_cmd)
    app.command("scribble")(scribble_cmd)


def _fail(msg: str) -> NoReturn:
    fail(msg, code=2)


def stylize_cmd(
    scene: Path = typer.Option(..., "--scene", help="Gaussian store (zarr folder)"),
    style: list[Path] = typer.Option(..., "--style", help="reference image; repeat for several references"),
    out: Path = typer.Option(..., "--out", help="output folder (store/, scene.ply, dictionary/, report.json)"),
    iterations: int = model_option(StylizeOptions, "iterations"),
    temperature: float = model_option(StylizeOptions, "temperature"),
    clusters: int = typer.Option(10, "--clusters", min=1, max=100_000),
    semantic: str = typer.Option("on", "--semantic", help="on | off (global AdaIN ablation)"),
    autoencoder: Path | None = typer.Option(None, "--autoencoder", help="the scene's semantic AE (needed for semantic on)"),
    encoder: str = typer.Option("dino_vits8", "--encoder", help="semantic encoder of the references: dino_vits8 | dinov2_vits14 | labels"),
    cache: Path | None = typer.Option(None, "--cache", help="scene cache folder, reused when present (default OUT/scene_cache)"),
    rank: int = typer.Option(32, "--rank", min=0, max=4096, help="PCA rank of cached semantic features (0 = exact)"),
    cnn_vgg: Path | None = typer.Option(None, "--cnn-vgg", help="CNN VGG19 weights for references (else MLP VGGNet per pixel)"),
    precision: str = model_option(StylizeOptions, "precision"),
    overwrite: bool = OVERWRITE,
) -> None:
    """Restyle a Gaussian scene feed-forward from reference photos."""
    import json
    import typing

    import torch

    from fpgs_flow.gaussians.store import GaussianStore
    from fpgs_flow.semantics.encoders import EncoderConfig, EncoderName, build_encoder
    from fpgs_flow.style.networks import dictionary_from_files, load_style_nets, reference_encoder
    from fpgs_flow.style.scene_cache import SceneCache, build_scene_cache
    from fpgs_flow.style.transfer import stylize_store

    if semantic not in ("on", "off"):
        _fail(f"--semantic must be on or off, got {semantic!r}")
    use_sem = semantic == "on"
    precisions = typing.get_args(StylizeOptions.model_fields["precision"].annotation)
    if precision not in precisions:
        _fail(f"--precision must be {' or '.join(precisions)}, got {precision!r}")
    options = validated(StylizeOptions, iterations=iterations, temperature=temperature, semantic=use_sem,
                        precision=precision)
    encoders = typing.get_args(EncoderName)  # checked here: the model's ValidationError is no user error
    if use_sem and encoder not in encoders:
        _fail(f"--encoder must be one of {', '.join(encoders)}, got {encoder!r}")
    _check_style_out(out, overwrite, ["scene.ply", "report.json"])
    # a cache folder without zarr.json would be emptied and rebuilt
    check_folder(cache or out / "scene_cache", overwrite, _OUR_SCENE_CACHE, "a scene cache")
    try:
        store = GaussianStore.open(scene, "r")
        nets, weights = load_style_nets()
        ref_enc, ref_name = reference_encoder(nets, str(cnn_vgg) if cnn_vgg else None)
        sem = build_encoder(EncoderConfig(name=encoder)) if use_sem else None  # type: ignore[arg-type]
        dictionary, _, timings = dictionary_from_files(list(style), sem, ref_enc, clusters=clusters)
        dictionary.meta.update({"style_encoder": ref_name})
        dictionary.save(out / "dictionary")
        cache_dir = cache or out / "scene_cache"
        sc = None
        if use_sem:
            if (cache_dir / "zarr.json").is_file():
                sc = SceneCache.open(cache_dir)
            else:
                if autoencoder is None:
                    _fail("--semantic on needs --autoencoder (the scene's semantic AE) or an existing --cache")
                if store.latent_dim is None:
                    _fail(f"{scene}: store has no latents; use --semantic off")
                from fpgs_flow.semantics.autoencoder import load_autoencoder

                ae = load_autoencoder(autoencoder).eval()
                with torch.no_grad():
                    sc = build_scene_cache(store, cache_dir, nets=nets, ae_decode=ae.decode, rank=rank or None)
        with torch.no_grad():
            _, report = stylize_store(store, out / "store", dictionary, nets, cache=sc,
                                      options=options, ply_path=out / "scene.ply")
    except USER_ERRORS as e:
        report_error(e, code=2, path=out)
    info = {**report.to_dict(), "style_encoder": ref_name, "cluster_seconds": [t["cluster_s"] for t in timings], **weights}
    (out / "report.json").write_text(json.dumps(info, indent=1))
    if report.warning:
        typer.echo(f"warning: {report.warning}", err=True)
    typer.echo(f"stylised {report.n} Gaussians with {dictionary.size} style codes in {report.seconds:.1f} s -> {out / 'scene.ply'}")


def train_decoder_cmd(
    content: Path = typer.Option(..., "--content", help="folder of content images"),
    style: Path = typer.Option(..., "--style", help="folder of style images"),
    out: Path = typer.Option(..., "--out", help="decoder file to write"),
    iterations: int = typer.Option(1000, "--iterations", min=1, max=10_000_000),
    lr: float = typer.Option(1e-4, "--lr", min=1e-12, max=10.0),
    batch_size: int = typer.Option(8, "--batch-size", min=1, max=4096),
    crop: int = typer.Option(128, "--crop", min=16, max=8192),
    style_weight: float = typer.Option(10.0, "--style-weight", min=0.0, max=1e6),
    encoder: str = typer.Option("auto", "--encoder", help="cnn | mlp | auto (cnn when VGG19 weights are found)"),
    cnn_vgg: Path | None = typer.Option(None, "--cnn-vgg"),
    mlp_vgg: Path | None = typer.Option(None, "--mlp-vgg"),
    seed: int = typer.Option(0, "--seed", min=0, max=2**32 - 1),
    overwrite: bool = OVERWRITE,
) -> None:
    """Train a colour decoder D_VGG with AdaIN content + style losses."""
    import torch

    from fpgs_flow.style.decoder import save_decoder, train_decoder
    from fpgs_flow.style.networks import list_images, read_rgb
    from fpgs_flow.style.vgg import CNNVGGRelu21, MLPVGG
    from fpgs_flow.style.weights import WeightsNotFoundError, resolve_weight

    if encoder not in ("cnn", "mlp", "auto"):
        _fail(f"--encoder must be cnn, mlp or auto, got {encoder!r}")
    check_files([out], overwrite)
    try:
        to_t = lambda p: torch.from_numpy(read_rgb(p, 512)).permute(2, 0, 1).float() / 255.0  # noqa: E731
        c_imgs = [to_t(p) for p in list_images(content)]
        s_imgs = [to_t(p) for p in list_images(style)]
        enc_name = encoder
        if encoder in ("cnn", "auto"):
            try:
                cnn = CNNVGGRelu21.from_file(resolve_weight("vgg_normalised", cnn_vgg, allow_download=False)).eval()
                enc, enc_name = cnn.forward_layers, "cnn"
            except WeightsNotFoundError:
                if encoder == "cnn":
                    raise
                enc_name = "mlp"
        if enc_name == "mlp":
            mlp = MLPVGG.from_file(resolve_weight("mlp_vgg", mlp_vgg)).eval()
            enc = lambda x: [m.permute(0, 3, 1, 2) for m in mlp.forward_layers(x.permute(0, 2, 3, 1))]  # noqa: E731
        for p_ in (*([cnn] if enc_name == "cnn" else []), *([mlp] if enc_name == "mlp" else [])):
            p_.requires_grad_(False)
        dec, hist = train_decoder(enc, c_imgs, s_imgs, iterations=iterations, lr=lr, batch_size=batch_size, crop=crop,
                                  style_weight=style_weight, seed=seed)
    except USER_ERRORS as e:
        report_error(e, code=2, path=out)
    save_decoder(dec, out, encoder=enc_name, iterations=iterations, final_loss=hist[-1])
    typer.echo(f"trained D_VGG ({enc_name} encoder) for {iterations} iterations: loss {hist[0]:.4f} -> {hist[-1]:.4f}; wrote {out}")


def scribble_cmd(
    scene: Path = typer.Option(..., "--scene", help="Gaussian store with semantic latents (the lift stage's output)"),
    manifest: Path = typer.Option(..., "--manifest", help="ingest manifest folder holding the view's camera"),
    view: str = typer.Option(..., "--view", help="frame id (or index) of the camera to paint over"),
    autoencoder: Path = typer.Option(..., "--autoencoder", help="the scene's semantic autoencoder"),
    scribble: Path | None = typer.Option(None, "--scribble", help="the painted view; omit it to write the view to paint on"),
    out: Path = typer.Option(..., "--out", help="output folder"),
    clusters: int = typer.Option(10, "--clusters", min=1, max=100_000),
    iterations: int = model_option(StylizeOptions, "iterations"),
    temperature: float = model_option(StylizeOptions, "temperature"),
    overwrite: bool = OVERWRITE,
) -> None:
    """Stylise the scene with colours painted over one of its rendered views (FPGS appendix A). Without --scribble, writes OUT/view.png to paint on."""
    import json

    import cv2
    import numpy as np
    import torch

    from fpgs_flow.gaussians.store import GaussianStore

    from fpgs_flow.gaussians.tensors import GaussianTensors
    from fpgs_flow.semantics.autoencoder import load_autoencoder
    from fpgs_flow.style.networks import load_style_nets, reference_encoder
    from fpgs_flow.style.scribble import load_camera, render_view_features, scribble_dictionary
    from fpgs_flow.style.scene_cache import build_scene_cache
    from fpgs_flow.style.transfer import stylize_store

    options = validated(StylizeOptions, iterations=iterations, temperature=temperature)
    if scribble is None:
        check_entries(out, ["view.png"], overwrite)
    else:  # the scene cache is rebuilt: only one an earlier run left is replaced
        _check_style_out(out, overwrite, ["clusters.png", "scene.ply", "report.json"])
        check_entries(out, ["scene_cache"], overwrite, _OUR_SCENE_CACHE)
    try:
        out.mkdir(parents=True, exist_ok=True)
        store = GaussianStore.open(scene, "r")
        camera = load_camera(manifest, view)
        ae = load_autoencoder(autoencoder).eval()
        rgb, feats, mask = render_view_features(GaussianTensors.from_store(store), camera, ae.decode)
        if scribble is None:
            cv2.imwrite(str(out / "view.png"), rgb[..., ::-1])
            typer.echo(f"wrote {out / 'view.png'} ({rgb.shape[1]}x{rgb.shape[0]}): paint over it, then pass it as --scribble")
            return
        img = cv2.imread(str(scribble), cv2.IMREAD_COLOR)
        if img is None:
            _fail(f"{scribble}: not a readable image")
        nets, weights = load_style_nets()
        ref_enc, _ = reference_encoder(nets, None)
        dictionary, cmap = scribble_dictionary(np.ascontiguousarray(img[..., ::-1]), feats, mask, ref_enc, clusters=clusters)
        dictionary.save(out / "dictionary")
        cv2.imwrite(str(out / "clusters.png"), (cmap * (255 // max(1, int(cmap.max())))).astype(np.uint8))
        with torch.no_grad():
            cache = build_scene_cache(store, out / "scene_cache", nets=nets, ae_decode=ae.decode, rank=None)
            _, report = stylize_store(store, out / "store", dictionary, nets, cache=cache,
                                      options=options,
                                      ply_path=out / "scene.ply")
    except USER_ERRORS as e:
        report_error(e, code=2, path=out)
    (out / "report.json").write_text(json.dumps({**report.to_dict(), "view": view, **weights}, indent=1))
    typer.echo(f"stylised {report.n} Gaussians from the scribble ({dictionary.size} regions) -> {out / 'scene.ply'}")
