"""Input closure (issue 37, items 2 and 3): every file a stage reads is part
of its key, and no task consumes an input artifact whose files changed.

- Every registered stage type runs under the engine's read tracer
  (fpgs_flow.engine.readtrace: ``sys.addaudithook`` on open / listdir /
  scandir, in-process tasks of ``--workers 0``), which fails on a read
  outside the task's declared inputs, the code and its own output.
- A style's label map, the style networks' weights and the palette ground
  truth are in the keys of the stages that read them.
- An edited input artifact is refused with a one-line error naming the
  file; ``resume`` rebuilds it, and the consumer's result stays the clean one.
"""

from __future__ import annotations

import json
import os
import shutil
import textwrap
from pathlib import Path

import pytest

from fpgs_flow.engine import readtrace, registry
from fpgs_flow.engine.config import load_pipeline
from fpgs_flow.engine.execute import run_pipeline
from fpgs_flow.engine.task_states import TaskStatus
from fpgs_flow.engine.verify import verify_pipeline
from fpgs_flow.samples import city_pipelines as city
from support.closure_pipelines import (
    DRIVE,
    DRIVE_MANIFEST,
    DRIVE_SEGMENTS,
    DRIVE_SEQUENCE,
    SCENE,
    WEIGHTS,
    c_readers,
    city_project,
)

HERE = Path(__file__).resolve().parent
needs_weights = pytest.mark.skipif(not WEIGHTS.is_dir(), reason="needs ../shared/weights (the style networks)")


@pytest.fixture
def tracer():
    readtrace.enable(c_readers())
    readtrace.violations.clear()
    readtrace.traced.clear()
    try:
        yield readtrace
    finally:
        readtrace.disable()
        readtrace.violations.clear()


@pytest.fixture(scope="module")
def traced_runs(tmp_path_factory, tiny_city, tiny_drive):
    """The four tiny pipelines of closure_pipelines run under the tracer:
    the city (21 stage types), a scene imported from a .ply, the drive made
    by the synth stage and reconstructed in 4D, and a drive cut into
    segments, merged and written out as an augmented dataset."""
    if not WEIGHTS.is_dir():
        pytest.skip("needs ../shared/weights (the style networks)")
    from fpgs_flow.gaussians.ply import export_ply
    from fpgs_flow.gaussians.store import GaussianStore

    folder = tmp_path_factory.mktemp("closure")
    mp = pytest.MonkeyPatch()
    mp.setenv("FPGS_FLOW_WEIGHTS", str(WEIGHTS))
    readtrace.enable(c_readers())
    readtrace.violations.clear()
    readtrace.traced.clear()
    try:
        results = {"city": run_pipeline(load_pipeline(city_project(folder, tiny_city)))}
        store = next((folder / "ws" / "artifacts" / "merge" / "_").glob("*/store"))
        export_ply(GaussianStore.open(store, "r"), folder / "scene.ply")
        (folder / "city_scene.yaml").write_text("name: city\nreader: colmap\nroot: ds\ntest_every: 8\n"
                                                "scene: {ply: scene.ply, format: inria}\n")
        (folder / "scene.yaml").write_text(SCENE.format(workspace="ws_scene"))
        results["scene"] = run_pipeline(load_pipeline(folder / "scene.yaml"))
        (folder / "drive.yaml").write_text(DRIVE.format(workspace="ws_drive", sequence=DRIVE_SEQUENCE))
        results["drive"] = run_pipeline(load_pipeline(folder / "drive.yaml"))
        shutil.copytree(tiny_drive, folder / "drive_ds")
        (folder / "drive_manifest.yaml").write_text(DRIVE_MANIFEST.format(sequence=DRIVE_SEQUENCE))
        (folder / "segments.yaml").write_text(DRIVE_SEGMENTS.format(workspace="ws_segments"))
        results["segments"] = run_pipeline(load_pipeline(folder / "segments.yaml"))
        found = list(readtrace.violations)
        types = {t for _, t in readtrace.traced}
    finally:
        readtrace.disable()
        readtrace.violations.clear()
    yield folder, results, found, types
    mp.undo()


def builtin_stage_types() -> set[str]:
    """The stage types of the project's own ``stages`` package (what
    ``fpgs-flow stages`` lists), not the test plugins registered beside them."""
    from fpgs_flow.engine.discovery import load_stage_types

    load_stage_types([], HERE)
    return {name for name, st in registry().items() if st.func.__module__.split(".")[0] == "stages"}


@needs_weights
def test_every_registered_stage_type_reads_only_what_its_key_covers(traced_runs):
    _, results, found, types = traced_runs
    for name, res in results.items():
        assert res.ok, (name, res.errors, res.waiting)
    missing = builtin_stage_types() - types
    assert not missing, f"stage types not run under the tracer: {sorted(missing)}"
    assert [str(v) for v in found] == []


