"""``fpgs-flow init`` (issue 20, item 4): a data manifest and a pipeline for
the user's own folder, checked by the engine's loader and (slow) run to the
report with no edits."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import pytest
from typer.testing import CliRunner

from fpgs_flow.data.dataset_spec import load_dataset_spec
from fpgs_flow.engine.config import load_pipeline

REPO = Path(__file__).resolve().parents[2]
WEIGHTS = REPO.parent / "shared" / "weights"


def _init(*args: str):
    from fpgs_flow.cli.app import app

    return CliRunner().invoke(app, ["init", *args])


@pytest.fixture()
def capture(tmp_path, tiny_city):
    """A user's folder: a COLMAP capture (with label maps) and a style folder."""
    shutil.copytree(tiny_city, tmp_path / "capture", ignore=shutil.ignore_patterns("styles"))
    shutil.copytree(tiny_city / "styles" / "sunset", tmp_path / "styles" / "sunset")
    return tmp_path


def _stages(pipeline: Path) -> dict:
    p = load_pipeline(pipeline)
    return {s.name: s for s in p.stages}


def test_colmap_with_label_maps_writes_a_loadable_labels_pipeline(capture, monkeypatch):
    monkeypatch.chdir(capture)
    r = _init("--colmap", "capture", "--styles", "styles", "--out", "my_pipeline.yaml")
    assert r.exit_code == 0, r.output
    assert "semantic encoder: labels" in r.output and "1 style(s) (sunset)" in r.output
    spec = load_dataset_spec(capture / "data_manifests" / "my_pipeline.yaml")
    assert spec["reader"] == "colmap" and Path(spec["root"]) == (capture / "capture").resolve()
    text = (capture / "data_manifests" / "my_pipeline.yaml").read_text()
    assert "root: ../capture\n" in text and str(capture) not in text  # relative to the manifest
    stages = _stages(capture / "my_pipeline.yaml")
    assert stages["features"].params.encoder.name == "labels" and stages["stylize"].params.semantic is True
    assert {"partition", "reconstruct", "merge", "report"} <= set(stages)
    # existing files are never replaced without --overwrite; one line, exit code 2
    r = _init("--colmap", "capture", "--styles", "styles", "--out", "my_pipeline.yaml")
    assert r.exit_code == 2 and "already exists; refusing to replace it (--overwrite" in r.output
    assert len(r.output.strip().splitlines()) == 1
    assert _init("--colmap", "capture", "--styles", "styles", "--out", "my_pipeline.yaml", "--overwrite").exit_code == 0


def test_no_labels_no_weights_is_semantic_off_with_a_warning(capture, monkeypatch, tmp_path):
    shutil.rmtree(capture / "capture" / "semantics")
    monkeypatch.setenv("FPGS_FLOW_WEIGHTS", str(tmp_path / "no_weights"))
    monkeypatch.setenv("FPGS_FLOW_CACHE", str(tmp_path / "no_cache"))
    out = capture / "p.yaml"
    r = _init("--colmap", str(capture / "capture"), "--styles", str(capture / "styles"), "--out", str(out))
    assert r.exit_code == 0, r.output
    assert "semantic encoder: off" in r.output and "warning: no label maps or DINO weights were found" in r.output
    stages = _stages(out)
    assert "features" not in stages and "lift" not in stages
    assert stages["stylize"].params.semantic is False and stages["dictionary"].params.semantic is False
    assert stages["baseline2d"].params.semantics == "none"
    assert "semantic matching off" in stages["report"].params.title  # the report repeats the warning
    # DINO weights where the encoder looks: dino_vits8
    (tmp_path / "no_weights").mkdir()
    (tmp_path / "no_weights" / "dino_deitsmall8_300ep_pretrain.pth").write_bytes(b"x")
    r = _init("--colmap", str(capture / "capture"), "--styles", str(capture / "styles"), "--out", str(out), "--overwrite")
    assert r.exit_code == 0 and "semantic encoder: dino_vits8" in r.output, r.output
    assert _stages(out)["features"].params.encoder.name == "dino_vits8"


def test_ply_pipeline_imports_the_scene(capture):
    ply = capture / "trained" / "point_cloud.ply"
    ply.parent.mkdir()
    ply.write_bytes(b"ply\n")
    tf = capture / "trained" / "dataparser_transforms.json"
    tf.write_text(json.dumps({"transform": [[1, 0, 0, 0], [0, 1, 0, 0], [0, 0, 1, 0]], "scale": 1.0}))
    out = capture / "imp.yaml"
    r = _init("--colmap", str(capture / "capture"), "--ply", str(ply), "--ply-format", "nerfstudio",
              "--transforms", str(tf), "--styles", str(capture / "styles"), "--out", str(out))
    assert r.exit_code == 0, r.output
    spec = load_dataset_spec(capture / "data_manifests" / "imp.yaml")
    assert spec["scene"]["format"] == "nerfstudio" and Path(spec["scene"]["ply"]) == ply.resolve()
    assert "ply: ../trained/point_cloud.ply" in (capture / "data_manifests" / "imp.yaml").read_text()
    p = load_pipeline(out)
    stages = {s.name: s for s in p.stages}
    assert "reconstruct" not in stages and stages["import_scene"].type.name == "import_scene"
    assert str(stages["lift"].inputs["gaussians"]) == "import_scene.store"


