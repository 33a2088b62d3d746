"""The engine knows no domain (issue 18, item 3): importing it loads nothing
of the data side, the stages or the science packages; partition dimensions are
declared by stages and plugins; stage types come through an entry-point group."""

from __future__ import annotations

import json
import subprocess
import sys
import textwrap
from importlib.metadata import EntryPoint, entry_points
from pathlib import Path

import pytest

from fpgs_flow.engine import discovery
from fpgs_flow.engine.config import PipelineError, load_pipeline
from fpgs_flow.engine.execute import run_pipeline
from fpgs_flow.engine.runrecord import latest_record
from fpgs_flow.engine.task_states import TaskStatus

ENGINE = Path(__file__).resolve().parents[2] / "fpgs_flow" / "engine"

#: packages the engine must not import: the data side, the stage modules and
#: everything scientific
FORBIDDEN = (
    "stages", "fpgs_flow.data", "fpgs_flow.gaussians", "fpgs_flow.style", "fpgs_flow.semantics",
    "fpgs_flow.recon", "fpgs_flow.blocks", "fpgs_flow.dynamic", "fpgs_flow.evaluation", "fpgs_flow.imagefiles",
    "torch", "zarr", "numpy", "cv2", "numba", "scipy", "pycolmap", "gsplat", "plyfile",
)
# What the engine's modules import is the import-linter contract "the engine
# knows no domain" (pyproject.toml, tests/architecture/test_layers.py); here: importing
# them loads none of those packages, not even through a library.


def test_importing_every_engine_module_loads_no_domain_package():
    code = textwrap.dedent(f"""
        import importlib, pkgutil, sys
        import fpgs_flow.engine as e
        for m in pkgutil.iter_modules(e.__path__):
            importlib.import_module("fpgs_flow.engine." + m.name)
        bad = sorted(n for n in sys.modules if any(n == f or n.startswith(f + ".") for f in {FORBIDDEN!r}))
        print(",".join(bad))
    """)
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == ""


def test_engine_modules_stay_small():
    sizes = {p.name: len(p.read_text().splitlines()) for p in ENGINE.glob("*.py")}
    assert max(sizes.values()) <= 400, sizes


# ---------------------------------------------------------------------------
# a plugin's own plan-time dimension

PLUGIN = '''
import json
from pathlib import Path

from fpgs_flow.engine import StageContext, dimension, stage


@dimension("camera", key="cameras", schema=list[str] | None, missing="the pipeline lists no cameras")
def cameras(src):
    """Each camera stands for its calibration file beside the pipeline."""
    return {{name: [src.base / "calib" / f"{{name}}.txt"] for name in (src.value or [])}}


@stage("{name}_cam", version="1", outputs=["out.json"], partitioning=("camera", "camera_style"))
def per_camera(ctx: StageContext) -> None:
    calib = [Path(p).read_text() for p in ctx.partition_files["camera"]]
    ctx.output("out.json").write_text(json.dumps({{"partition": dict(ctx.partition), "calib": calib}}))
'''


def _camera_project(folder: Path, name: str, cameras: list[str], partition: str = "camera") -> Path:
    """A pipeline of one stage partitioned by the plugin's camera dimension.
    (One plugin module name for every test: a dimension is registered once
    per process, and the provider reads the calibration beside each pipeline.)"""
    folder.mkdir(parents=True, exist_ok=True)
    (folder / f"{name}.py").write_text(PLUGIN.format(name=name))
    (folder / "calib").mkdir(exist_ok=True)
    for cam in cameras:
        (folder / "calib" / f"{cam}.txt").write_text(f"K of {cam}")
    (folder / "styles").mkdir(exist_ok=True)
    (folder / "styles" / "red.png").write_bytes(b"red")
    (folder / "styles" / "blue.png").write_bytes(b"blue")
    path = folder / "pipeline.yaml"
    path.write_text(
        f"workspace: ws\nplugins: [{name}]\nstyles: styles\ncameras: {json.dumps(cameras)}\n"
        f"stages:\n  - name: cam\n    uses: {name}_cam\n    partition: {partition}\n"
    )
    return path


