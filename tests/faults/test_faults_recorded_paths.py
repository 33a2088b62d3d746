"""Paths an artifact records agree with its key (issue 37, found by the
hostile round). The key names a dataset's files by their place in the
project; the ingest manifest recorded the dataset root relative to its own
folder, so a workspace one folder deeper built other bytes under the same
key, and a moved workspace read whatever sat at the old relative place."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import pytest

from fpgs_flow.engine.config import load_pipeline
from fpgs_flow.engine.execute import run_pipeline
from fpgs_flow.samples.city_pipelines import LABEL_FEATURES, city_manifest, pipeline_head
from support.engine_pipelines import artifact_digests

def pipeline(ws: str) -> str:
    return pipeline_head(ws) + LABEL_FEATURES


def _project(folder: Path, city: Path, ws: str = "ws") -> Path:
    shutil.copytree(city, folder / "city")
    (folder / "city.yaml").write_text(city_manifest("city"))
    (folder / "pipeline.yaml").write_text(pipeline(ws))
    return folder / "pipeline.yaml"


def _manifest_dir(ws: Path) -> Path:
    (found,) = ws.glob("artifacts/ingest/_/*/manifest")
    return found


@pytest.fixture
def built(tmp_path: Path, tiny_city: Path) -> Path:
    path = _project(tmp_path / "a", tiny_city)
    assert run_pipeline(load_pipeline(path)).ok
    return tmp_path / "a"


def test_a_workspace_one_folder_deeper_builds_the_same_bytes_under_the_same_key(built, tmp_path, tiny_city):
    deeper = _project(tmp_path / "b", tiny_city, ws="deeper/ws")
    assert run_pipeline(load_pipeline(deeper)).ok
    a, b = artifact_digests(built / "ws"), artifact_digests(tmp_path / "b" / "deeper" / "ws")
    assert set(a) == set(b)  # the same keys...
    assert a == b  # ...so the same bytes
    info = json.loads((_manifest_dir(built / "ws") / "dataset.json").read_text())
    assert info["root"] == "project:city"  # against the project folder, as the key names the files


def test_a_moved_workspace_never_reads_a_dataset_at_the_old_relative_place(built):
    from fpgs_flow.engine.kinds import get_kind
    from fpgs_flow.engine.stage import StageContext
    from fpgs_flow.recorded_paths import RecordedPaths

    (built / "deeper").mkdir()
    shutil.move(built / "ws", built / "deeper" / "ws")
    path = built / "pipeline.yaml"
    path.write_text(pipeline("deeper/ws"))
    # a decoy where a root recorded relative to the artifact folder now points
    shutil.copytree(built / "city", built / "deeper" / "city")
    plan = run_pipeline(load_pipeline(path), dry_run=True)
    assert not plan.ids("would run")  # same keys: cached
    manifest = _manifest_dir(built / "deeper" / "ws")
    ctx = StageContext(stage_name="features", params=None, inputs={}, out_dir=built / "out", partition={},
                       dataset={"root": str(built / "city")},
                       paths=RecordedPaths(project=built, workspace=built / "deeper" / "ws"))
    m = get_kind("manifest").load_in(manifest, ctx)
    assert m.root == (built / "city").resolve()
    # and a run after the move reads the project's dataset, executing nothing
    res = run_pipeline(load_pipeline(path))
    assert res.ok and not res.ids("executed")


def test_paths_inside_the_workspace_stay_relative_to_the_artifact(tmp_path):
    from fpgs_flow.recorded_paths import RecordedPaths, rebased, resolve_recorded

    ws = tmp_path / "p" / "ws"
    art = ws / "artifacts" / "ingest" / "_" / "k" / "manifest"
    paths = RecordedPaths(project=tmp_path / "p", workspace=ws)
    undistorted = art / "undistorted"
    synth = ws / "artifacts" / "synth" / "_" / "k2" / "dataset"
    outside = tmp_path / "datasets" / "city"
    for p in (undistorted, synth, outside):
        p.mkdir(parents=True)
    assert paths.record(undistorted, art) == "undistorted"
    assert paths.record(synth, art) == "../../../../synth/_/k2/dataset"
    assert paths.record(outside, art) == "project:../datasets/city"
    assert resolve_recorded("project:../datasets/city", art, tmp_path / "p") == outside.resolve()
    assert rebased("project:../datasets/city", art, tmp_path) == "project:../datasets/city"
    assert RecordedPaths().record(outside, art) == "../../../../../../../datasets/city"  # no project: as before


def test_a_path_read_back_through_a_link_records_the_same_bytes(tmp_path):
    """A dataset root published as a link (the sample city's, into its synth
    artifact) is read back by its name, not where the link points: a task
    that records it again writes what a worker with a real folder at that
    name writes, so the artifact does not depend on the link."""
    from fpgs_flow.recorded_paths import RecordedPaths, resolve_recorded

    project = tmp_path / "p"
    ws = project / "workspace" / "run"
    out = ws / "artifacts" / "render" / "_" / "k" / "views"
    real = project / "workspace" / "datasets" / ".samples" / "city" / "dataset"
    for p in (out, real / "images"):
        p.mkdir(parents=True)
    link = project / "workspace" / "datasets" / "city"
    link.symlink_to(real.relative_to(link.parent), target_is_directory=True)
    paths = RecordedPaths(project=project, workspace=ws)
    recorded = paths.record(link, out)
    assert recorded == "project:workspace/datasets/city"
    for base in (out, ws):
        back = resolve_recorded(recorded, base, project)
        assert back == link and (back / "images").is_dir()
        assert paths.record(back, out) == recorded
    # a path relative to its artifact through a link keeps the link too
    assert resolve_recorded("../../../../../../datasets/city/images", out) == link / "images"
