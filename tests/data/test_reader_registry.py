"""The reader registry (fpgs_flow.data.readers) and the worked example of
docs/datasets.md ("Adding a dataset reader"): the page's posed_folder reader,
written into a temporary folder and registered only through a pipeline's
plugins: list or an entry point, ingests through the CLI and runs through a
pipeline; no file of fpgs-flow is touched."""

from __future__ import annotations

import ast
import csv
import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from fpgs_flow.data.ingest import dataset_files, ingest
from fpgs_flow.data.manifest import load_manifest
from fpgs_flow.data.readers import (
    DatasetReader,
    ReaderOptions,
    detect_reader,
    get_reader,
    load_readers,
    reader_names,
    register_reader,
)
from support.doc_examples import examples_of

ROOT = Path(__file__).resolve().parents[2]
MATRIX = [f"m{r}{c}" for r in range(3) for c in range(4)]
doc_example = examples_of("datasets.md")


def _cli(*args: str, cwd: Path, pythonpath: Path | None = None) -> subprocess.CompletedProcess:
    env = {**os.environ, "PYTHONPATH": os.pathsep.join(filter(None, [str(pythonpath or ""), os.environ.get("PYTHONPATH", "")]))}
    return subprocess.run([sys.executable, "-m", "fpgs_flow.cli", *args], cwd=cwd, env=env, capture_output=True, text=True,
                          timeout=900)


@pytest.fixture(scope="module")
def city_manifest(tiny_city, tmp_path_factory):
    """The tiny city read by the COLMAP reader: the truth the posed folder is made from."""
    return ingest("colmap", tiny_city, tmp_path_factory.mktemp("colmap") / "m")