def test_a_plugin_dimension_runs_one_task_per_value(tmp_path):
    path = _camera_project(tmp_path, "cam_plugin", ["left", "right", "top"])
    p = load_pipeline(path)
    assert list(p.partition_values["camera"]) == ["left", "right", "top"]
    res = run_pipeline(p)
    assert sorted(res.ids("executed")) == ["cam[camera=left]", "cam[camera=right]", "cam[camera=top]"]
    out = json.loads((res.artifacts["cam[camera=right]"] / "out.json").read_text())
    assert out == {"partition": {"camera": "right"}, "calib": ["K of right"]}
    # the statuses are an enum, the run record keeps the plain words
    assert all(isinstance(s, TaskStatus) for s in res.statuses.values())
    rec = json.loads((p.workspace / "runs" / f"{res.run_id}.json").read_text())
    assert {t["status"] for t in rec["tasks"].values()} == {"executed"}
    assert latest_record(p.workspace)["summary"]["executed"] == 3

    assert run_pipeline(load_pipeline(path)).ids("executed") == []  # cached
    # a value's files are fingerprinted into its key: only that camera runs again
    (tmp_path / "calib" / "top.txt").write_text("K of top, recalibrated")
    again = run_pipeline(load_pipeline(path))
    assert again.ids("executed") == ["cam[camera=top]"]
    assert again.reasons["cam[camera=top]"].startswith("input changed")


def test_a_plugin_dimension_combines_with_style_spelled_as_a_list(tmp_path):
    path = _camera_project(tmp_path, "cam_plugin", ["left", "right"], partition="[camera, style]")
    p = load_pipeline(path)
    assert p.stage("cam").partition == "camera_style" and p.stage("cam").dims == ("camera", "style")
    res = run_pipeline(p, dry_run=True)
    assert sorted(res.statuses) == [
        "cam[camera=left,style=blue]", "cam[camera=left,style=red]",
        "cam[camera=right,style=blue]", "cam[camera=right,style=red]",
    ]
    assert set(res.statuses.values()) == {TaskStatus.WOULD_RUN}
    assert not (p.workspace / "runs").exists()  # a plan writes nothing


def test_a_plugin_dimension_without_values_is_a_one_line_error(tmp_path):
    path = _camera_project(tmp_path, "cam_plugin", [])
    with pytest.raises(PipelineError, match=r"pipeline\.yaml:\d+: stages\[0\]\.partition: partitioned per camera "
                                            r"but the pipeline lists no cameras$"):
        load_pipeline(path)
    path.write_text(path.read_text().replace("cameras: []", "cameras: 7"))
    with pytest.raises(PipelineError, match=r"pipeline\.yaml:4: cameras: "):
        load_pipeline(path)


def test_a_badly_spelt_partitioning_names_the_field(tmp_path):
    path = _camera_project(tmp_path, "cam_plugin", ["left"], partition="Camera-Style")
    with pytest.raises(PipelineError, match=r"stages\[0\]\.partition: .*joined by '_'"):
        load_pipeline(path)


# ---------------------------------------------------------------------------
# stage types through the entry-point group


def test_builtin_stage_types_are_registered_through_the_entry_point_group():
    eps = {ep.value for ep in entry_points(group=discovery.ENTRY_POINT_GROUP)}
    assert "stages" in eps  # pyproject.toml [project.entry-points."fpgs_flow.stages"]
    types = discovery.load_stage_types()
    assert {"ingest", "stylize", "report"} <= set(types)
    assert types["ingest"].func.__module__ == "stages.ingest"


def test_a_package_registered_in_the_group_needs_no_plugins_entry(tmp_path, monkeypatch):
    (tmp_path / "ep_stages_pkg").mkdir()
    (tmp_path / "ep_stages_pkg" / "__init__.py").write_text("")
    (tmp_path / "ep_stages_pkg" / "hello.py").write_text(textwrap.dedent("""
        from fpgs_flow.engine import StageContext, stage

        @stage("ep_hello", version="1", outputs=["hello.txt"])
        def hello(ctx: StageContext) -> None:
            ctx.output("hello.txt").write_text("hello")
    """))
    monkeypatch.syspath_prepend(str(tmp_path))
    real = discovery.entry_points

    def with_extra(group: str):
        extra = EntryPoint(name="extra", value="ep_stages_pkg", group=group)
        return [*real(group=group), extra] if group == discovery.ENTRY_POINT_GROUP else real(group=group)

    monkeypatch.setattr(discovery, "entry_points", with_extra)
    (tmp_path / "pipeline.yaml").write_text("workspace: ws\nstages:\n  - name: hi\n    uses: ep_hello\n")
    res = run_pipeline(load_pipeline(tmp_path / "pipeline.yaml"))
    assert res.ids("executed") == ["hi[_]"]
    assert (res.artifacts["hi[_]"] / "hello.txt").read_text() == "hello"
