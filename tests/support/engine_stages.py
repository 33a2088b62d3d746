"""Small stage types used by the engine tests (a plugin module: the tests copy
it next to their pipeline files). Deterministic and quick; ``sleep`` lets a
test kill a run in the middle of a task."""

from __future__ import annotations

import json
import time

from fpgs_flow.engine import StageContext, StageParams, stage


class SourceParams(StageParams):
    blocks: int = 3
    base: int = 1


@stage("t_source", version="1", params=SourceParams, outputs=["values.json"], publishes=["block"])
def t_source(ctx: StageContext) -> None:
    """Writes one number per block and publishes the block ids."""
    p = ctx.params
    values = {f"b{i:03d}": p.base + i for i in range(p.blocks)}
    ctx.output("values.json").write_text(json.dumps(values, sort_keys=True))
    ctx.publish_partitions("block", sorted(values))


class BlockParams(StageParams):
    scale: int = 2
    sleep: float = 0.0
    steps: int = 1


@stage("t_block", version="1", params=BlockParams, inputs=["source"], outputs=["result.json"], partitioning=("block", "none"))
def t_block(ctx: StageContext) -> None:
    """Scales its block's number; writes partial files as it goes."""
    p = ctx.params
    values = json.loads((ctx.inputs["source"] / "values.json").read_text())
    block = ctx.partition.get("block", "b000")
    out = ctx.output("result.json")
    for step in range(p.steps):
        (ctx.out_dir / f"step{step}.txt").write_text(str(step))
        ctx.progress((step + 1) / p.steps, f"step {step + 1}/{p.steps}")
        time.sleep(p.sleep)
    out.write_text(json.dumps({"block": block, "value": values[block] * p.scale}))


@stage("t_merge", version="1", inputs=["blocks"], outputs=["total.json"])
def t_merge(ctx: StageContext) -> None:
    """Sums the block results."""
    parts = ctx.inputs["blocks"]
    total = sum(json.loads((path / "result.json").read_text())["value"] for path in parts.values())
    ctx.output("total.json").write_text(json.dumps({"total": total, "parts": sorted(parts)}))


@stage("t_style", version="1", inputs=["total"], outputs=["styled.json"], partitioning=("style",))
def t_style(ctx: StageContext) -> None:
    """Combines the merged total with the size of the style's files."""
    total = json.loads((ctx.inputs["total"] / "total.json").read_text())["total"]
    size = sum(p.stat().st_size for p in ctx.partition_files["style"])
    ctx.output("styled.json").write_text(json.dumps({"style": ctx.partition["style"], "v": total + size}))


class ThreadsParams(StageParams):
    flaky_marker: str = ""  # a file: the first attempt creates it and fails


@stage("t_threads", version="1", params=ThreadsParams, outputs=["threads.json"])
def t_threads(ctx: StageContext) -> None:
    """Records the torch thread count it was given; optionally fails once."""
    from pathlib import Path

    import torch

    marker = ctx.params.flaky_marker
    if marker and not Path(marker).exists():
        Path(marker).write_text("attempted")
        raise RuntimeError("transient failure")
    ctx.output("threads.json").write_text(json.dumps({"torch": torch.get_num_threads(), "ctx": ctx.num_threads}))
