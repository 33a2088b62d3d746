"""Issue 22, paths: commands delete only what fpgs-flow created, and paths
from pipeline.yaml stay inside the project unless explicitly allowed."""

from __future__ import annotations

import json
import logging
import os
from pathlib import Path
from types import SimpleNamespace

import pytest
from typer.testing import CliRunner

from fpgs_flow.cli.app import app
from fpgs_flow.engine.config import PipelineError, load_pipeline
from fpgs_flow.engine.execute import publish_results, run_pipeline
from fpgs_flow.engine.lock import WORKSPACE_MARKER, has_workspace_marker
from fpgs_flow.engine.workspace_contents import clean_workspace
from fpgs_flow.gaussians.ply import export_ply
from fpgs_flow.gaussians.store import GaussianStore, is_gaussian_store
from fpgs_flow.gaussians.synthetic import random_gaussians
from support.engine_pipelines import make_pipeline

runner = CliRunner()


def _error_lines(r) -> list[str]:
    return [ln for ln in r.output.splitlines() if ln.strip()]


def _user_folder(path: Path) -> Path:
    path.mkdir(parents=True)
    (path / "thesis.txt").write_text("years of work")
    return path


def _ply(tmp_path: Path, n: int = 20) -> Path:
    out = tmp_path / "in.ply"
    export_ply(random_gaussians(n, sh_degree=1).to_store(tmp_path / "src"), out)
    return out


def _set_workspace(path: Path, workspace: str) -> None:
    path.write_text(path.read_text().replace("workspace: ws", f"workspace: {workspace}"))


# ---------------------------------------------------------------- output folders


def test_import_ply_refuses_a_user_folder_and_keeps_its_files(tmp_path):
    ply, user = _ply(tmp_path), _user_folder(tmp_path / "docs")
    r = runner.invoke(app, ["import-ply", str(ply), "--out", str(user)])
    assert r.exit_code == 2
    lines = _error_lines(r)
    assert len(lines) == 1 and str(user) in lines[0] and "--overwrite" in lines[0]
    assert (user / "thesis.txt").read_text() == "years of work"
    assert sorted(p.name for p in user.iterdir()) == ["thesis.txt"]


def test_import_ply_replaces_a_store_and_overwrite_forces(tmp_path):
    ply = _ply(tmp_path, n=20)
    out = tmp_path / "store"
    assert runner.invoke(app, ["import-ply", str(ply), "--out", str(out)]).exit_code == 0
    assert runner.invoke(app, ["import-ply", str(ply), "--out", str(out)]).exit_code == 0  # its own store
    r = runner.invoke(app, ["import-ply", str(ply), "--out", str(out), "--overwrite"])
    assert r.exit_code == 0, r.output
    assert GaussianStore.open(out).n == 20
    # a bad .ply leaves the existing store as it was (written aside, swapped in)
    (tmp_path / "bad.ply").write_bytes(b"not a ply")
    r = runner.invoke(app, ["import-ply", str(tmp_path / "bad.ply"), "--out", str(out), "--overwrite"])
    assert r.exit_code == 1 and GaussianStore.open(out).n == 20
    assert not any(p.name.startswith(".store.tmp") for p in tmp_path.iterdir())
    # --overwrite is the explicit force for a folder that is not a store
    user = _user_folder(tmp_path / "docs")
    r = runner.invoke(app, ["import-ply", str(ply), "--out", str(user), "--overwrite"])
    assert r.exit_code == 0 and is_gaussian_store(user) and not (user / "thesis.txt").exists()


def test_store_create_replaces_only_stores(tmp_path):
    user = _user_folder(tmp_path / "docs")
    with pytest.raises(FileExistsError, match="not a Gaussian store"):
        GaussianStore.create(user, 10)
    assert (user / "thesis.txt").is_file()
    (tmp_path / "empty").mkdir()
    GaussianStore.create(tmp_path / "empty", 10)  # an empty folder is fine
    GaussianStore.create(tmp_path / "empty", 5)  # and a store is replaced by default
    assert GaussianStore.open(tmp_path / "empty").n == 5
    with pytest.raises(FileExistsError, match="already exists"):
        GaussianStore.create(tmp_path / "empty", 5, overwrite=False)
    GaussianStore.create(user, 3, force=True)
    assert GaussianStore.open(user).n == 3 and not (user / "thesis.txt").exists()
    (tmp_path / "file").write_text("x")
    with pytest.raises(FileExistsError):
        GaussianStore.create(tmp_path / "file", 3)