SNEAKY = '''
from fpgs_flow.engine import StageParams, stage


class P(StageParams):
    path: str


@stage("t_sneaky", version="1", params=P, outputs=["out.txt"])
def t_sneaky(ctx):
    """Reads a file its key does not cover."""
    ctx.output("out.txt").write_text(open(ctx.params.path).read())


@stage("t_declared", version="1", params=P, outputs=["out.txt"],
       external_inputs=lambda params, dataset, partition: {"notes": __import__("pathlib").Path(params.path)})
def t_declared(ctx):
    """Reads the same file, declared: it is in the key."""
    ctx.output("out.txt").write_text(open(ctx.params.path).read())
'''


def test_the_tracer_names_an_undeclared_read_and_passes_a_declared_one(tmp_path, tracer):
    (tmp_path / "sneaky_stages.py").write_text(SNEAKY)
    notes = tmp_path / "notes.txt"
    notes.write_text("v1")
    (tmp_path / "pipeline.yaml").write_text(textwrap.dedent(f"""\
        workspace: ws
        plugins: [sneaky_stages]
        stages:
          - {{name: sneaky, uses: t_sneaky, params: {{path: {notes}}}}}
          - {{name: declared, uses: t_declared, params: {{path: {notes}}}}}
        """))
    res = run_pipeline(load_pipeline(tmp_path / "pipeline.yaml"), workers=0)
    assert res.ok, res.errors
    assert [str(v) for v in tracer.violations] == [f"sneaky[_]: open {notes.resolve()}"]
    # the declared read is keyed: an edit of the file re-runs only that stage
    notes.write_text("v2-longer")
    again = run_pipeline(load_pipeline(tmp_path / "pipeline.yaml"), workers=0)
    assert sorted(again.ids("executed")) == ["declared[_]"]


def _plan(path: Path) -> dict[str, str]:
    res = run_pipeline(load_pipeline(path), dry_run=True)
    return {k: res.reasons[k] for k, v in res.statuses.items() if v == TaskStatus.WOULD_RUN}


@needs_weights
def test_a_replaced_label_map_reruns_the_dictionary_under_a_new_key(tmp_path, tiny_city, monkeypatch):
    import cv2

    monkeypatch.setenv("FPGS_FLOW_WEIGHTS", str(WEIGHTS))
    shutil.copytree(tiny_city, tmp_path / "ds")
    (tmp_path / "pipeline.yaml").write_text(textwrap.dedent("""\
        workspace: ws
        styles: {sunset: ds/styles/sunset/images/ref_??.png}
        stages:
          - {name: dictionary, uses: style_dictionary, partition: style, params: {encoder: {name: labels}, clusters: 3}}
        scheduler: {workers: 0}
        """))
    path = tmp_path / "pipeline.yaml"
    first = run_pipeline(load_pipeline(path))
    assert first.ok, first.errors
    label_map = tmp_path / "ds" / "styles" / "sunset" / "semantics" / "ref_00.png"
    labels = cv2.imread(str(label_map), cv2.IMREAD_UNCHANGED)
    cv2.imwrite(str(label_map), labels[::-1].copy())  # another map of the same reference
    assert _plan(path) == {"dictionary[style=sunset]": "input changed (ref_00.png)"}
    second = run_pipeline(load_pipeline(path))
    assert second.ids("executed") == ["dictionary[style=sunset]"]
    assert second.artifacts["dictionary[style=sunset]"] != first.artifacts["dictionary[style=sunset]"]
    # a label map put beside the reference later is read first: that is a change too
    shutil.copy(label_map, label_map.parents[1] / "images" / "ref_00.labels.png")
    assert _plan(path) == {"dictionary[style=sunset]": "input changed (ref_00.labels.png)"}


STYLE_NETS = city.pipeline_head(extra=city.SUNSET) + """\
  - {name: reconstruct, uses: reconstruct, inputs: {manifest: ingest.manifest}, params: {iterations: 3}}
  - {name: render, uses: render, inputs: {store: reconstruct.store, manifest: ingest.manifest}}
  - {name: scene_cache, uses: style_scene_cache, inputs: {store: reconstruct.store}}
  - {name: dictionary, uses: style_dictionary, partition: style, params: {semantic: false}}
  - name: stylize
    uses: stylize
    partition: style
    inputs: {store: reconstruct.store, dictionary: dictionary, scene_cache: scene_cache}
    params: {semantic: false}
  - {name: baseline2d, uses: baseline2d, partition: style, inputs: {views: render.views, dictionary: dictionary},
     params: {semantics: none}}
"""


