"""A URL where only a folder is accepted (a dataset root or publish
destination), or a workspace URL of no object store, is refused in one line,
not taken as a local folder named ``s3:`` beside the pipeline. Object-store
workspaces themselves: tests/engine/test_object_store_workspace.py."""

from __future__ import annotations

import subprocess
import sys

import pytest

FPGS = [sys.executable, "-m", "fpgs_flow.cli"]
NOT_STORES = ["ftp://host/ws", "http://host/ws", "s3://", "s3://bucket/../ws"]


def _plan(path):
    return subprocess.run(FPGS + ["plan", str(path)], capture_output=True, text=True, cwd=path.parent)


@pytest.mark.parametrize("url", NOT_STORES)
def test_a_workspace_url_of_no_object_store_is_refused_in_one_line(tmp_path, url):
    path = tmp_path / "pipeline.yaml"
    path.write_text(f"workspace: {url}\nstages: []\n")
    out = _plan(path)
    assert out.returncode == 2
    line, = out.stderr.strip().splitlines()
    assert "pipeline.yaml:1: workspace" in line and url in line, line
    assert not any(tmp_path.rglob("*:")), "a local folder named after the scheme was made"


def test_a_file_url_workspace_is_the_local_folder(tmp_path):
    path = tmp_path / "pipeline.yaml"
    path.write_text(f"workspace: file://{tmp_path / 'ws'}\nstages: []\n")
    from fpgs_flow.engine.config import load_pipeline

    p = load_pipeline(path)
    assert p.remote is None and p.workspace == (tmp_path / "ws").resolve()


def test_a_url_dataset_root_and_publish_destination_are_refused(tmp_path):
    (tmp_path / "d.yaml").write_text("name: d\nreader: colmap\nroot: ftp://host/city\n")
    (tmp_path / "p.yaml").write_text("workspace: ws\ndataset: d.yaml\nstages: []\n")
    line, = _plan(tmp_path / "p.yaml").stderr.strip().splitlines()
    assert "d.yaml line 3" in line and "ftp://host/city" in line and "only the workspace" in line
    (tmp_path / "q.yaml").write_text(
        "workspace: ws\nplugins: []\nstages:\n  - {name: s, uses: synth}\npublish:\n  gs://b/x: s.dataset\n")
    out = _plan(tmp_path / "q.yaml")
    assert out.returncode == 2 and "gs://b/x" in out.stderr and "only the workspace" in out.stderr, out.stderr
