"""Hostile input (issue 22, item 5): YAML alias bombs, duplicate keys,
non-UTF-8 files, out-of-range parameters and non-finite dataset values are
refused early with one line naming the file and the place."""

from __future__ import annotations

import json
import re
import shutil
import time
import typing
from pathlib import Path

import numpy as np
import pytest
import yaml
from pydantic import BaseModel
from typer.testing import CliRunner

from fpgs_flow.data.dataset_spec import load_dataset_spec
from fpgs_flow.data.ingest import ingest
from fpgs_flow.data.manifest import IngestResult, write_manifest
from fpgs_flow.engine.config import PipelineError, load_pipeline
from fpgs_flow.engine.discovery import load_stage_types
from fpgs_flow.samples.city import generate_city
from support.model_fields import leaf_types, nested_models
from support.sample_pipeline import _with_param

REPO = Path(__file__).resolve().parents[2]


# ---------------------------------------------------------------------------
# the repository's sample pipeline, on a tiny dataset manifest that needs no generation






def test_sample_pipeline_copy_loads(sample):
    p = load_pipeline(sample / "pipeline.yaml")
    assert p.stage("reconstruct").params.iterations == 800
    assert list(p.partition_values["style"]) == ["sunset"]


BAD_PARAMS = [
    ("reconstruct", "iterations", -5, "greater than or equal to 1"),
    ("reconstruct", "iterations", 1e29, "valid integer"),
    ("reconstruct", "iterations", "1e29", "valid integer"),  # what YAML makes of `1e29`
    ("reconstruct", "iterations", 100_000_000, "less than or equal to 10000000"),
    ("reconstruct", "iterations", True, "valid integer"),
    ("reconstruct", "resolution_scale", 0, "greater than 0"),
    ("reconstruct", "resolution_scale", float("nan"), "finite number"),
    ("reconstruct", "sh_degree", 9, "less than or equal to 3"),
    ("reconstruct", "densify_every", 0, "greater than or equal to 1"),
    ("reconstruct", "crop_points_to_block", 1, "valid boolean"),
    ("reconstruct", "background", [2.0, 0.0, 0.0], "less than or equal to 1"),
    ("partition", "grid", [0, 2], "greater than or equal to 1"),
    ("partition", "grid", [2, 2, 2], "at most 2 items"),
    ("partition", "up", [0.0, 0.0, 0.0], "a direction, not (0, 0, 0)"),
    ("autoencoder", "lr", 0, "greater than 0"),
    ("autoencoder", "epochs", 2.5, "valid integer"),
    ("features", "encoder", {"name": "labels", "input_size": [0, 448]}, "greater than or equal to 8"),
    ("lift", "query_xy", [1.5, 0.5], "less than or equal to 1"),
    ("dictionary", "clusters", True, "valid integer"),
    ("dictionary", "local_weight", 1.5, "less than or equal to 1"),
    ("stylize", "temperature", False, "valid number"),
    ("stylize", "opacity_threshold", 1.0, "less than 1"),
    ("render_original", "sh_degree", 4, "less than or equal to 3"),
    ("evaluate", "long_offsets", [3, 0], "greater than or equal to 1"),
    ("report", "max_views", 0, "greater than or equal to 1"),
    ("scheduler", "workers", -1, "greater than or equal to 0"),
    ("scheduler", "retries", True, "valid integer"),
]


@pytest.mark.parametrize(("stage", "key", "value", "message"), BAD_PARAMS, ids=[f"{s}.{k}={v!r}" for s, k, v, _ in BAD_PARAMS])
def test_bad_numeric_param_is_one_located_line(sample, stage, key, value, message):
    f = _with_param(sample, stage, key, value)
    with pytest.raises(PipelineError) as info:
        load_pipeline(f)
    msg = str(info.value)
    assert "\n" not in msg and message in msg, msg
    m = re.match(rf"{re.escape(str(f))}:(\d+): (\S+): ", msg)
    assert m, msg
    if stage == "scheduler":
        assert m.group(2) == f"scheduler.{key}"
    else:
        index = [s["name"] for s in yaml.safe_load(f.read_text())["stages"]].index(stage)
        assert m.group(2).startswith(f"stages[{index}].params.{key}"), msg
    # the line is the one of the innermost named field
    line = f.read_text().splitlines()[int(m.group(1)) - 1]
    assert re.findall(r"[A-Za-z_]+", m.group(2))[-1] + ":" in line, line


