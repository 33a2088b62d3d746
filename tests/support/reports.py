"""Shared test setup (moved from the test modules that first needed it)."""

from __future__ import annotations

import os
import shutil
import subprocess

PLUGIN = '''
import json

from fpgs_flow.engine import StageContext, stage


@stage("t_facts", version="1", inputs=["total"], outputs=["facts.json"], reads_upstream_meta=True)
def t_facts(ctx: StageContext) -> None:
    """Writes the upstream facts it was handed."""
    facts = {tid: {"stage": f["stage"], "seconds": f["seconds"], "host": f["host"], "record": f["record"]}
             for tid, f in ctx.upstream_meta.items()}
    ctx.output("facts.json").write_text(json.dumps(facts, sort_keys=True))


def _views(ctx, tag):
    import pyarrow as pa
    import pyarrow.parquet as pq
    import numpy as np

    from fpgs_flow.evaluation.views import write_rgb_png

    rows = []
    (ctx.out_dir / "views").mkdir()
    for i in range(2):
        name = f"test_{i:04d}.png"
        write_rgb_png(ctx.out_dir / "views" / name, np.full((8, 12, 3), 0.2 + 0.3 * i + 0.1 * len(tag)))
        rows.append({"view_id": f"test_{i:04d}", "kind": "test", "image": name})
    pq.write_table(pa.Table.from_pylist(rows), ctx.output("views.parquet"))
    ctx.record(encoder="tiny-encoder-" + tag)


@stage("t_views", version="1", outputs=["views", "views.parquet"], partitioning=("none", "style"))
def t_views(ctx: StageContext) -> None:
    """A two-view render artifact."""
    _views(ctx, ctx.partition.get("style", "original"))


@stage("t_metrics", version="1", inputs=["stylized"], outputs=["metrics.json"], partitioning=("style",))
def t_metrics(ctx: StageContext) -> None:
    """An evaluation artifact without metrics."""
    ctx.output("metrics.json").write_text(json.dumps({"styles": {ctx.partition["style"]: {}}}))
'''


REPORT_PIPELINE = """\
workspace: ws
plugins: [report_contract_stages]
styles: styles
stages:
  - name: original
    uses: t_views
  - name: stylized
    uses: t_views
    partition: style
  - name: evaluate
    uses: t_metrics
    partition: style
    inputs: {stylized: stylized}
  - name: report
    uses: report
    inputs: {evaluation: evaluate, original: original, stylized: stylized}
"""


CHROMIUM = next((shutil.which(n) for n in ("chromium", "chromium-browser", "google-chrome") if shutil.which(n)), None)


def _chromium(args: list[str], timeout: float = 60) -> subprocess.CompletedProcess:
    cmd = [CHROMIUM, "--headless", "--no-sandbox", "--disable-gpu", "--disable-dev-shm-usage",
           "--allow-file-access-from-files", "--virtual-time-budget=5000", *args]
    env = {**os.environ, "HOME": os.environ.get("HOME", "/tmp")}
    return subprocess.run(cmd, capture_output=True, text=True, timeout=timeout, env=env)