def test_export_refuses_to_clobber_files(tmp_path):
    store = random_gaussians(10, sh_degree=0).to_store(tmp_path / "s")
    target = tmp_path / "mine.ply"
    target.write_text("hand-made")
    r = runner.invoke(app, ["export", store.path, "--ply", str(target)])
    assert r.exit_code == 2 and len(_error_lines(r)) == 1 and "--overwrite" in r.output
    assert target.read_text() == "hand-made"
    r = runner.invoke(app, ["export", store.path, "--ply", str(target), "--splat", str(tmp_path / "x.splat"), "--overwrite"])
    assert r.exit_code == 0, r.output
    assert target.stat().st_size > 100 and (tmp_path / "x.splat").stat().st_size == 10 * 32
    r = runner.invoke(app, ["export", store.path, "--ply", str(tmp_path), "--overwrite"])  # a folder is never replaced
    assert r.exit_code == 2 and tmp_path.is_dir()


@pytest.mark.parametrize("args", [["synth", "city", "--size", "tiny"], ["synth", "drive", "--size", "tiny"],
                                  ["ingest", "nerfstudio", "."]])
def test_data_commands_refuse_a_user_folder(tmp_path, args):
    user = _user_folder(tmp_path / "docs")
    r = runner.invoke(app, [*args, "--out", str(user)])
    assert r.exit_code == 2 and len(_error_lines(r)) == 1 and str(user) in r.output and "--overwrite" in r.output
    assert sorted(p.name for p in user.iterdir()) == ["thesis.txt"]


def test_stylize_and_render_refuse_to_clobber(tmp_path):
    user = _user_folder(tmp_path / "o")
    (user / "store").mkdir()
    (user / "store" / "keep.bin").write_bytes(b"1")
    random_gaussians(10, sh_degree=0).to_store(tmp_path / "scene")
    r = runner.invoke(app, ["stylize", "--scene", str(tmp_path / "scene"), "--style", "x.png", "--out", str(user)])
    assert r.exit_code == 2 and str(user / "store") in r.output and (user / "store" / "keep.bin").is_file()
    (tmp_path / "m").mkdir()
    (tmp_path / "m" / "rgb.png").write_bytes(b"mine")
    r = runner.invoke(app, ["semantic-view", "--scene", str(tmp_path / "scene"), "--autoencoder", "a.pt",
                            "--manifest", "m", "--out", str(tmp_path / "m")])
    assert r.exit_code == 2 and "rgb.png" in r.output and (tmp_path / "m" / "rgb.png").read_bytes() == b"mine"


# ---------------------------------------------------------------- workspaces and clean


def test_cli_errors_have_one_boundary():
    """Every CLI module reports errors through fpgs_flow.cli.error_boundary (fail,
    report_error, guard): none prints its own "error: ..." line and exits."""
    import re

    import fpgs_flow.cli as cli

    folder = Path(cli.__file__).parent
    for src in sorted(folder.glob("*.py")):
        if src.name == "error_boundary.py":
            continue
        text = src.read_text()
        assert not re.search(r"""["']error:""", text), f"{src.name} writes its own error line"
        assert not re.search(r"typer\.Exit\(\s*2\s*\)", text), f"{src.name} exits with a usage error of its own"
    # the output checks' refusal is the boundary's one line
    from fpgs_flow.cli import error_boundary, outputs

    assert outputs.fail is error_boundary.fail


def test_run_marks_its_workspace_and_clean_needs_the_marker(tmp_path):
    path = make_pipeline(tmp_path / "proj")
    p = load_pipeline(path)
    assert run_pipeline(p).ok
    marker = json.loads((p.workspace / WORKSPACE_MARKER).read_text())
    assert marker["tool"] == "fpgs-flow" and marker["version"] and marker["created"]
    # a workspace from before the marker: clean refuses and deletes nothing
    (p.workspace / WORKSPACE_MARKER).unlink()
    before = sorted(str(q) for q in p.workspace.rglob("*"))
    r = runner.invoke(app, ["clean", str(path), "--all"])
    assert r.exit_code == 2 and len(_error_lines(r)) == 1
    assert WORKSPACE_MARKER in r.output and "fpgs-flow run" in r.output
    assert sorted(str(q) for q in p.workspace.rglob("*")) == before
    with pytest.raises(PipelineError):
        clean_workspace(p, everything=True)
    # the engine's layout is adopted by the next run, which adds the marker
    assert run_pipeline(load_pipeline(path)).ok and has_workspace_marker(p.workspace)
    r = runner.invoke(app, ["clean", str(path), "--all"])
    assert r.exit_code == 0 and not (p.workspace / "artifacts").exists()


