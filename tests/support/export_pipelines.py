"""A tiny pipeline for the export stages: a random Gaussian store per
style (red, blue), then one export stage whose output is published."""

from __future__ import annotations

from pathlib import Path

SCENE_PLUGIN = """\
from fpgs_flow.engine import StageParams, stage


class Count(StageParams):
    count: int = 700


@stage("t_export_gaussians", version="1", params=Count, outputs={"store": "gaussians"}, partitioning=("style",))
def t_export_gaussians(ctx):
    from fpgs_flow.gaussians.synthetic import random_gaussians

    seed = sum(map(ord, ctx.partition["style"]))
    random_gaussians(ctx.params.count, seed=seed, extent=5.0).to_store(ctx.output("store"))
"""

PIPELINE = """\
workspace: ws
plugins: [export_scene]
styles: styles
stages:
  - {{name: scene, uses: t_export_gaussians, partition: style, params: {{count: {count}}}}}
  - {export}
publish:
  {publish}
"""

STYLES = ("red", "blue")


def export_project(folder: Path, count: int, export: str, publish: str) -> Path:
    """``folder``'s pipeline.yaml: ``count`` Gaussians per style into the
    stage ``export`` (a flow mapping reading ``scene.store``), ``publish``
    one ``destination: stage.output`` line."""
    (folder / "styles").mkdir(parents=True, exist_ok=True)
    for name in STYLES:
        (folder / "styles" / f"{name}.png").write_bytes(name.encode())
    (folder / "export_scene.py").write_text(SCENE_PLUGIN)
    (folder / "pipeline.yaml").write_text(PIPELINE.format(count=int(count), export=export, publish=publish))
    return folder / "pipeline.yaml"
