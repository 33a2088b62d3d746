"""Cases the hostile round (tools/hostile_round.py) found after the fixes of
issue 37, each at its mechanism: a scheduler address dask cannot parse, a
control character in a path, a plugin whose import raises, an artifact that
``clean`` cannot move away, and a refused ingest that left its folder."""

from __future__ import annotations

import os

import pytest
from typer.testing import CliRunner

from fpgs_flow.cli.app import app
from fpgs_flow.engine.config import load_pipeline
from fpgs_flow.engine.execute import run_pipeline
from fpgs_flow.engine.workspace_contents import clean_workspace
from support.engine_pipelines import artifact_digests, make_pipeline

runner = CliRunner()


def _one_line(result) -> str:
    out = result.output.strip()
    assert "Traceback" not in out and "\n" not in out, out
    return out


def test_a_scheduler_address_dask_cannot_parse_is_one_line_before_anything_runs(tmp_path):
    path = make_pipeline(tmp_path / "p")
    r = runner.invoke(app, ["run", str(path), "--scheduler", "not a url"])
    assert r.exit_code == 2
    assert "'not a url' is not a dask scheduler address (tcp://HOST:PORT)" in _one_line(r)
    assert not (tmp_path / "p" / "ws").exists()


@pytest.mark.parametrize("name", ["ws\nx", "ws\tx", "w\x1bs"])
def test_a_control_character_in_the_workspace_is_refused(tmp_path, name):
    path = make_pipeline(tmp_path / "p")
    text = path.read_text()
    path.write_text(text.replace(text.splitlines()[0], f"workspace: {name!r}".replace("'", '"'), 1))
    r = runner.invoke(app, ["plan", str(path)])
    assert r.exit_code == 2 and "holds the control character" in _one_line(r)


def test_a_plugin_whose_import_raises_is_named_in_one_line(tmp_path):
    path = make_pipeline(tmp_path / "p")
    (tmp_path / "p" / "boom_plugin.py").write_text("raise RuntimeError('boom at import')\n")
    path.write_text(path.read_text().replace("plugins: [engine_stages]", "plugins: [engine_stages, boom_plugin]"))
    r = runner.invoke(app, ["plan", str(path)])
    assert r.exit_code == 2
    assert "cannot import plugin: boom_plugin: RuntimeError: boom at import" in _one_line(r)


def test_clean_keeps_whole_an_artifact_it_cannot_move_away(tmp_path, monkeypatch):
    path = make_pipeline(tmp_path / "p")
    assert run_pipeline(load_pipeline(path)).ok
    before = artifact_digests(tmp_path / "p" / "ws")
    real = os.replace

    def refuse(src, dst):  # what an immutable partition folder does to the rename
        if ".old-clean-" in str(dst):
            raise PermissionError(1, "Operation not permitted")
        return real(src, dst)

    monkeypatch.setattr(os, "replace", refuse)
    res = clean_workspace(load_pipeline(path), everything=True)
    monkeypatch.undo()
    assert res.removed == 0 and res.kept and all("could not be removed: Operation not permitted" in why for _, why in res.kept)
    assert artifact_digests(tmp_path / "p" / "ws") == before  # nothing half deleted
    again = run_pipeline(load_pipeline(path), mode="resume")
    assert again.ok and not again.ids("executed")


def test_a_refused_ingest_leaves_no_folder_and_the_corrected_command_writes(tmp_path):
    from fpgs_flow.samples.city import generate_city

    ds = tmp_path / "ds"
    generate_city(ds, "tiny", 0)
    cameras = ds / "sparse" / "0" / "cameras.txt"
    binary = ds / "sparse" / "0" / "cameras.bin"
    target = binary if binary.exists() else cameras
    good = target.read_bytes()
    target.write_bytes(good[: len(good) // 2])  # truncated: refused
    out = tmp_path / "manifest_out"
    r = runner.invoke(app, ["ingest", "colmap", str(ds), "--out", str(out)])
    assert r.exit_code != 0 and "Traceback" not in r.output
    assert not out.exists()
    target.write_bytes(good)
    r = runner.invoke(app, ["ingest", "colmap", str(ds), "--out", str(out)])
    assert r.exit_code == 0, r.output
    assert (out / "dataset.json").is_file()


def test_a_short_write_without_errno_says_the_disk_is_probably_full():
    # numpy's ndarray.tofile on a full disk raises OSError("N requested and M written"), no errno
    from fpgs_flow.os_failures import describe_error, with_path

    exc = with_path(OSError("4800 requested and 992 written"), "city/depths/0000.npy")
    assert describe_error(exc) == "no space left on device? only 992 of 4800 items were written while writing city/depths/0000.npy"
    assert describe_error(OSError("something else")) == "OSError: something else"