def test_user_folder_as_workspace_is_refused(tmp_path):
    path = make_pipeline(tmp_path / "proj")
    user = _user_folder(tmp_path / "photos")
    (user / "artifacts").mkdir()
    (user / "artifacts" / "holiday.jpg").write_bytes(b"jpg")
    _set_workspace(path, str(user))
    for cmd in ("run", "clean", "plan"):
        r = runner.invoke(app, [cmd, str(path), "--all"] if cmd == "clean" else [cmd, str(path)])
        assert r.exit_code == 2 and len(_error_lines(r)) == 1, r.output
        assert f"{path}:1: workspace: {user}" in r.output and "not an fpgs-flow workspace" in r.output
    assert sorted(q.name for q in user.rglob("*")) == ["artifacts", "holiday.jpg", "thesis.txt"]  # no .lock either
    # an empty existing folder is fine
    (tmp_path / "empty").mkdir()
    path.write_text(path.read_text().replace(str(user), str(tmp_path / "empty")))
    assert run_pipeline(load_pipeline(path)).ok and has_workspace_marker(tmp_path / "empty")


def test_folder_with_only_fpgs_flow_files_is_adopted(tmp_path):
    """What a run that failed at once (a full disk) leaves in the workspace it
    began: the lock file, perhaps a broken marker or its temporary. Any other
    file makes it a user's folder."""
    path = make_pipeline(tmp_path / "proj")
    ws = tmp_path / "proj" / "ws"
    ws.mkdir()
    (ws / ".lock").write_text("")
    (ws / WORKSPACE_MARKER).write_text("")  # not valid: has_workspace_marker is False
    (ws / f"{WORKSPACE_MARKER}.tmp-123").write_text('{"to')
    assert load_pipeline(path).workspace == ws
    (ws / "notes.txt").write_text("mine")
    with pytest.raises(PipelineError, match="not an fpgs-flow workspace"):
        load_pipeline(path)
    (ws / "notes.txt").unlink()
    (ws / ".lock").unlink()
    (ws / ".lock").mkdir()  # a folder of that name is not fpgs-flow's lock file
    with pytest.raises(PipelineError, match="not an fpgs-flow workspace"):
        load_pipeline(path)
    (ws / ".lock").rmdir()
    assert run_pipeline(load_pipeline(path)).ok and has_workspace_marker(ws)


def test_engine_layout_without_marker_is_adopted_but_not_cleaned(tmp_path):
    path = make_pipeline(tmp_path / "proj")
    ws = tmp_path / "proj" / "ws"
    (ws / "artifacts" / "old" / "_" / "k").mkdir(parents=True)
    (ws / "artifacts" / "old" / "_" / "k" / "_meta.json").write_text('{"key": "k"}')  # fpgs-flow's: adopted
    (ws / "runs").mkdir()
    with pytest.raises(PipelineError, match="no .fpgs-flow-workspace marker"):
        clean_workspace(load_pipeline(path), everything=True)
    assert (ws / "artifacts" / "old" / "_" / "k").is_dir()


@pytest.mark.parametrize("workspace", ["/", "'~'", "~", "..", ".", "'~/..'", "link"])
def test_workspace_that_holds_the_project_or_home_is_refused(tmp_path, monkeypatch, workspace):
    home = tmp_path / "home"
    path = make_pipeline(home / "proj")
    monkeypatch.setenv("HOME", str(home))
    (home / "proj" / "link").symlink_to(home)  # a symlink to the home folder is the home folder
    _set_workspace(path, workspace)
    with pytest.raises(PipelineError, match=rf"^{path}:1: workspace: ") as exc:
        load_pipeline(path)
    assert len(str(exc.value).splitlines()) == 1


def test_workspace_home_is_refused_even_outside_the_project(tmp_path, monkeypatch):
    path = make_pipeline(tmp_path / "proj")
    monkeypatch.setenv("HOME", str(tmp_path / "me"))
    (tmp_path / "me").mkdir()
    _set_workspace(path, "'~'")
    with pytest.raises(PipelineError, match="home folder"):
        load_pipeline(path)


# ---------------------------------------------------------------- publish


@pytest.mark.parametrize("dest", ["../x/y.json", "/tmp/abs.json", "results/../../y.json", ".."])
def test_publish_outside_the_project_is_refused_at_load(tmp_path, dest):
    path = make_pipeline(tmp_path / "proj")
    path.write_text(path.read_text() + f"publish:\n  results/ok.json: merge.total.json\n  {dest}: merge.total.json\n")
    line = len(path.read_text().splitlines())
    with pytest.raises(PipelineError, match=rf"^{path}:{line}: publish\.{dest.replace('.', '[.]')}: ") as exc:
        load_pipeline(path)
    assert len(str(exc.value).splitlines()) == 1
    r = runner.invoke(app, ["plan", str(path)])  # plan reports it too
    assert r.exit_code == 2 and f"{path}:{line}: publish." in r.output
    assert not (tmp_path / "x").exists()


