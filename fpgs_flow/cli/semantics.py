"""Command-line commands of the semantics area (registered on the main app):
``features-info`` (what a feature store holds) and ``semantic-view`` (PCA
picture and reference-patch similarity heatmap of a lifted scene)."""

from __future__ import annotations

from pathlib import Path
from typing import NoReturn, Optional

import typer

from .error_boundary import USER_ERRORS, fail, report_error

from .outputs import OVERWRITE, check_entries


def _fail(msg: str) -> NoReturn:
    fail(msg, code=1)


def features_info_cmd(path: Path = typer.Argument(..., help="feature store (features.zarr or its folder)")) -> None:
    """Print the encoder, size and frame counts of a feature store."""
    import json

    from fpgs_flow.semantics.features import FeatureStore

    try:
        fs = FeatureStore.open(path)
    except USER_ERRORS as exc:
        report_error(exc, code=1)
    splits = {s: fs.splits.count(s) for s in sorted(set(fs.splits))}
    typer.echo(json.dumps({"encoder": fs.encoder, "frames": len(fs), "splits": splits,
                           "height": fs.height, "width": fs.width, "dim": fs.dim, "guided": fs.attrs.get("guided")},
                          indent=2))


def semantic_view_cmd(
    scene: Path = typer.Option(..., "--scene", help="Gaussian store with latents (output of the lift stage)"),
    autoencoder: Path = typer.Option(..., "--autoencoder", help="autoencoder.pt (or its folder)"),
    manifest: Path = typer.Option(..., "--manifest", help="ingest manifest folder (frames.parquet)"),
    frame: Optional[str] = typer.Option(None, "--frame", help="frame id to render from (default: first test frame)"),
    features: Optional[Path] = typer.Option(None, "--features", help="feature store to take the reference patch from"),
    query_frame: Optional[str] = typer.Option(None, "--query-frame", help="frame of --features holding the reference patch"),
    x: float = typer.Option(0.5, "--x", min=0.0, max=1.0, help="reference patch position, fraction of the width"),
    y: float = typer.Option(0.5, "--y", min=0.0, max=1.0, help="reference patch position, fraction of the height"),
    scale: float = typer.Option(1.0, "--scale", min=1e-3, max=4.0, help="render resolution scale"),
    out: Path = typer.Option(..., "--out", help="folder for rgb.png, pca.png (and similarity.png)"),
    overwrite: bool = OVERWRITE,
) -> None:
    """Render the lifted semantic field: PCA colours, and a similarity heatmap to a reference patch."""
    import torch

    from fpgs_flow.gaussians.camera import Camera
    from fpgs_flow.gaussians.store import GaussianStore
    from fpgs_flow.gaussians.tensors import GaussianTensors
    from fpgs_flow.semantics import debug
    from fpgs_flow.semantics.autoencoder import load_autoencoder
    from fpgs_flow.semantics.features import FeatureStore, read_manifest_frames

    check_entries(out, ["rgb.png", "pca.png", *(["similarity.png"] if features is not None else [])], overwrite)
    try:
        store = GaussianStore.open(scene)
        if "latents" not in store.fields:
            _fail(f"{scene}: the store has no latents (run the lift stage first)")
        g = GaussianTensors.from_store(store)
        model = load_autoencoder(autoencoder)
        rows = [f.row for f in read_manifest_frames(manifest)]
        fs = FeatureStore.open(features) if features is not None else None
    except USER_ERRORS as exc:
        report_error(exc, code=1)
    pick = next((r for r in rows if r["frame_id"] == frame), None) if frame else \
        next((r for r in rows if r.get("split") == "test"), rows[0] if rows else None)
    if pick is None:
        _fail(f"frame {frame!r} is not in {manifest}")
    cam = Camera.from_row(pick)
    cam = cam.scaled(scale) if scale != 1.0 else cam
    lat = g.latents
    out.mkdir(parents=True, exist_ok=True)
    rgb = debug.render_rgb(g, cam)
    debug.write_png(out / "rgb.png", rgb)
    debug.write_png(out / "pca.png", debug.render_pca(g, lat, cam, torch.sigmoid(g.opacity_logits)))
    typer.echo(f"wrote {out / 'rgb.png'} and {out / 'pca.png'} from {pick['frame_id']}")
    if fs is not None:
        qf = query_frame or str(pick["frame_id"])
        try:
            query = debug.reference_patch_feature(fs.read(fs.index_of(qf)), x, y)
        except USER_ERRORS as exc:
            report_error(exc, code=1)
        sim = debug.gaussian_similarity(lat, model.decode, query)
        debug.write_png(out / "similarity.png", debug.render_similarity(g, sim, cam, rgb=rgb))
        typer.echo(f"wrote {out / 'similarity.png'} (reference patch of {qf} at x={x}, y={y})")


def register(app: typer.Typer) -> None:
    """Add this area's commands to the main `fpgs-flow` app."""
    app.command("features-info")(features_info_cmd)
    app.command("semantic-view")(semantic_view_cmd)
