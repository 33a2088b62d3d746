"""Renders split into parallel tasks by view chunks (``view_chunks: N``) and
joined by ``collect_views`` equal the unchunked render, view for view."""

from __future__ import annotations

import shutil
from pathlib import Path

import pyarrow.parquet as pq
import pytest

from fpgs_flow.engine.config import PipelineError, load_pipeline
from fpgs_flow.engine.execute import run_pipeline
from fpgs_flow.evaluation.views import (
    ViewSpec,
    chunk_label,
    join_chunks,
    views_of_chunk,
)

PLUGIN = '''
from fpgs_flow.engine import StageContext, stage


@stage("vc_scene", version="1", outputs={"store": "gaussians"})
def vc_scene(ctx: StageContext) -> None:
    from fpgs_flow.gaussians.synthetic import random_gaussians

    random_gaussians(3000, sh_degree=1, seed=0, extent=12.0).to_store(ctx.output("store"))
'''

PIPELINE = """\
workspace: ws
dataset: city.yaml
plugins: [vc_stages]
view_chunks: {chunks}
stages:
  - {{name: ingest, uses: ingest}}
  - {{name: scene, uses: vc_scene}}
  - name: render
    uses: render
    inputs: {{store: scene.store, manifest: ingest.manifest}}
    params: &render {{trajectory_runs: 2, trajectory_length: 4}}
  - name: render_chunks
    uses: render
    partition: chunk
    inputs: {{store: scene.store, manifest: ingest.manifest}}
    params: *render
  - name: collected
    uses: collect_views
    inputs: {{views: render_chunks}}
"""


def _project(folder: Path, tiny_city: Path, chunks: int) -> Path:
    if not folder.exists():
        shutil.copytree(tiny_city, folder / "ds")
        (folder / "city.yaml").write_text("name: city\nreader: colmap\nroot: ds\nsequences: ['0']\ntest_every: 8\n")
        (folder / "vc_stages.py").write_text(PLUGIN)
    path = folder / "pipeline.yaml"
    path.write_text(PIPELINE.format(chunks=chunks))
    return path


def _rows(artifact: Path) -> list[dict]:
    return [{k: v for k, v in r.items() if k != "render_seconds"} for r in pq.read_table(artifact / "views.parquet").to_pylist()]


def test_chunks_are_strided_near_equal_and_join_back_in_order():
    views = [ViewSpec(f"v{i}", "test", None) for i in range(10)]
    parts = [views_of_chunk(views, chunk_label(i, 4)) for i in range(4)]
    assert [len(p) for p in parts] == [3, 3, 2, 2] and sorted(sum(parts, []), key=views.index) == views
    # strided: each part spans the capture (its cost per view changes along it), not one stretch of it
    assert [v.view_id for v in parts[1]] == ["v1", "v5", "v9"]
    assert join_chunks(parts) == views
    tiny = [views_of_chunk(views[:2], chunk_label(i, 5)) for i in range(5)]  # more parts than views
    assert join_chunks(tiny) == views[:2] and [len(p) for p in tiny] == [1, 1, 0, 0, 0]
    with pytest.raises(ValueError, match="strided split"):
        join_chunks([parts[2], parts[0]])  # not the parts of one split, in chunk order
    for bad in ("c4of4", "x", "c1of"):
        with pytest.raises(ValueError, match="cIofN"):
            views_of_chunk(views, bad)


@pytest.mark.parametrize("chunks", [3, 16])  # 16: more chunks than views, some empty
def test_collected_chunks_equal_the_unchunked_render(tmp_path_factory, tiny_city, chunks):
    folder = tmp_path_factory.getbasetemp() / "view_chunks"
    res = run_pipeline(load_pipeline(_project(folder, tiny_city, chunks)))
    assert res.ok, res.reasons
    assert len([t for t in res.statuses if t.startswith("render_chunks[")]) == chunks
    whole, joined = res.artifacts["render[_]"], res.artifacts["collected[_]"]
    want, got = _rows(whole), _rows(joined)
    assert len(want) > chunks / 2 and [r["view_id"] for r in got] == [r["view_id"] for r in want]
    assert got == want
    for r in want:
        for col in ("image", "depth", "alpha"):
            assert (joined / "views" / r[col]).read_bytes() == (whole / "views" / r[col]).read_bytes(), (r["view_id"], col)


def test_view_chunks_is_validated_where_it_is_written(tmp_path, tiny_city):
    path = _project(tmp_path / "p", tiny_city, 0)
    with pytest.raises(PipelineError, match=r"pipeline.yaml:4.*view_chunks"):
        load_pipeline(path)
    path.write_text(path.read_text().replace("view_chunks: 0\n", ""))
    with pytest.raises(PipelineError, match="view_chunks"):
        load_pipeline(path)