def test_publish_outside_project_opt_out(tmp_path):
    path = make_pipeline(tmp_path / "proj")
    path.write_text(path.read_text() + "publish_outside_project: true\npublish:\n  ../x/y.json: merge.total.json\n")
    res = run_pipeline(load_pipeline(path))
    assert res.ok
    link = tmp_path / "x" / "y.json"
    assert link.is_symlink() and json.loads(link.read_text())["total"] == 12
    path.write_text(path.read_text().replace("publish_outside_project: true", "publish_outside_project: 'yes'"))
    with pytest.raises(PipelineError, match=r"publish_outside_project: Input should be a valid boolean"):
        load_pipeline(path)


def test_publish_refuses_a_symlinked_folder_out_of_the_project(tmp_path):
    path = make_pipeline(tmp_path / "proj")
    (tmp_path / "elsewhere").mkdir()
    (tmp_path / "proj" / "results").symlink_to(tmp_path / "elsewhere")
    path.write_text(path.read_text() + "publish:\n  results/total.json: merge.total.json\n")
    with pytest.raises(PipelineError, match="outside the pipeline's folder"):
        load_pipeline(path)
    assert not any((tmp_path / "elsewhere").iterdir())


def test_publish_never_replaces_what_it_did_not_make(tmp_path, caplog):
    path = make_pipeline(tmp_path / "proj")
    path.write_text(path.read_text() + "publish:\n  r/file.json: merge.total.json\n  r/link.json: merge.total.json\n"
                    "  r/mine.json: merge.total.json\n")
    r = tmp_path / "proj" / "r"
    r.mkdir()
    (r / "file.json").write_text("user data")
    (tmp_path / "notes.txt").write_text("notes")
    (r / "link.json").symlink_to(tmp_path / "notes.txt")
    with caplog.at_level(logging.WARNING, logger="fpgs_flow.engine"):
        res = run_pipeline(load_pipeline(path))
    assert res.ok
    assert (r / "file.json").read_text() == "user data" and not (r / "file.json").is_symlink()
    assert os.readlink(r / "link.json") == str(tmp_path / "notes.txt")
    assert json.loads((r / "mine.json").read_text())["total"] == 12
    assert "is a link that does not point into the workspace" in caplog.text
    # its own link is re-pointed on the next run
    make_pipeline(tmp_path / "proj", scale=3)
    path.write_text(path.read_text() + "publish:\n  r/mine.json: merge.total.json\n")
    assert run_pipeline(load_pipeline(path)).ok
    assert json.loads((r / "mine.json").read_text())["total"] == 18


def test_publish_results_checks_formatted_partition_values(tmp_path, caplog):
    """A partition value that climbs out (``..``) is caught when the
    destination is formatted, even if it got past the load-time check."""
    path = make_pipeline(tmp_path / "proj")
    path.write_text(path.read_text() + "publish:\n  out/{style}/{style}/y.json: styled.styled.json\n")
    p = load_pipeline(path)
    art = p.workspace / "artifacts" / "styled" / "x" / "k"
    art.mkdir(parents=True)
    task = SimpleNamespace(id="styled[style=..]", artifact_dir=art, partition={"style": ".."})
    planner = SimpleNamespace(tasks={"styled": [task]})
    result = SimpleNamespace(statuses={task.id: "executed"})
    with caplog.at_level(logging.WARNING, logger="fpgs_flow.engine"):
        assert publish_results(p, planner, result) == {}
    assert "outside the pipeline's folder" in caplog.text
    assert not (tmp_path / "y.json").exists() and not (tmp_path / "proj" / "out").exists()


def test_workspace_that_cannot_be_inspected_is_one_line(tmp_path):
    path = make_pipeline(tmp_path / "proj")
    _set_workspace(path, "'" + "w" * 300 + "'")  # longer than a file name may be
    with pytest.raises(PipelineError, match=rf"^{path}:1: workspace: .* cannot be used: File name too long"):
        load_pipeline(path)
    (tmp_path / "proj" / "afile").write_text("x")
    _set_workspace(make_pipeline(tmp_path / "proj"), "afile")
    with pytest.raises(PipelineError, match="exists and is not a folder"):
        load_pipeline(path)