def test_plan_reports_bad_param_in_one_line(sample):
    from fpgs_flow.cli.app import app

    f = _with_param(sample, "reconstruct", "iterations", -5)
    res = CliRunner().invoke(app, ["plan", str(f)])
    assert res.exit_code == 2, res.output
    out = res.output.strip()
    assert "Traceback" not in out and len(out.splitlines()) == 1, out
    assert re.search(r"pipeline\.yaml:\d+: stages\[2\]\.params\.iterations: Input should be greater than or equal to 1", out), out


# ---------------------------------------------------------------------------
# every registered stage's params: bounded numbers, strict bools


def _has_bound(metadata: list) -> bool:
    return any(any(getattr(m, b, None) is not None for b in ("ge", "gt", "le", "lt")) for m in metadata)


def _numeric_items(annotation: object, metadata: list) -> list[tuple[object, list]]:
    """(type, metadata) of each int/float in a field: the field itself or the
    items of its tuples and lists (Annotated items carry their own bounds)."""
    if typing.get_origin(annotation) is typing.Annotated:
        base, *extra = typing.get_args(annotation)
        meta = [m for e in extra for m in getattr(e, "metadata", [e])]
        return _numeric_items(base, meta)
    if annotation in (int, float):
        return [(annotation, metadata)]
    origin = typing.get_origin(annotation)
    args = [a for a in typing.get_args(annotation) if a is not type(None) and a is not Ellipsis]
    if origin in (tuple, list):
        return [x for a in args for x in _numeric_items(a, [])]
    return [x for a in args for x in _numeric_items(a, metadata)]  # unions: the field's bounds apply


def _all_param_models() -> dict[str, type[BaseModel]]:
    out = {}
    for name, st in load_stage_types([], REPO).items():
        if not st.func.__module__.startswith(("stages.", "fpgs_flow.")):
            continue  # test plugins registered by other tests in this process
        for m in nested_models(st.params_model):
            out[f"{name}:{m.__name__}"] = m
    return out


def test_every_numeric_param_of_every_stage_is_bounded_and_strict():
    models = _all_param_models()
    assert {"reconstruct:ReconstructParams", "features:EncoderConfig", "evaluate:EvaluateParams"} <= set(models)
    unbounded, lax_bools, lax_ints = [], [], []
    for where, model in models.items():
        defaults = model().model_dump()
        for fname, f in model.model_fields.items():
            for t, meta in _numeric_items(f.annotation, list(f.metadata)):
                if not _has_bound(meta):
                    unbounded.append(f"{where}.{fname}")
            if bool in leaf_types(f.annotation):
                try:
                    model.model_validate({**defaults, fname: 1})
                    lax_bools.append(f"{where}.{fname}")
                except ValueError:
                    pass
            if f.annotation in (int, int | None) or (int in leaf_types(f.annotation) and bool not in leaf_types(f.annotation)
                                                     and typing.get_origin(f.annotation) not in (tuple, list)):
                try:
                    model.model_validate({**defaults, fname: True})
                    lax_ints.append(f"{where}.{fname}")
                except ValueError:
                    pass
        # the defaults themselves are valid values
        model.model_validate(defaults)
    assert not unbounded, f"numeric params without bounds: {unbounded}"
    assert not lax_bools, f"bool params accepting 1: {lax_bools}"
    assert not lax_ints, f"int params accepting true: {lax_ints}"


# ---------------------------------------------------------------------------
# YAML: alias bombs, reuse, duplicate keys, encodings


def _bomb(levels: int = 9) -> str:
    names = "abcdefghijklmnop"[:levels]
    lines = ["a: &a [x,x,x,x,x,x,x,x,x]"]
    for prev, name in zip(names, names[1:]):
        lines.append(f"{name}: &{name} [" + ",".join([f"*{prev}"] * 9) + "]")
    return "\n".join(lines) + "\nstages: []\n"


def test_alias_bomb_is_refused_fast_in_one_line(tmp_path):
    f = tmp_path / "pipeline.yaml"
    f.write_text(_bomb())
    assert len(f.read_bytes()) < 400
    t0 = time.perf_counter()
    with pytest.raises(PipelineError) as info:
        load_pipeline(f)
    assert time.perf_counter() - t0 < 2.0
    msg = str(info.value)
    assert "\n" not in msg and msg.startswith(f"{f}:") and "aliases expand to more than 100,000" in msg, msg
    line = int(msg.split(":")[1])
    assert "*" in f.read_text().splitlines()[line - 1]  # the line of the aliases


