"""``fpgs-flow view``: the interactive browser viewer (viser) of a
pipeline's cached results, or of Gaussian stores / .ply files."""

from __future__ import annotations

import time
from pathlib import Path
from typing import Optional

import typer

from fpgs_flow.viewer.budget import DEFAULT_BUDGET, MAX_BUDGET, MIN_BUDGET
from fpgs_flow.viewer.progressive import DEFAULT_FIRST

from .error_boundary import fail, guarded


def view_cmd(
    pipeline: Optional[Path] = typer.Argument(None, help="the pipeline file (default: pipeline.yaml unless --scene)"),
    scene: list[Path] = typer.Option([], "--scene", help="a Gaussian store or .ply to show instead of a pipeline's (repeatable: the first is compared with the others)"),
    manifest: Optional[Path] = typer.Option(None, "--manifest", help="with --scene: an ingest manifest folder whose cameras to show"),
    sequence: Optional[str] = typer.Option(None, "--sequence", help="the sequence of a pipeline partitioned by sequence (default: the first built)"),
    host: str = typer.Option("127.0.0.1", "--host", help="address to listen on (127.0.0.1: this machine only)"),
    port: int = typer.Option(8080, "--port", min=0, max=65535, help="port (the next free one if taken; 0: any free port)"),
    budget: int = typer.Option(DEFAULT_BUDGET, "--budget", min=MIN_BUDGET, max=MAX_BUDGET,
                               help="most Gaussians sent to the browser (the most important by opacity x projected size)"),
    first: int = typer.Option(DEFAULT_FIRST, "--first", min=MIN_BUDGET, max=MAX_BUDGET,
                              help="Gaussians of the first level, drawn within seconds; the rest of the budget follows in larger levels"),
    workspace: Optional[str] = typer.Option(None, "--workspace", help="a folder or object-store URL in place of the pipeline's workspace: (an s3:// one's stores are fetched once)"),
    verbose: bool = typer.Option(False, "--verbose", "-v", help="show tracebacks"),
) -> None:
    """Open the original and stylised scenes in the browser: style switch and A/B, dataset cameras as bookmarks, block boxes, a time slider for 4D."""
    from fpgs_flow.viewer.discover import find_content
    from fpgs_flow.viewer.discover import local_content
    from fpgs_flow.viewer.server import SceneViewer

    if pipeline is not None and scene:
        fail("give a pipeline file or --scene, not both")
    if manifest is not None and not scene:
        fail("--manifest goes with --scene (a pipeline's cameras come from its ingest stage)")

    def start() -> SceneViewer:
        content = local_content(scene, manifest) if scene else find_content(pipeline or Path("pipeline.yaml"), sequence, workspace)
        return SceneViewer(content, host=host, port=port, budget=budget, first=first)

    viewer = guarded(verbose, start)
    total = viewer.total
    typer.echo(f"viewer: {viewer.url}")
    typer.echo(f"  {len(viewer.content.scenes)} scene(s), {total:,} Gaussians: the {min(first, budget, total):,} most "
               f"important first, then up to {min(budget, total):,} as the browser draws; Ctrl-C stops", err=True)
    try:
        while True:
            time.sleep(3600)
    except KeyboardInterrupt:
        viewer.stop()
        typer.echo("viewer stopped", err=True)


def register(app: typer.Typer) -> None:
    app.command("view")(view_cmd)