def posed_folder(folder: Path, city: Path, manifest) -> Path:
    """A posed-images folder of the tiny city: its images and a poses.csv
    written from the COLMAP reader's cameras."""
    (folder / "images").mkdir(parents=True)
    with open(folder / "poses.csv", "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["image", "fx", "fy", "cx", "cy", *MATRIX])
        for r in manifest.frame_rows():
            shutil.copy(city / r["image_path"], folder / r["image_path"])
            m = np.reshape(r["cam_to_world"], (4, 4))[:3].reshape(-1)
            w.writerow([r["image_path"], *(repr(float(v)) for v in (r["fx"], r["fy"], r["cx"], r["cy"], *m))])
    return folder


def plugin_site(folder: Path, module: str = "posed_folder", code: str | None = None) -> Path:
    """An installed plugin package as importlib.metadata sees one: the module
    and a dist-info folder whose entry_points.txt names it in fpgs_flow.readers."""
    folder.mkdir(parents=True, exist_ok=True)
    (folder / f"{module}.py").write_text(doc_example("posed_folder.py") if code is None else code)
    info = folder / f"{module}_plugin-0.1.dist-info"
    info.mkdir()
    (info / "METADATA").write_text(f"Metadata-Version: 2.1\nName: {module}-plugin\nVersion: 0.1\n")
    (info / "entry_points.txt").write_text(f"[fpgs_flow.readers]\n{module} = {module}\n")
    return folder


def test_the_builtins_are_registered_with_their_options():
    readers = load_readers()
    assert {"colmap", "kitti360", "nerfstudio"} <= set(readers)
    assert set(readers["colmap"].options.model_fields) == {"test_every", "undistort", "cache_dir", "images_dir"}
    assert set(readers["kitti360"].options.model_fields) == {"test_every", "sequence", "frames", "cameras"}
    assert set(readers["nerfstudio"].options.model_fields) == {"test_every", "undistort", "cache_dir", "transforms"}
    assert [r.per_sequence for r in (readers["colmap"], readers["kitti360"], readers["nerfstudio"])] == [False, True, False]


def test_no_caller_names_a_reader():
    """Adding a reader edits no ingest code, stage, CLI, init or manifest
    check: none of them holds a reader's name as a string."""
    names = {"colmap", "kitti360", "nerfstudio"}
    for rel in ("fpgs_flow/data/ingest.py", "stages/ingest.py", "fpgs_flow/cli/data.py", "fpgs_flow/scaffold/project.py",
                "fpgs_flow/data/dataset_spec.py"):
        tree = ast.parse((ROOT / rel).read_text())
        docstrings = {id(n.body[0].value) for n in ast.walk(tree)
                      if isinstance(n, (ast.Module, ast.FunctionDef, ast.ClassDef)) and n.body
                      and isinstance(n.body[0], ast.Expr) and isinstance(n.body[0].value, ast.Constant)}
        # a .ply's trainer is also called nerfstudio: Literal["inria", "gsplat", "nerfstudio"]
        ply_formats = {id(c) for n in ast.walk(tree) if isinstance(n, ast.Subscript)
                       for c in ast.walk(n.slice) if isinstance(c, ast.Constant)
                       and any(isinstance(x, ast.Constant) and x.value == "inria" for x in ast.walk(n.slice))}
        named = [n.value for n in ast.walk(tree) if isinstance(n, ast.Constant) and n.value in names
                 and id(n) not in docstrings | ply_formats]
        if rel == "fpgs_flow/data/ingest.py":
            named.remove("kitti360")  # ingest_sequences' default: the KITTI-360 shorthand its callers use
        assert not named, f"{rel} names reader(s) {named}"


def test_the_docs_reader_ingests_via_the_cli_registered_by_an_entry_point(tmp_path, tiny_city, city_manifest):
    site = plugin_site(tmp_path / "site")
    data = posed_folder(tmp_path / "garden", tiny_city, city_manifest)
    r = _cli("ingest", "--help", cwd=tmp_path, pythonpath=site)
    assert r.returncode == 0 and "posed_folder" in r.stdout, r.stdout + r.stderr
    r = _cli("ingest", "posed_folder", "--help", cwd=tmp_path, pythonpath=site)
    assert "--poses" in r.stdout and "--test-every" in r.stdout, r.stdout
    r = _cli("ingest", "posed_folder", str(data), "--out", str(tmp_path / "m"), "--test-every", "4", cwd=tmp_path,
             pythonpath=site)
    assert r.returncode == 0, r.stdout + r.stderr
    assert "16 frames (12 train, 4 test)" in r.stdout, r.stdout
    m = load_manifest(tmp_path / "m")
    assert m.info["reader"] == "posed_folder"
    truth = {row["image_path"]: row for row in city_manifest.frame_rows()}
    for row in m.frame_rows():
        want = truth[row["image_path"]]
        assert (row["width"], row["height"]) == (want["width"], want["height"])  # decoded by the checker
        np.testing.assert_allclose(row["cam_to_world"], want["cam_to_world"], atol=1e-12)
        np.testing.assert_allclose([row[k] for k in ("fx", "fy", "cx", "cy")], [want[k] for k in ("fx", "fy", "cx", "cy")])

    # bad input: one line naming the file and the image; the earlier manifest is kept
    table = (data / "poses.csv").read_text().splitlines()
    cells = table[3].split(",")
    cells[5] = "nan"  # m00
    (data / "poses.csv").write_text("\n".join(table[:3] + [",".join(cells)] + table[4:]) + "\n")
    r = _cli("ingest", "posed_folder", str(data), "--out", str(tmp_path / "m"), cwd=tmp_path, pythonpath=site)
    assert r.returncode == 1 and "Traceback" not in r.stderr
    line = r.stderr.strip().splitlines()[-1]
    assert "poses.csv (images/" in line and "NaN" in line, r.stderr
    assert load_manifest(tmp_path / "m").n_frames == 16
    r = _cli("ingest", "posed_folder", str(data), "--out", str(tmp_path / "m2"), "--poses", "missing.csv", cwd=tmp_path,
             pythonpath=site)
    assert r.returncode == 1 and "missing.csv: pose table not found" in r.stderr, r.stderr


def test_init_writes_a_loadable_pipeline_for_the_docs_reader(tmp_path, tiny_city, city_manifest, monkeypatch):
    site = plugin_site(tmp_path / "site")
    posed_folder(tmp_path / "garden", tiny_city, city_manifest)
    (tmp_path / "styles" / "sunset").mkdir(parents=True)
    shutil.copy(next((tiny_city / "styles").rglob("*.png")), tmp_path / "styles" / "sunset" / "ref.png")
    # no DINO weights: semantic matching off, whatever this machine holds (restored after the test)
    monkeypatch.setenv("FPGS_FLOW_WEIGHTS", str(tmp_path / "no_weights"))
    monkeypatch.setenv("FPGS_FLOW_CACHE", str(tmp_path / "no_cache"))
    r = _cli("init", "--dataset", "garden", "--styles", "styles", "--out", "garden.yaml", cwd=tmp_path, pythonpath=site)
    assert r.returncode == 0, r.stdout + r.stderr
    assert "reader: posed_folder\n" in (tmp_path / "data_manifests" / "garden.yaml").read_text()
    assert "next: fpgs-flow run garden.yaml" in r.stdout
    r = _cli("plan", "garden.yaml", cwd=tmp_path, pythonpath=site)
    assert r.returncode == 0 and "ingest[_]" in r.stdout + r.stderr, r.stdout + r.stderr
    # named, not detected; a reader that does not know the folder says what it looked for
    r = _cli("init", "--dataset", "garden", "--reader", "colmap", "--styles", "styles", "--out", "c.yaml", cwd=tmp_path,
             pythonpath=site)
    assert r.returncode == 2 and "--dataset" in r.stderr and "no sparse/ there; is it a colmap dataset folder?" in r.stderr


def test_the_docs_pipeline_runs_with_the_reader_as_its_only_plugin(tmp_path, tiny_city, city_manifest):
    project = tmp_path / "project"
    project.mkdir()
    (project / "posed_folder.py").write_text(doc_example("posed_folder.py"))
    (project / "pipeline.yaml").write_text(doc_example("posed_pipeline.yaml"))
    (project / "garden.yaml").write_text(doc_example("garden.yaml"))
    posed_folder(project / "garden", tiny_city, city_manifest)
    r = _cli("run", "pipeline.yaml", cwd=project)
    assert r.returncode == 0, r.stdout + r.stderr

    def last_run() -> dict:
        return json.loads(max((project / "ws" / "runs").glob("*.json")).read_text())

    tasks = last_run()["tasks"]
    assert {t: v["status"] for t, v in tasks.items()} == {
        "ingest[_]": "executed", "partition[_]": "executed", "reconstruct[_]": "executed", "render[_]": "executed"}
    art = project / "ws" / "artifacts"
    # recorded against the pipeline's folder (project:garden): resolved as the pipeline resolves it
    m = load_manifest(next((art / "ingest" / "_").iterdir()) / "manifest", project=project)
    assert m.info["reader"] == "posed_folder" and m.n_frames == 16
    assert [r["split"] for r in m.frame_rows()].count("test") == 4  # the manifest's test_every: 4
    assert json.loads((next((art / "partition" / "_").iterdir()) / "blocks" / "blocks.json").read_text())
    views = next((art / "render" / "_").iterdir()) / "views.parquet"
    assert views.is_file()

    # the reader's file list keys the ingest: nothing changed, nothing runs; a
    # pose edited, the ingest runs again (and what depends on it)
    assert _cli("run", "pipeline.yaml", cwd=project).returncode == 0
    assert {v["status"] for v in last_run()["tasks"].values()} == {"cached"}
    table = project / "garden" / "poses.csv"
    lines = table.read_text().splitlines()
    lines[1] += "0"  # a trailing zero on its last number: the same pose, other bytes
    table.write_text("\n".join(lines) + "\n")
    assert _cli("run", "pipeline.yaml", cwd=project).returncode == 0
    assert last_run()["tasks"]["ingest[_]"]["status"] == "executed"


@pytest.fixture()
def own_registry(monkeypatch):
    """A copy of the registry for this test: what it registers goes with it."""
    import fpgs_flow.data.readers as readers

    monkeypatch.setattr(readers, "_REGISTRY", dict(load_readers()))
    yield
    sys.modules.pop("posed_folder", None)


def test_lookups_detection_and_errors(tmp_path, tiny_city, city_manifest, own_registry):
    import importlib

    sys.path.insert(0, str(plugin_site(tmp_path / "site")))
    try:
        importlib.import_module("posed_folder")  # as a pipeline's plugins: list does
        data = posed_folder(tmp_path / "garden", tiny_city, city_manifest)
        assert "posed_folder" in reader_names() and detect_reader(data) == "posed_folder"
        # the file list: the table and the images it names, nothing else
        (data / "notes.txt").write_text("not read")
        files = dataset_files("posed_folder", data)
        assert files[0] == data / "poses.csv" and len(files) == 17 and data / "notes.txt" not in files
        # built-ins first: a COLMAP folder that also has a poses.csv stays COLMAP
        both = tmp_path / "both"
        shutil.copytree(tiny_city, both)
        shutil.copy(data / "poses.csv", both / "poses.csv")
        assert detect_reader(both) == "colmap"
        with pytest.raises(ValueError, match=r"cannot tell the dataset format \(no transforms.json, "
                                             r"calibration/perspective.txt, sparse/ or poses.csv\)"):
            detect_reader(tmp_path)
        with pytest.raises(ValueError, match=r"reader posed_folder, option 'poses': Input should be a valid string"):
            ingest("posed_folder", data, tmp_path / "m", poses=3)
        with pytest.raises(ValueError, match=r"reader posed_folder has no option 'images_dir' \(it takes test_every, poses\)"):
            ingest("posed_folder", data, tmp_path / "m", images_dir="x")
        with pytest.raises(ValueError, match=r"unknown reader 'posed'; choose one of colmap, kitti360, nerfstudio, posed_folder"):
            get_reader("posed")
        # a dataset manifest names a reader that is registered
        (tmp_path / "ds.yaml").write_text("name: g\nreader: posed\nroot: garden\n")
        from fpgs_flow.data.dataset_spec import load_dataset_spec

        with pytest.raises(ValueError, match=r"ds.yaml line 2: field 'reader': .*unknown reader 'posed'"):
            load_dataset_spec(tmp_path / "ds.yaml")
        (tmp_path / "ds.yaml").write_text("name: g\nreader: posed_folder\nroot: garden\n")
        assert load_dataset_spec(tmp_path / "ds.yaml")["reader"] == "posed_folder"
    finally:
        sys.path.remove(str(tmp_path / "site"))


#: class attributes of a reader declaration (beside summary and layout) and how registering it fails
BAD_DECLARATIONS = [
    ({}, TypeError, "needs a class attribute 'name'"),
    ({"name": "Posed"}, ValueError, "lower case letters"),
    ({"name": "no_sequence", "per_sequence": True}, TypeError, "its options need a 'sequence' field"),
    ({"name": "colmap"}, ValueError, "reader 'colmap' is registered twice"),
    ({"name": "bad_options", "options": dict}, TypeError, "options must be a ReaderOptions subclass"),
]


def test_a_declaration_is_checked_when_it_is_registered(own_registry):
    for attributes, error, message in BAD_DECLARATIONS:
        declared = type("Declared", (DatasetReader,), {"summary": "x", "layout": "x", **attributes})
        with pytest.raises(error, match=message):
            register_reader(declared)
    assert "no_sequence" not in load_readers() and ReaderOptions.model_fields["test_every"].default == 8


def test_a_broken_plugin_is_named_and_leaves_the_others_working(tmp_path, tiny_city, city_manifest):
    site = plugin_site(tmp_path / "site", "broken_reader", code="import not_a_module_anywhere\n")
    r = _cli("ingest", "colmap", str(tiny_city), "--out", str(tmp_path / "m"), cwd=tmp_path, pythonpath=site)
    assert r.returncode == 0, r.stderr
    r = _cli("ingest", "broken_reader", str(tiny_city), "--out", str(tmp_path / "m2"), cwd=tmp_path, pythonpath=site)
    assert r.returncode == 2  # no such command
    code = "from fpgs_flow.data.readers import get_reader\ntry:\n    get_reader('broken_reader')\nexcept ValueError as e:\n    print(e)\n"
    env = {**os.environ, "PYTHONPATH": str(site)}
    out = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, timeout=300).stdout
    assert "broken_reader = broken_reader failed to import (ModuleNotFoundError: No module named 'not_a_module_anywhere')" in out, out


def test_the_stage_refuses_a_param_its_reader_does_not_take(tmp_path, tiny_city):
    from fpgs_flow.engine.config import load_pipeline
    from fpgs_flow.engine.execute import run_pipeline

    # the dataset manifest's fields serve every reader: a frames window is KITTI-360's, dropped for COLMAP
    (tmp_path / "city.yaml").write_text(f"name: city\nreader: colmap\nroot: {tiny_city}\nsequences: ['0']\nframes: '0:3'\n")
    stage = "workspace: ws\ndataset: city.yaml\nstages:\n  - name: ingest\n    uses: ingest\n"
    (tmp_path / "pipeline.yaml").write_text(stage + "    params: {frames: '0:3'}\n")
    assert not run_pipeline(load_pipeline(tmp_path / "pipeline.yaml")).ok
    record = json.loads(max((tmp_path / "ws" / "runs").glob("*.json")).read_text())
    assert record["tasks"]["ingest[_]"]["error"] == ("StageError: ingest: reader colmap takes no frames "
                                                      "(its options: test_every, undistort, cache_dir, images_dir)")
    (tmp_path / "pipeline.yaml").write_text(stage)
    assert run_pipeline(load_pipeline(tmp_path / "pipeline.yaml")).ok