def test_alias_bomb_in_dataset_manifest_is_refused(tmp_path):
    f = tmp_path / "m.yaml"
    f.write_text("name: t\nreader: colmap\nroot: ds\n" + _bomb().replace("stages: []\n", ""))
    t0 = time.perf_counter()
    with pytest.raises(ValueError, match=r"m\.yaml line \d+: .*aliases expand"):
        load_dataset_spec(f)
    assert time.perf_counter() - t0 < 2.0


def test_big_file_without_aliases_loads_in_linear_time(tmp_path, monkeypatch):
    """A file just under MAX_NODES values written out is big but honest: it
    loads, and mapping its lines stays linear (about 0.1 s here). One more
    value is refused (tests/faults/test_faults_pipeline_files.py)."""
    import fpgs_flow.engine.yamlsource as config  # the YAML loader (re-exported by engine.config)

    n = config.MAX_NODES - 10
    f = tmp_path / "pipeline.yaml"
    f.write_text("stages: []\nvalues:\n" + "".join(f"  - {i}\n" for i in range(n)))
    mapping, real = [], config._map_lines

    def timed(*args):
        t0 = time.perf_counter()
        out = real(*args)
        mapping.append(time.perf_counter() - t0)
        return out

    monkeypatch.setattr(config, "_map_lines", timed)
    t0 = time.perf_counter()
    data, lines = config.load_yaml_with_lines(f)
    assert time.perf_counter() - t0 < 30.0  # PyYAML's own parsing: a few seconds
    assert mapping[0] < 2.0, mapping
    assert data["values"][-1] == n - 1 and len(data["values"]) == n
    assert lines[("values", n - 1)] == n + 2


def test_aliases_that_make_a_file_large_are_still_refused(tmp_path):
    """A list written once and reused through aliases until the document
    expands to over MAX_EXPANDED_NODES (and several times what is written)."""
    f = tmp_path / "pipeline.yaml"
    f.write_text("stages: []\nbase: &b [" + ",".join(["1"] * 15_000) + "]\n"
                 + "".join(f"copy{i}: *b\n" for i in range(7)))
    with pytest.raises(PipelineError, match=r"aliases expand to more than 100,000 values") as info:
        load_pipeline(f)
    assert "\n" not in str(info.value)


def test_anchor_alias_reuse_of_params_still_works(sample):
    f = sample / "pipeline.yaml"
    text = f.read_text()
    text = text.replace("    partition: none\n    inputs: {store: lift.store, manifest: ingest.manifest}\n",
                        "    partition: none\n    inputs: {store: lift.store, manifest: ingest.manifest}\n"
                        "    params: &render {scale: 0.5, max_views: 2}\n", 1)
    text = text.replace("    inputs: {store: stylize.store, manifest: ingest.manifest}\n",
                        "    inputs: {store: stylize.store, manifest: ingest.manifest}\n    params: *render\n", 1)
    assert text.count("*render") == 1 and text.count("&render") == 1
    f.write_text(text)
    p = load_pipeline(f)
    assert p.stage("render_original").params == p.stage("render_stylized").params
    assert p.stage("render_stylized").params.scale == 0.5
    # an error inside the reused mapping points at the alias, not at the anchor
    f.write_text(text.replace("{scale: 0.5, max_views: 2}", "{scale: 0.5, max_views: 0}"))
    with pytest.raises(PipelineError) as info:
        load_pipeline(f)
    assert re.search(r":\d+: stages\[\d+\]\.params\.max_views: Input should be greater than or equal to 1", str(info.value))


@pytest.mark.parametrize(("text", "where", "key"), [
    ("workspace: a\nstages: []\nworkspace: b\n", 3, "<top>: duplicate key 'workspace'"),
    ("stages:\n  - name: x\n    uses: ingest\n    params: {test_every: 2, test_every: 3}\n", 4, "stages[0].params: duplicate key 'test_every'"),
    ("stages:\n  - name: x\n    uses: ingest\n    params:\n      test_every: 2\n      test_every: 3\n", 6, "stages[0].params: duplicate key 'test_every'"),
])
def test_duplicate_keys_are_errors(tmp_path, text, where, key):
    f = tmp_path / "pipeline.yaml"
    f.write_text(text)
    with pytest.raises(PipelineError, match=re.escape(f"{f}:{where}: {key}")):
        load_pipeline(f)


def test_merge_keys_override_without_duplicate_error(tmp_path):
    f = tmp_path / "pipeline.yaml"
    f.write_text("stages:\n  - name: s\n    uses: synth\n    params: &p {seed: 1, size: tiny}\n"
                 "  - name: t\n    uses: synth\n    params:\n      <<: *p\n      seed: 2\n")
    p = load_pipeline(f)
    assert (p.stage("s").params.seed, p.stage("t").params.seed, p.stage("t").params.size) == (1, 2, "tiny")


