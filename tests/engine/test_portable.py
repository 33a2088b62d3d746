"""Portable workspaces (issue 20, item 3): no artifact records an absolute
path of the machine that wrote it, so a project copied or moved elsewhere
(or a workspace mounted at another path) is reused as it is."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import pytest
from typer.testing import CliRunner

from fpgs_flow.data.manifest import IngestResult, load_manifest, write_manifest
from fpgs_flow.errors import UserInputError
from fpgs_flow.recorded_paths import rebased, relative_path, resolve_recorded
from fpgs_flow.samples.city_pipelines import (
    LABEL_FEATURES,
    SUNSET,
    city_manifest,
    pipeline_head,
)

WEIGHTS = Path(__file__).resolve().parents[3] / "shared" / "weights"

# every stage type that records a path, on the tiny city, kept quick
PIPELINE = pipeline_head(extra=SUNSET) + LABEL_FEATURES + """\
  - name: reconstruct
    uses: reconstruct
    inputs: {manifest: ingest.manifest}
    params: {iterations: 10, densify_from: 5, densify_every: 5, densify_until: 8, sh_degree: 0, sky_points: 50}
  - name: render
    uses: render
    inputs: {store: reconstruct.store, manifest: ingest.manifest}
    params: {trajectory_runs: 0, render_latents: false}
  - name: scene_cache
    uses: style_scene_cache
    inputs: {store: reconstruct.store}
  - name: dictionary
    uses: style_dictionary
    partition: style
    params: {semantic: false, clusters: 2}
  - name: stylize
    uses: stylize
    partition: style
    inputs: {store: reconstruct.store, dictionary: dictionary, scene_cache: scene_cache}
    params: {semantic: false, iterations: 1}
  - name: render_stylized
    uses: render
    partition: style
    inputs: {store: stylize.store, manifest: ingest.manifest}
    params: {trajectory_runs: 0, render_latents: false}
  - name: evaluate
    uses: evaluate
    partition: style
    inputs: {original: render, stylized: render_stylized}
  - name: report
    uses: report
    inputs: {evaluation: evaluate, original: render, stylized: render_stylized}
