"""Dataset manifests YAML, the synth/ingest stages and the CLI commands."""

from __future__ import annotations

import importlib
from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

from fpgs_flow.data.dataset_spec import load_dataset_spec
from fpgs_flow.data.manifest import load_manifest
from fpgs_flow.engine import StageContext, StageError

REPO = Path(__file__).resolve().parents[2]


def _ctx(name, params, tmp_path, inputs=None, dataset=None, partition=None):
    out = tmp_path / f"out_{name}"
    out.mkdir()
    events = []
    ctx = StageContext(stage_name=name, params=params, inputs=inputs or {}, out_dir=out, partition=partition or {}, dataset=dataset, _progress=lambda f, m: events.append(f))
    return ctx, events


def test_shipped_manifests_validate():
    for name in ("sample_city", "sample_drive"):
        spec = load_dataset_spec(REPO / "data_manifests" / f"{name}.yaml")
        assert spec["name"] == name and Path(spec["root"]).is_absolute()
        assert spec["synthetic"]["size"] == "small"


def test_spec_errors_name_file_field_and_line(tmp_path):
    f = tmp_path / "bad.yaml"
    for text, match in [
        ("name: x\nreader: colmop\nroot: data\n", r"bad\.yaml line 2: field 'reader'"),
        ("name: x\nreader: colmap\nroot: data\nframes: 10-20\n", r"bad\.yaml line 4: field 'frames'.*START:END"),
        ("name: x\nreader: colmap\nroot: data\nbogus: 1\n", r"line 4: field 'bogus'"),
        ("name: [x\n", r"bad\.yaml line \d+: invalid YAML"),
    ]:
        f.write_text(text)
        with pytest.raises(ValueError, match=match):
            load_dataset_spec(f)


def test_synthetic_spec_pending_then_generated(tmp_path):
    f = tmp_path / "city.yaml"
    f.write_text("name: c\nreader: colmap\nroot: ds\nreferences:\n  night: styles/night/images/*.png\nsynthetic: {kind: city, size: tiny, seed: 0}\n")
    spec = load_dataset_spec(f)
    assert spec["references"] == {} and "fpgs-flow synth city --size tiny" in spec["pending"]
    assert not (tmp_path / "ds").exists() and not (tmp_path / ".fpgs-flow-samples").exists()  # reading writes nothing
    from fpgs_flow.engine.config import load_pipeline
    from fpgs_flow.engine.execute import run_pipeline
    from fpgs_flow.engine.prepare import write_recipe
    from fpgs_flow.samples.recipe import dataset_recipe

    path, recipe = dataset_recipe(spec)
    assert [s["uses"] for s in recipe["stages"]] == ["synth"]
    assert recipe["stages"][0]["params"] == {"kind": "city", "size": "tiny", "seed": 0}
    assert run_pipeline(load_pipeline(write_recipe(path, recipe))).ok
    assert (tmp_path / "ds/sparse/0/cameras.bin").is_file()
    spec = load_dataset_spec(f)
    assert spec["references"] == {"night": [str(tmp_path / "ds/styles/night/images/*.png")]}


def test_synth_and_ingest_stages(tmp_path):
    synth = importlib.import_module("stages.synth")
    ingest = importlib.import_module("stages.ingest")
    ctx, events = _ctx("synth", synth.SynthParams(kind="city", size="tiny", seed=0), tmp_path)
    synth.synth(ctx)
    assert events and events[-1] == pytest.approx(1.0)
    ds = ctx.output("dataset")
    ictx, _ = _ctx("ingest", ingest.IngestParams(), tmp_path, inputs={"dataset": ds})
    ingest.ingest(ictx)
    m = load_manifest(ictx.output("manifest"))
    assert m.n_frames == 16 and ictx._extra_meta["reader"] == "colmap"
    # external inputs: the dataset files (for the cache fingerprint)
    files = ingest._external_inputs(ingest.IngestParams(), {"root": str(ds), "reader": "colmap"}, {})
    assert ds / "sparse/0/cameras.bin" in files and ds / "images/view_0000.png" in files
    # a bad dataset becomes a StageError with the file in its message
    (ds / "images/view_0000.png").unlink()
    bctx, _ = _ctx("ingest2", ingest.IngestParams(), tmp_path, dataset={"root": str(ds), "reader": "colmap"})
    with pytest.raises(StageError, match="view_0000.png: image not found"):
        ingest.ingest(bctx)


