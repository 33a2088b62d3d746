"""Workers that mount the workspace at another path (FPGS_FLOW_PATH_MAP):
every path a task is handed is mapped to the worker's prefix."""

from __future__ import annotations

import json
import os
from pathlib import Path

import pytest

from fpgs_flow.engine.config import load_pipeline
from fpgs_flow.engine.execute import run_pipeline
from fpgs_flow.engine.worker_paths import ENV, map_path, parse_path_map

PLUGIN = '''
import json
from pathlib import Path
from fpgs_flow.engine import StageContext, stage


@stage("pm_first", version="1", outputs=["where.json"])
def first(ctx: StageContext) -> None:
    ctx.output("where.json").write_text(json.dumps({"out": str(ctx.out_dir.parent)}))


@stage("pm_second", version="1", inputs=["first"], outputs=["where.json"])
def second(ctx: StageContext) -> None:
    src = Path(ctx.inputs["first"]) / "where.json"
    ctx.output("where.json").write_text(json.dumps({"input": str(src), "read": json.loads(src.read_text())["out"]}))
'''


def _project(folder: Path) -> Path:
    folder.mkdir(parents=True)
    (folder / "pm_stages.py").write_text(PLUGIN)
    path = folder / "pipeline.yaml"
    path.write_text("workspace: ws\nplugins: [pm_stages]\nstages:\n"
                    "  - {name: first, uses: pm_first}\n"
                    "  - {name: second, uses: pm_second, inputs: {first: first}}\n")
    return path


def test_parse_path_map_orders_longest_first_and_refuses_bad_pairs():
    pairs = parse_path_map(f"/a=/x{os.pathsep}/a/b=/y{os.pathsep}")
    assert pairs == [("/a/b", "/y"), ("/a", "/x")]
    assert map_path("/a/b/c", pairs) == "/y/c" and map_path("/a/c", pairs) == "/x/c"
    assert map_path("/ab/c", pairs) == "/ab/c"  # a prefix is a whole folder name
    for bad in ("/a", "a=/b", "/a=b"):
        with pytest.raises(ValueError, match=ENV):
            parse_path_map(bad)


def test_a_worker_with_a_path_map_reads_and_writes_under_its_own_prefix(tmp_path, monkeypatch):
    """The client plans with the project at ``real``; the worker's map sends
    every path of its tasks to ``mount`` (the same folder, as a worker's own
    mount point would be): the stages see only ``mount`` paths, and the run
    is cached for the client afterwards."""
    real = tmp_path / "real"
    pipeline = _project(real / "proj")
    mount = tmp_path / "mount"
    mount.symlink_to(real)

    monkeypatch.setenv(ENV, f"{real}={mount}")
    res = run_pipeline(load_pipeline(pipeline))
    assert sorted(res.ids("executed")) == ["first[_]", "second[_]"], res.reasons
    second = json.loads((res.artifacts["second[_]"] / "where.json").read_text())
    assert second["input"].startswith(str(mount) + "/") and second["read"].startswith(str(mount) + "/")

    monkeypatch.delenv(ENV)
    assert run_pipeline(load_pipeline(pipeline)).ids("executed") == []  # the client sees it as cached
    res = run_pipeline(load_pipeline(pipeline), force=["second"])  # without a map: the client's paths
    second = json.loads((res.artifacts["second[_]"] / "where.json").read_text())
    assert second["input"].startswith(str(real) + "/")