def test_duplicate_key_in_dataset_manifest(tmp_path):
    f = tmp_path / "m.yaml"
    f.write_text("name: t\nreader: colmap\nroot: ds\nroot: other\n")
    with pytest.raises(ValueError, match=r"m\.yaml line 4: <top>: duplicate key 'root'"):
        load_dataset_spec(f)
    # through a pipeline: the pipeline's dataset line, then the manifest's
    (tmp_path / "pipeline.yaml").write_text("dataset: m.yaml\nstages: []\n")
    with pytest.raises(PipelineError, match=r"pipeline\.yaml:1: dataset: .*m\.yaml line 4: <top>: duplicate key 'root'"):
        load_pipeline(tmp_path / "pipeline.yaml")


def test_non_utf8_pipeline_and_manifest_are_named(tmp_path):
    f = tmp_path / "pipeline.yaml"
    f.write_bytes(b"workspace: caf\xe9\nstages: []\n")
    with pytest.raises(PipelineError) as info:
        load_pipeline(f)
    assert str(info.value) == f"{f}: not UTF-8 text (byte 0xe9 at offset 14)"
    m = tmp_path / "m.yaml"
    m.write_bytes(b"name: \xff\xfe\nreader: colmap\nroot: ds\n")
    with pytest.raises(ValueError, match=re.escape(f"{m}: not UTF-8 text (byte 0xff at offset 6)")):
        load_dataset_spec(m)


def test_deep_nesting_and_huge_integers_are_one_line(tmp_path):
    f = tmp_path / "pipeline.yaml"
    f.write_text("stages: " + "[" * 3000 + "]" * 3000 + "\n")
    with pytest.raises(PipelineError, match="nested too deeply"):
        load_pipeline(f)
    f.write_text("stages: []\nworkspace: " + "9" * 5000 + "\n")
    with pytest.raises(PipelineError, match=r"pipeline\.yaml: invalid YAML: Exceeds the limit"):
        load_pipeline(f)


# ---------------------------------------------------------------------------
# non-finite values in datasets


@pytest.fixture(scope="module")
def city_txt_src(tmp_path_factory):
    return generate_city(tmp_path_factory.mktemp("c") / "ds", "tiny", seed=0, model_format="txt", styles=()).root


@pytest.fixture(scope="module")
def city_bin_src(tmp_path_factory):
    return generate_city(tmp_path_factory.mktemp("b") / "ds", "tiny", seed=0, styles=()).root


def _copy(src: Path, tmp_path: Path) -> Path:
    root = tmp_path / "city"
    shutil.copytree(src, root)
    return root


def _edit_first_data_line(f: Path, fn) -> tuple[int, str]:
    """Apply ``fn`` to the fields of the first data line of a COLMAP text
    table; return its 1-based line number and first field (the id)."""
    lines = f.read_text().splitlines()
    for n, line in enumerate(lines):
        if line.strip() and not line.startswith("#"):
            parts = line.split()
            lines[n] = " ".join(fn(parts))
            f.write_text("\n".join(lines) + "\n")
            return n + 1, parts[0]
    raise AssertionError(f"{f} has no data line")


def test_nan_3d_point_in_text_model_names_file_line_and_id(city_txt_src, tmp_path):
    root = _copy(city_txt_src, tmp_path)
    line, pid = _edit_first_data_line(root / "sparse/0/points3D.txt", lambda p: p[:2] + ["nan"] + p[3:])
    with pytest.raises(ValueError, match=rf"points3D\.txt line {line} \(id {pid}\): 3D point contains NaN"):
        ingest("colmap", root, tmp_path / "m")
    assert not (tmp_path / "m" / "frames.parquet").exists()


def test_nan_3d_point_in_binary_model_names_file_and_id(city_bin_src, tmp_path):
    import pycolmap

    root = _copy(city_bin_src, tmp_path)
    rec = pycolmap.Reconstruction(str(root / "sparse/0"))
    pid = sorted(rec.points3D.keys())[3]
    rec.points3D[pid].xyz = np.array([0.0, np.inf, 1.0])
    rec.write_binary(str(root / "sparse/0"))
    with pytest.raises(ValueError, match=rf"points3D\.bin id {pid}: 3D point contains NaN or infinite"):
        ingest("colmap", root, tmp_path / "m")