def test_the_weights_found_through_the_environment_are_in_the_keys(tmp_path, tiny_city, monkeypatch):
    from fpgs_flow.engine.plan import Planner

    weights = tmp_path / "weights"
    weights.mkdir()
    for name in ("mlp_vgg_relu2_1.pth", "decoder_relu2_1_tcnn.pth"):  # stand-ins: only their digests are read
        (weights / name).write_bytes(name.encode())
    monkeypatch.setenv("FPGS_FLOW_WEIGHTS", str(weights))
    shutil.copytree(tiny_city, tmp_path / "ds")
    (tmp_path / "city.yaml").write_text(city.city_manifest())
    path = tmp_path / "pipeline.yaml"
    path.write_text(STYLE_NETS)

    def keys() -> dict[str, str]:
        planner = Planner(load_pipeline(path), read_only=True)
        return {t.id: t.key for s in planner.p.stages for t in planner.expand(s)}

    nets = {"dictionary[style=sunset]", "scene_cache[_]", "stylize[style=sunset]", "baseline2d[style=sunset]"}
    old = keys()
    decoder = weights / "decoder_relu2_1_tcnn.pth"
    decoder.write_bytes(b"another file under the same name")
    new = keys()
    # every stage that loads the style networks, and nothing else
    assert sorted(t for t in old if old[t] != new[t]) == sorted(nets)
    # the CNN VGG19 of the references is used when it is there: its arrival is a change of the dictionary
    (weights / "vgg_normalised.pth").write_bytes(b"cnn")
    newer = keys()
    assert sorted(t for t in new if new[t] != newer[t]) == ["baseline2d[style=sunset]", "dictionary[style=sunset]",
                                                            "stylize[style=sunset]"]


@needs_weights
def test_a_replaced_palette_ground_truth_reruns_the_evaluations(traced_runs):
    folder, *_ = traced_runs
    truth = sorted((folder / "ds" / "styles" / "sunset" / "test_views").glob("*.png"))[0]
    original = truth.read_bytes()
    try:
        truth.write_bytes(original + b"\0")
        planned = _plan(folder / "ws.yaml")
    finally:
        truth.write_bytes(original)
    assert {"evaluate[style=sunset]", "report[_]"} <= set(planned)
    assert any(t.startswith("evaluate_chunks[") for t in planned)
    assert planned["evaluate[style=sunset]"] == f"input changed ({truth.name})"
    assert not any(t.startswith(("render", "stylize", "dictionary", "baseline2d")) for t in planned)


# --- a corrupt input is not consumed ------------------------------------------------

BLOCKS = (city.pipeline_head() + city.block_stages("iterations: 3, densify_from: 100, sh_degree: 0, sky_points: 20")
          + "scheduler: {workers: 0}\n")


def _meta(artifact: Path) -> dict:
    return json.loads((artifact / "_meta.json").read_text())


def test_an_edited_blocks_json_is_refused_and_resume_rebuilds_it_first(tmp_path, tiny_city):
    (tmp_path / "city.yaml").write_text(city.city_manifest(tiny_city))
    path = tmp_path / "pipeline.yaml"
    path.write_text(BLOCKS)
    clean = run_pipeline(load_pipeline(path))
    assert clean.ok, clean.errors
    merged = clean.artifacts["merge[_]"]
    clean_files = _meta(merged)["outputs_files"]
    blocks = clean.artifacts["partition[_]"] / "blocks" / "blocks.json"
    text = blocks.read_text()
    edited = text.replace("0.", "1.", 1)
    assert edited != text
    blocks.write_text(edited)

    forced = run_pipeline(load_pipeline(path), force=["merge"])
    assert forced.statuses["merge[_]"] == "failed"
    error = forced.errors["merge[_]"]
    assert "\n" not in error and str(blocks) in error and "no longer matches its recorded digest" in error
    assert _meta(merged)["outputs_files"] == clean_files  # the clean result is kept, not replaced

    resumed = run_pipeline(load_pipeline(path), mode="resume")
    assert resumed.ok, resumed.errors
    assert resumed.ids("executed") == ["partition[_]"]
    assert blocks.read_text() == text  # rebuilt under its key, byte for byte
    assert verify_pipeline(load_pipeline(path)).ok
    assert _meta(merged)["outputs_files"] == clean_files
    assert run_pipeline(load_pipeline(path)).ids("executed") == []
    # forced again with the input intact, the merge rebuilds what it was
    again = run_pipeline(load_pipeline(path), force=["merge"])
    assert again.ids("executed") == ["merge[_]"] and _meta(merged)["outputs_files"] == clean_files


def test_a_same_size_edit_with_its_mtime_put_back_is_refused_and_a_touch_is_not(tmp_path):
    from support.engine_pipelines import make_pipeline

    path = make_pipeline(tmp_path / "p", blocks=2)
    first = run_pipeline(load_pipeline(path))
    assert first.ok, first.errors
    values = first.artifacts["source[_]"] / "values.json"
    st = values.stat()
    os.utime(values)  # a touch: the stat changes, the content does not (hashed once, then consumed)
    touched = run_pipeline(load_pipeline(path), force=["blocks"])
    assert touched.ok, touched.errors
    data = values.read_text()
    values.write_text(data.replace("1", "7", 1))  # same size
    os.utime(values, ns=(st.st_atime_ns, st.st_mtime_ns))
    edited = run_pipeline(load_pipeline(path), force=["blocks"])
    failed = sorted(edited.ids("failed"))
    assert failed and all(t.startswith("blocks[") for t in failed)
    assert all(f"{values} no longer matches its recorded digest" in edited.errors[t] for t in failed)
    resumed = run_pipeline(load_pipeline(path), mode="resume")
    assert resumed.ok and "source[_]" in resumed.ids("executed")
    assert values.read_text() == data