"""


def _cli(*args: str):
    from fpgs_flow.cli.app import app

    return CliRunner().invoke(app, list(args))


@pytest.fixture(scope="module")
def project(tmp_path_factory, tiny_city):
    """A fully run project folder: pipeline, dataset manifest and dataset inside."""
    if not WEIGHTS.is_dir():
        pytest.skip("needs ../shared/weights (the style networks)")
    mp = pytest.MonkeyPatch()
    mp.setenv("FPGS_FLOW_WEIGHTS", str(WEIGHTS))
    folder = tmp_path_factory.mktemp("portable") / "proj"
    shutil.copytree(tiny_city, folder / "ds")
    (folder / "city.yaml").write_text(city_manifest())
    (folder / "pipeline.yaml").write_text(PIPELINE)
    r = _cli("run", str(folder / "pipeline.yaml"), "--no-progress")
    assert r.exit_code == 0, r.output
    yield folder
    mp.undo()


def _holders(workspace: Path, needles: list[str]) -> list[str]:
    hits = []
    for f in sorted((workspace / "artifacts").rglob("*")):
        if f.is_file():
            data = f.read_bytes()
            hits += [f"{f.relative_to(workspace)}: {n}" for n in needles if n.encode() in data]
    return hits


def test_no_artifact_holds_an_absolute_path_of_the_project(project):
    ws = project / "ws"
    files = [f for f in (ws / "artifacts").rglob("*") if f.is_file()]
    assert len(files) > 50  # every stage above wrote its outputs
    needles = sorted({str(project), str(project.resolve()), str(project.parent), str(WEIGHTS), str(WEIGHTS.resolve())})
    assert _holders(ws, needles) == []
    info = json.loads(next(ws.glob("artifacts/ingest/_/*/manifest/dataset.json")).read_text())
    assert info["root"] == "project:ds"  # against the project, as the ingest key names the dataset's files
    assert info["model_dir"] == "project:ds/sparse/0"


def test_moved_project_is_cached_and_force_features_runs(project, tmp_path):
    moved = tmp_path / "elsewhere" / "deeper" / "proj"
    shutil.copytree(project, moved, symlinks=True)
    backup = tmp_path / "orig"
    shutil.move(str(project), backup)  # the original is gone
    try:
        r = _cli("run", str(moved / "pipeline.yaml"), "--no-progress")
        assert r.exit_code == 0, r.output
        assert " 0 executed," in r.output and "0 failed" in r.output, r.output
        r = _cli("run", str(moved / "pipeline.yaml"), "--no-progress", "--force", "features")
        assert r.exit_code == 0, r.output
        assert "executed features[_]" in r.output and "1 executed," in r.output, r.output
    finally:
        shutil.move(str(backup), project)  # the module's other tests use it


def _result(root: Path) -> IngestResult:
    row = {"frame_id": "f0", "sequence": "0", "camera": "c", "frame_index": 0, "timestamp": None,
           "image_path": "images/a.png", "width": 4, "height": 3, "camera_model": "PINHOLE", "fx": 2.0, "fy": 2.0,
           "cx": 2.0, "cy": 1.5, "distortion": [], "cam_to_world": [1.0, 0, 0, 0, 0, 1, 0, 0, 0, 0, 1, 0, 0, 0, 0, 1],
           "split": "train", "semantic_path": None, "depth_path": None}
    return IngestResult(reader="colmap", root=root, frames=[row], sequences=["0"], extra={"model_dir": root / "sparse"})


def test_manifest_root_is_relative_and_falls_back_to_the_pipeline_dataset(tmp_path):
    ds = tmp_path / "data" / "city"
    ds.mkdir(parents=True)
    man = write_manifest(_result(ds), tmp_path / "ws" / "manifest")
    info = json.loads((man / "dataset.json").read_text())
    assert info["root"] == "../../data/city" and info["model_dir"] == "../../data/city/sparse"
    assert load_manifest(man).root == ds.resolve()
    # the manifest moved without its dataset: the pipeline's current root is used
    moved = tmp_path / "a" / "b" / "manifest"
    shutil.copytree(man, moved)
    assert load_manifest(moved, dataset_root=ds).root == ds
    with pytest.raises(UserInputError, match=r"dataset\.json: dataset root '\.\./\.\./data/city' .* does not exist, "
                                             r"nor does the pipeline's dataset root .*nowhere; point the pipeline"):
        load_manifest(moved, dataset_root=tmp_path / "nowhere")
    with pytest.raises(UserInputError, match="does not exist; point"):
        load_manifest(moved)


def test_undistorted_copy_inside_the_artifact_never_falls_back(tmp_path):
    man = tmp_path / "manifest"
    (man / "undistorted").mkdir(parents=True)
    write_manifest(_result(man / "undistorted"), man)
    assert json.loads((man / "dataset.json").read_text())["root"] == "undistorted"
    moved = tmp_path / "copy"
    shutil.copytree(man, moved)
    assert load_manifest(moved, dataset_root=tmp_path).root == (moved / "undistorted").resolve()
    shutil.rmtree(moved / "undistorted")  # a damaged artifact is not silently read from the distorted originals
    with pytest.raises(UserInputError, match="'undistorted'"):
        load_manifest(moved, dataset_root=tmp_path)


def test_old_manifest_with_absolute_root_still_loads(tmp_path):
    ds = tmp_path / "ds"
    ds.mkdir()
    man = write_manifest(_result(ds), tmp_path / "m")
    info = json.loads((man / "dataset.json").read_text())
    info["root"] = str(ds)  # as written before roots were relative
    (man / "dataset.json").write_text(json.dumps(info))
    assert load_manifest(man).root == ds
    gone = tmp_path / "gone"
    info["root"] = str(gone)
    (man / "dataset.json").write_text(json.dumps(info))
    assert load_manifest(man, dataset_root=ds).root == ds  # the case: the old place was removed


def test_manifest_kind_loader_gets_the_context_dataset_root(tmp_path):
    import stages  # noqa: F401  (registers the kinds)
    from fpgs_flow.engine import StageContext
    from fpgs_flow.engine.stage import NoParams

    ds = tmp_path / "ds"
    ds.mkdir()
    man = write_manifest(_result(ds), tmp_path / "x" / "manifest")
    moved = tmp_path / "y" / "z" / "w" / "manifest"
    shutil.copytree(man, moved)
    ctx = StageContext(stage_name="s", params=NoParams(), inputs={"manifest": moved}, out_dir=tmp_path,
                       partition={}, dataset={"root": str(ds)}, input_kinds={"manifest": "manifest"})
    assert ctx.load_one("manifest").root == ds
    ctx.dataset = None
    with pytest.raises(UserInputError, match="does not exist"):
        ctx.load("manifest")


def test_path_helpers(tmp_path):
    assert relative_path(tmp_path / "a" / "b", tmp_path / "c") == "../a/b"
    assert resolve_recorded("../a/b", tmp_path / "c") == (tmp_path / "a" / "b").resolve()
    assert resolve_recorded("/abs/x", tmp_path) == Path("/abs/x")
    assert rebased("../a", tmp_path / "c", tmp_path / "d" / "e") == "../../a"