def test_nan_camera_intrinsics_name_cameras_line(city_txt_src, tmp_path):
    root = _copy(city_txt_src, tmp_path)
    line, cid = _edit_first_data_line(root / "sparse/0/cameras.txt", lambda p: p[:4] + ["nan"] + p[5:])
    with pytest.raises(ValueError, match=rf"cameras\.txt line {line} \(id {cid}\): camera intrinsics contains NaN"):
        ingest("colmap", root, tmp_path / "m")


def test_nan_nerfstudio_intrinsics_name_frame(tmp_path):
    from PIL import Image

    root = tmp_path / "ns"
    root.mkdir()
    Image.new("RGB", (8, 6)).save(root / "a.png")
    frame = {"file_path": "a.png", "transform_matrix": np.eye(4).tolist()}
    (root / "transforms.json").write_text(json.dumps({"fl_x": "NaN", "w": 8, "h": 6, "frames": [frame]}))
    with pytest.raises(ValueError, match=r"transforms\.json frames\[0\] \(a\.png\): intrinsics contains NaN"):
        ingest("nerfstudio", root, tmp_path / "m")
    (root / "transforms.json").write_text(json.dumps({"fl_x": 5.0, "w": 8, "h": 6, "frames": [{**frame, "timestamp": float("inf")}]}))
    with pytest.raises(ValueError, match=r"frames\[0\] \(a\.png\): timestamp contains NaN"):
        ingest("nerfstudio", root, tmp_path / "m")


def test_manifest_writer_refuses_non_finite_values_from_any_reader(tmp_path):
    frame = {"frame_id": "f0", "sequence": "0", "camera": "0", "frame_index": 0, "timestamp": None, "image_path": "a.png",
             "width": 4, "height": 4, "camera_model": "PINHOLE", "fx": 2.0, "fy": 2.0, "cx": 2.0, "cy": 2.0,
             "distortion": [], "cam_to_world": np.eye(4).reshape(-1).tolist(), "split": "train",
             "semantic_path": None, "depth_path": None}
    pts = {"x": np.zeros(3), "y": np.array([0.0, np.nan, 0.0]), "z": np.zeros(3), "r": np.zeros(3, np.uint8),
           "g": np.zeros(3, np.uint8), "b": np.zeros(3, np.uint8), "sequence": ["0"] * 3}
    res = IngestResult(reader="x", root=tmp_path, frames=[frame], sequences=["0"], points=pts)
    with pytest.raises(ValueError, match=r"points row 1 \(of 3\): position contains NaN"):
        write_manifest(res, tmp_path / "m")
    res = IngestResult(reader="x", root=tmp_path, frames=[{**frame, "fx": float("nan")}], sequences=["0"])
    with pytest.raises(ValueError, match=r"frame f0: fx contains NaN"):
        write_manifest(res, tmp_path / "m")
    assert not (tmp_path / "m" / "frames.parquet").exists()


# ---------------------------------------------------------------------------
# command-line counts: --workers / --retries


@pytest.mark.parametrize("args, option", [
    (["run", "--workers", "-3"], "--workers"),
    (["run", "-w", "5000"], "--workers"),
    (["run", "--retries", "-1"], "--retries"),
    (["resume", "--workers", "-1"], "--workers"),
    (["resume", "--retries", "101"], "--retries"),
    (["batch-stylize", "--retries", "-2"], "--retries"),
])
def test_worker_and_retry_counts_are_bounded(tmp_path, args, option):
    from fpgs_flow.cli.app import app
    from support.engine_pipelines import make_pipeline

    path = make_pipeline(tmp_path)
    res = CliRunner().invoke(app, [args[0], str(path), *args[1:]])
    assert res.exit_code == 2, res.output
    assert isinstance(res.exception, SystemExit)  # no exception escaped
    out = res.output.strip()
    assert "Traceback" not in out and len(out.splitlines()) == 1, out
    assert out == f"error: {option} must be a whole number from 0 to {1024 if option == '--workers' else 100}, got {args[-1]}", out
    assert not (tmp_path / "ws").exists()  # refused before anything was written


@pytest.mark.parametrize("kwargs", [{"workers": -3}, {"retries": -1}, {"workers": True}, {"retries": 1.5}])
def test_run_pipeline_refuses_bad_counts(tmp_path, kwargs):
    from fpgs_flow.engine.execute import run_pipeline
    from support.engine_pipelines import make_pipeline

    p = load_pipeline(make_pipeline(tmp_path))
    with pytest.raises(ValueError, match=f"^--{next(iter(kwargs))} must be a whole number"):
        run_pipeline(p, **kwargs)
    assert not p.workspace.exists()