@pytest.mark.parametrize("args, message", [
    ([], "give exactly one of --colmap"),
    (["--colmap", "nowhere"], "--colmap"),
    (["--colmap", "capture", "--sequence", "x"], "--sequence goes with --kitti360"),
    (["--kitti360", "capture"], "no calibration/perspective.txt there"),
    (["--colmap", "capture", "--ply", "missing.ply"], "--ply"),
    (["--colmap", "capture", "--preset", "fast"], "--preset 'fast': choose one of full, quick"),
    (["--colmap", "capture", "--out", "p.txt"], "give a .yaml file name"),
])
def test_errors_are_one_line(capture, monkeypatch, args, message):
    monkeypatch.chdir(capture)
    r = _init(*args, "--styles", "styles")
    assert r.exit_code == 2 and message in r.output, r.output
    assert len(r.output.strip().splitlines()) == 1 and "Traceback" not in r.output
    assert not (capture / "data_manifests").exists()


def test_empty_style_folder_is_refused(capture, monkeypatch):
    monkeypatch.chdir(capture)
    (capture / "empty").mkdir()
    r = _init("--colmap", "capture", "--styles", "empty")
    assert r.exit_code == 2 and "holds no images" in r.output


def test_a_capture_on_an_object_store_is_named_by_its_url(capture, monkeypatch):
    """``--colmap s3://...``: detected from this machine's mirror, written as the URL."""
    from support.s3_server import s3_server

    monkeypatch.setenv("FPGS_FLOW_CACHE", str(capture / "cache"))
    monkeypatch.chdir(capture)
    with s3_server() as s3:
        s3.fs().put(str(capture / "capture"), f"{s3.bucket}/captures/block7", recursive=True)
        url = f"s3://{s3.bucket}/captures/block7"
        r = _init("--colmap", url + "/", "--styles", "styles", "--out", "remote.yaml")
        assert r.exit_code == 0, r.output
        assert "semantic encoder: labels" in r.output  # the label maps were found in the mirror
        text = (capture / "data_manifests" / "remote.yaml").read_text()
        assert f"root: {url}\n" in text and str(capture / "cache") not in text
        spec = load_dataset_spec(capture / "data_manifests" / "remote.yaml")
        assert spec["reader"] == "colmap" and (Path(spec["root"]) / "sparse" / "0").is_dir()
        assert {"reconstruct", "report"} <= set(_stages(capture / "remote.yaml"))
        for bad, said in ((f"s3://{s3.bucket}/captures/none", "no objects there"),
                          ("s3://no-such-bucket-fpgs/x", "not found"),
                          ("ftp://host/x", "not an object store")):
            r = _init("--colmap", bad, "--styles", "styles", "--out", "bad.yaml")
            lines = r.output.strip().splitlines()
            assert r.exit_code == 2 and len(lines) == 1 and bad in lines[0] and said in lines[0], r.output
            assert "Traceback" not in r.output


def test_kitti360_template_validates():
    spec = load_dataset_spec(REPO / "data_manifests" / "kitti360.yaml")
    assert spec["reader"] == "kitti360" and len(spec["sequences"]) >= 3 and spec["frames"]


def test_kitti360_init_writes_a_batch_stylize_pipeline(tiny_drive, tmp_path):
    (tmp_path / "styles" / "a").mkdir(parents=True)
    shutil.copy(next((tiny_drive / "styles").rglob("*.png")), tmp_path / "styles" / "a" / "ref.png")
    seq = "2013_05_28_drive_0000_sync"
    r = _init("--kitti360", str(tiny_drive), "--sequence", seq, "--styles", str(tmp_path / "styles"),
              "--out", str(tmp_path / "drive.yaml"))
    assert r.exit_code == 0 and "fpgs-flow batch-stylize" in r.output, r.output
    p = load_pipeline(tmp_path / "drive.yaml")
    assert p.dataset["sequences"] == [seq]
    assert {s.name: s.type.name for s in p.stages}["reconstruct"] == "reconstruct_4d"


@pytest.mark.slow
@pytest.mark.skipif(not WEIGHTS.is_dir(), reason="needs ../shared/weights (the style networks)")
def test_init_pipeline_runs_to_the_report_with_no_edits(capture, monkeypatch):
    monkeypatch.setenv("FPGS_FLOW_WEIGHTS", str(WEIGHTS))
    monkeypatch.chdir(capture)
    r = _init("--colmap", "capture", "--styles", "styles", "--out", "my_pipeline.yaml", "--preset", "quick")
    assert r.exit_code == 0, r.output
    from fpgs_flow.cli.app import app

    r = CliRunner().invoke(app, ["run", "my_pipeline.yaml", "--no-progress"])
    assert r.exit_code == 0, r.output
    assert "0 failed" in r.output and "executed report[_]" in r.output
    html = (capture / "report" / "index.html").read_text()
    assert "sunset" in html