def test_ingest_stage_kitti_per_sequence_partition(tmp_path):
    synth = importlib.import_module("stages.synth")
    ingest = importlib.import_module("stages.ingest")
    ctx, _ = _ctx("synth", synth.SynthParams(kind="drive", size="tiny", seed=0), tmp_path)
    synth.synth(ctx)
    ds = ctx.output("dataset")
    seq = "2013_05_28_drive_0000_sync"
    dataset = {"root": str(ds), "reader": "kitti360", "sequences": [seq], "frames": "3:5", "cameras": ["00"], "test_every": 2}
    ictx, _ = _ctx("ingest", ingest.IngestParams(), tmp_path, dataset=dataset, partition={"sequence": seq})
    ingest.ingest(ictx)
    m = load_manifest(ictx.output("manifest"))
    assert m.frames.column("frame_index").to_pylist() == [3, 4, 5]
    assert m.frames.column("split").to_pylist() == ["test", "train", "test"]
    files = ingest._external_inputs(ingest.IngestParams(), dataset, {"sequence": seq})
    assert ds / "calibration/perspective.txt" in files and ds / f"data_3d_bboxes/train/{seq}.xml" in files


def test_cli_synth_and_ingest(tmp_path):
    from fpgs_flow.cli.app import app

    runner = CliRunner()
    r = runner.invoke(app, ["synth", "drive", "--size", "tiny", "--out", str(tmp_path / "drive")])
    assert r.exit_code == 0, r.output
    r = runner.invoke(app, ["ingest", "kitti360", str(tmp_path / "drive"), "--sequence", "2013_05_28_drive_0000_sync", "--frames", "2:4", "--cameras", "0,1", "--out", str(tmp_path / "m")])
    assert r.exit_code == 0, r.output
    assert "6 frames" in r.output
    m = load_manifest(tmp_path / "m")
    assert sorted(set(m.frames.column("camera").to_pylist())) == ["00", "01"]
    r = runner.invoke(app, ["synth", "city", "--size", "tiny", "--out", str(tmp_path / "city")])
    assert r.exit_code == 0, r.output
    r = runner.invoke(app, ["ingest", "colmap", str(tmp_path / "city"), "--out", str(tmp_path / "mc"), "--test-every", "4"])
    assert r.exit_code == 0 and "16 frames (12 train, 4 test)" in r.output, r.output
    r = runner.invoke(app, ["ingest", "nerfstudio", str(tmp_path / "city"), "--out", str(tmp_path / "mn")])
    assert r.exit_code == 1 and "transforms.json: not found" in r.output
    r = runner.invoke(app, ["ingest", "colmap", str(tmp_path / "city"), "--out", str(tmp_path / "mc2"), "--undistort", "bogus"])
    assert r.exit_code == 1 and "undistort must be" in r.output


def test_manifest_matches_city_truth_via_cli(tmp_path):
    from fpgs_flow.cli.app import app
    from fpgs_flow.samples.city import SIZES, city_cameras

    runner = CliRunner()
    assert runner.invoke(app, ["synth", "city", "--size", "tiny", "--seed", "3", "--out", str(tmp_path / "c")]).exit_code == 0
    assert runner.invoke(app, ["ingest", "colmap", str(tmp_path / "c"), "--out", str(tmp_path / "m")]).exit_code == 0
    truth = np.stack([c.cam_to_world for c in city_cameras(SIZES["tiny"], 3)])
    np.testing.assert_allclose(load_manifest(tmp_path / "m").cam_to_world(), truth, atol=1e-6)
