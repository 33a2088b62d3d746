"""Shared test setup (moved from the test modules that first needed it)."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

HERE = Path(__file__).parent
REPO = HERE.parents[1]


def source_and_blocks(blocks: int, block_params: str) -> str:
    """The first two stages of the engine_stages.py pipelines: a source of
    ``blocks`` blocks and one t_block task per block (``block_params``: the
    insides of its params)."""
    return f"""\
  - name: source
    uses: t_source
    params: {{blocks: {blocks}}}
  - name: blocks
    uses: t_block
    inputs: {{source: source}}
    params: {{{block_params}}}
"""


PIPELINE = """\
workspace: ws
plugins: [engine_stages]
styles: styles
stages:
{blocks}\
  - name: merge
    uses: t_merge
    inputs: {{blocks: blocks}}
  - name: styled
    uses: t_style
    inputs: {{total: merge}}
"""


def make_pipeline(folder: Path, blocks: int = 3, scale: int = 2, steps: int = 1, sleep: float = 0.0) -> Path:
    folder.mkdir(parents=True, exist_ok=True)
    shutil.copy(HERE / "engine_stages.py", folder / "engine_stages.py")
    styles = folder / "styles"
    styles.mkdir(exist_ok=True)
    (styles / "red.png").write_bytes(b"red-image")
    (styles / "blue.png").write_bytes(b"blue-image-data")
    path = folder / "pipeline.yaml"
    stages = source_and_blocks(blocks, f"scale: {scale}, steps: {steps}, sleep: {sleep}")
    path.write_text(PIPELINE.format(blocks=stages))
    return path


def make_extended_pipeline(folder: Path, module: str, source: str, stages_yaml: str) -> Path:
    """The tiny pipeline plus a plugin module of the caller's and its stages."""
    path = make_pipeline(folder)
    (folder / f"{module}.py").write_text(source)
    text = path.read_text().replace("plugins: [engine_stages]", f"plugins: [engine_stages, {module}]")
    path.write_text(text + stages_yaml)
    return path


def executed(res) -> list[str]:
    return sorted(res.ids("executed"))


def artifact_digests(ws: Path) -> dict[str, str]:
    out = {}
    for meta in sorted((ws / "artifacts").glob("*/*/*/_meta.json")):
        m = json.loads(meta.read_text())
        out[f"{m['stage']}[{meta.parent.parent.name}]"] = (m["key"], m["outputs_digest"])
    return out
